"""CAPE under LeRobot's real-time chunking (`lerobot-rollout --inference.type=rtc`): `predict_action_chunk`
with `inference_delay` and `prev_chunk_left_over`, driven by LeRobot's own RTC action queue and latency
tracker through the MuJoCo env."""

import math

import numpy as np
import pytest
import torch
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.rtc import ActionQueue, LatencyTracker, RTCConfig
from lerobot.rollout.inference.rtc import _normalize_prev_actions_length, supports_rtc_inference

from lerobot_cape.constants import ACTION, OBS_GOAL, OBS_STATE
from lerobot_cape.envs.panda_clutter_env import CONTROL_PERIOD, PandaClutterEnv
from lerobot_cape.policy import work
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.diffusion import TaskContext
from lerobot_cape.policy.modeling_cape import CapePolicy
from lerobot_cape.policy.planning import executed_before
from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors

from .helpers import NetworkPassCounter, stats_of, task_in_workspace, tiny_config

PLANNERS = ["cape", "mpd_refine", "mpd", "dp_guidance"]


def _chunk(policy, observation, delay=0, left_over=None, **kwargs):
    return policy.predict_action_chunk(_normalised(policy, observation), inference_delay=delay,
                                       prev_chunk_left_over=left_over, **kwargs)


def _normalised(policy, observation) -> dict:
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=stats_of(policy))
    return preprocessor(dict(observation))


def test_a_cape_policy_qualifies_for_lerobots_rtc_engine(make_policy):
    assert supports_rtc_inference(make_policy())


@pytest.mark.parametrize("planner", PLANNERS)
@pytest.mark.parametrize("delay", [1, 4])
def test_the_committed_prefix_is_the_left_overs_first_waypoints_and_the_start_stays_clamped(
    make_policy, tiny_dataset_stats, planner, delay
):
    policy = make_policy(planner=planner)
    observation = task_in_workspace(tiny_dataset_stats)
    first = _chunk(policy, observation)
    horizon = policy.config.horizon
    assert first.shape == (1, horizon - 1, 9)
    # As LeRobot's queue hands it over: 2 waypoints consumed, the rest cut to execution_horizon = 10 rows.
    left_over = first[0, 2:12].clone()
    chunk = _chunk(policy, observation, delay, left_over)
    assert chunk.shape == (1, horizon - 1, 9) and torch.isfinite(chunk).all()
    assert torch.equal(chunk[0, :delay], left_over[:delay])
    plan = policy.planned_trajectory()
    torch.testing.assert_close(plan[:, 0], observation[OBS_STATE], atol=1e-5, rtol=0)
    torch.testing.assert_close(plan[:, 1:], policy.model.unnormalize(chunk))
    if planner != "dp_guidance":  # the goal is conditioning there, not clamped
        torch.testing.assert_close(plan[:, -1], observation[OBS_GOAL],
                                   atol=1e-5, rtol=0)


def test_a_left_over_from_another_source_is_committed_as_given(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="cape")
    observation = task_in_workspace(tiny_dataset_stats)
    foreign = _chunk(make_policy(planner="mpd"), observation)[0, :6]
    chunk = _chunk(policy, observation, 3, foreign)
    assert torch.equal(chunk[0, :3], foreign[:3])


def test_the_cape_prior_continues_along_the_previous_chunk_past_a_cut_left_over(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="cape", prior_resampling="pad")
    observation = task_in_workspace(tiny_dataset_stats)
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=stats_of(policy))
    batch = preprocessor(dict(observation))
    first = policy.predict_action_chunk(batch)
    context = TaskContext(start=batch[OBS_STATE], goal=batch[OBS_GOAL], history=batch[OBS_STATE].unsqueeze(1))
    prefix = policy._planner.committed_prefix(context, 4, first[:, 3:8].clone())  # 5 rows: cut short
    # The committed waypoints, then the previous chunk's rest to its goal: nothing of it is lost or moved.
    assert torch.equal(prefix.waypoints, first[:, 3:7])
    assert torch.equal(prefix.prior[:, 1 : 1 + first.shape[1] - 3], first[:, 3:])
    assert torch.equal(prefix.prior[:, 0], context.start)


def test_lerobots_zero_padding_is_not_a_waypoint_and_the_arm_holds_where_the_queue_runs_out(
    make_policy, tiny_dataset_stats
):
    policy = make_policy(planner="mpd_refine")
    observation = task_in_workspace(tiny_dataset_stats)
    foreign = _chunk(make_policy(planner="mpd"), observation)[0, :2]
    padded = _normalize_prev_actions_length(foreign, target_steps=10)  # LeRobot's own padding
    chunk = _chunk(policy, observation, 4, padded)
    assert torch.equal(chunk[0, :2], foreign) and torch.equal(chunk[0, 2:4], foreign[-1].expand(2, -1))
    # Nothing queued at all (None): the arm holds still at the observed state.
    chunk = _chunk(policy, observation, 2, None)
    state = policy._planner.tau_0[:, 0]
    assert torch.equal(chunk[:, :2], state.unsqueeze(1).expand(-1, 2, -1))


def test_without_a_left_over_the_chunks_are_the_plans_select_action_makes(make_policy, tiny_dataset_stats):
    observation = task_in_workspace(tiny_dataset_stats)
    preprocessor, _ = make_cape_pre_post_processors(tiny_config(), dataset_stats=tiny_dataset_stats)
    stepped, chunked = make_policy(planner="cape"), make_policy(planner="cape")
    plans = []
    torch.manual_seed(5)
    with torch.inference_mode():
        for step in range(stepped.config.m + 1):  # the first plan, m waypoints, then the refinement
            stepped.select_action(preprocessor(dict(observation)))
            if step in (0, stepped.config.m):
                plans.append(stepped._planner.tau_0[:, 1:].clone())
    torch.manual_seed(5)
    chunks = [_chunk(chunked, observation), _chunk(chunked, observation)]
    assert torch.equal(chunks[0], plans[0]) and torch.equal(chunks[1], plans[1])


def test_chunks_apply_best_of_k_and_the_prior_check_as_select_action_does(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="cape", plan_candidates=3, prior_check=True, collision_geometry="hand")
    batch_sizes = []
    policy.model.unet.register_forward_hook(lambda module, inputs, output: batch_sizes.append(inputs[0].shape[0]))
    observation = task_in_workspace(tiny_dataset_stats)
    first = _chunk(policy, observation)
    T = policy.config.num_diffusion_steps
    assert batch_sizes[:T] == [3] * T  # K plans from noise in one batched call
    assert len(policy.first_plan_rungs) == len(policy.first_plan_wall_times) == 1
    _chunk(policy, observation, 2, first[0, 1:11].clone())
    assert len(policy.refinement_rungs) == len(policy.refinement_wall_times) == 1
    assert 0 <= policy.refinement_rungs[0] <= len(policy._planner.ladder.levels)


def _work_per_chunk(policy, observation, chunks: int, counter: str) -> list[int]:
    """`counter` of each of `chunks` successive chunks at delay 1, each after 2 waypoints of the last ran."""
    counts, chunk = [], None
    with torch.inference_mode():
        for _ in range(chunks):
            before = work.snapshot()
            chunk = _chunk(policy, observation, 1, None if chunk is None else chunk[0, 2:12].clone())
            counts.append(work.since(before).get(counter, 0))
    return counts


@pytest.mark.parametrize("planner", ["cape", "mpd_refine"])  # the two rows that set it
@pytest.mark.parametrize("rtc_escalation", [True, False])
def test_without_rtc_escalation_no_chunk_climbs_the_ladder_and_select_action_still_does(
        make_policy, tiny_dataset_stats, rtc_escalation, planner):
    # A check that fires on every plan (any point within 0.9 m of the hand): the ladder climbs whenever it
    # runs, one rung of a fresh plan from noise (T passes).
    firing = {"planner": planner, "prior_check": True, "prior_check_margin": 0.9, "escalation_deltas": (),
              "escalation_candidates": 1, "rtc_escalation": rtc_escalation}
    policy = make_policy(**firing)
    T = policy.config.num_diffusion_steps
    delta = policy.config.delta if planner == "cape" else T  # MPD+Refine re-plans from noise
    observation = task_in_workspace(tiny_dataset_stats)
    passes = _work_per_chunk(policy, observation, 3, "network_calls")
    if rtc_escalation:
        assert (passes, policy.first_plan_rungs, policy.refinement_rungs) == ([2 * T, delta + T, delta + T], [1], [1, 1])
    else:
        assert (passes, policy.first_plan_rungs, policy.refinement_rungs) == ([T, delta, delta], [0], [0, 0])
    # The simulation that pauses while the planner thinks keeps the ladder either way.
    paused = make_policy(**firing)
    preprocessor, _ = make_cape_pre_post_processors(paused.config, dataset_stats=tiny_dataset_stats)
    with torch.inference_mode():
        for _ in range(2 * paused.config.m + 1):
            paused.select_action(preprocessor(dict(observation)))
    assert paused.refinement_rungs == [1, 1]


@pytest.mark.parametrize("planner", ["cape", "mpd_refine"])
def test_rtc_plan_candidates_sets_k_of_the_chunks_plans_from_noise_and_select_action_keeps_plan_candidates(
        make_policy, tiny_dataset_stats, planner):
    policy = make_policy(planner=planner, plan_candidates=4, rtc_plan_candidates=1)
    T, observation = policy.config.num_diffusion_steps, task_in_workspace(tiny_dataset_stats)
    rows = _work_per_chunk(policy, observation, 2, "network_rows")
    # The first plan is one plan from noise (T single-row passes); MPD+Refine's re-plan too, CAPE's refines.
    assert rows == [T, T if planner == "mpd_refine" else policy.config.delta]
    # The simulation that pauses while the planner thinks draws its best of 4.
    paused = make_policy(planner=planner, plan_candidates=4, rtc_plan_candidates=1)
    preprocessor, _ = make_cape_pre_post_processors(paused.config, dataset_stats=tiny_dataset_stats)
    before = work.snapshot()
    with torch.inference_mode():
        paused.select_action(preprocessor(dict(observation)))
    assert work.since(before)["network_rows"] == 4 * T


@pytest.mark.parametrize("value", [0, -1, 1.5, True, "1"])
def test_a_bad_rtc_plan_candidates_is_refused_by_name(value):
    with pytest.raises(ValueError, match="rtc_plan_candidates: expected an integer >= 1, or null"):
        CapeConfig(rtc_plan_candidates=value)


def test_a_bad_rtc_escalation_is_refused_by_name():
    with pytest.raises(ValueError, match="rtc_escalation: expected true or false, got 'no'"):
        CapeConfig(rtc_escalation="no")


def test_an_mpd_refine_replan_with_a_committed_prefix_runs_T_passes(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="mpd_refine")
    counter = NetworkPassCounter(policy)
    observation = task_in_workspace(tiny_dataset_stats)
    first = _chunk(policy, observation)
    _chunk(policy, observation, 3, first[0, 1:11].clone())
    assert counter.take() == 2 * policy.config.num_diffusion_steps


@pytest.mark.parametrize(("delay", "left_over", "message"), [
    (-1, None, "inference_delay: expected an integer 0 <= d < 15"),
    (15, None, "inference_delay: expected an integer 0 <= d < 15"),
    (True, None, "inference_delay: expected an integer"),
    (1.5, None, "inference_delay: expected an integer"),
    (1, torch.zeros(10, 7), r"prev_chunk_left_over: expected shape \(T, 9\)"),
    (1, torch.zeros(2, 10, 9), r"prev_chunk_left_over: expected shape \(T, 9\) or \(1, T, 9\)"),
    (1, torch.full((10, 9), float("nan")), "prev_chunk_left_over: expected finite waypoints, got NaN or inf"),
    (1, torch.zeros(10, 9, dtype=torch.long), "prev_chunk_left_over: expected floating-point waypoints"),
    (1, np.zeros((10, 9)), "prev_chunk_left_over: expected a tensor"),
])
def test_bad_rtc_arguments_name_the_argument(make_policy, tiny_dataset_stats, delay, left_over, message):
    policy = make_policy()
    with pytest.raises(ValueError, match=message):
        _chunk(policy, task_in_workspace(tiny_dataset_stats), delay, left_over)
    assert policy.planned_trajectory() is None


# --- The state history: one entry per control period, as select_action keeps it and training sees it ----


def _seen_histories(policy) -> list[torch.Tensor]:
    """The state histories (B, H, 9) the network is conditioned on, one per pass of its context encoder."""
    seen = []
    policy.model.context_encoder.register_forward_hook(lambda module, inputs, output: seen.append(inputs[2].clone()))
    return seen


def _moved(observation: dict, metres: float) -> dict:
    """The same task observed with the arm `metres` further along x."""
    moved = dict(observation)
    moved[OBS_STATE] = observation[OBS_STATE].clone()
    moved[OBS_STATE][:, 0] += metres
    return moved


@pytest.mark.parametrize("executed", [1, 2, 3, 12])
def test_a_call_after_k_executed_waypoints_adds_k_entries_the_executed_targets_then_the_observed_state(
    make_policy, tiny_dataset_stats, executed
):
    policy = make_policy(planner="cape")
    seen = _seen_histories(policy)
    observation = task_in_workspace(tiny_dataset_stats)
    first = _chunk(policy, observation)
    start = _normalised(policy, observation)[OBS_STATE]
    later = _moved(observation, 0.01)
    # As LeRobot's queue hands it over: the first `executed` waypoints consumed, the rest cut to 10 rows
    # or, near the chunk's end, zero-padded to them.
    left_over = _normalize_prev_actions_length(first[0, executed : executed + 10].clone(), target_steps=10)
    _chunk(policy, later, 1, left_over)
    H = policy.config.history_length
    # The target of each executed period but the last stands for the state it led to; the observed state
    # stands for the last.
    expected = torch.cat([start.unsqueeze(1).expand(-1, H, -1), first[:, : executed - 1],
                          _normalised(policy, later)[OBS_STATE].unsqueeze(1)], dim=1)[:, -H:]
    assert torch.equal(seen[-1], expected)


def _history_after_three_calls(policy, observation, third_left_over) -> tuple[torch.Tensor, torch.Tensor]:
    """(the history seen by a third call given `third_left_over(second_chunk)`, the history of the second)."""
    seen = _seen_histories(policy)
    first = _chunk(policy, observation)
    second = _chunk(policy, _moved(observation, 0.01), 1, first[0, 3:13].clone())  # 3 periods later
    after_second = seen[-1]
    _chunk(policy, _moved(observation, 0.02), 1, third_left_over(second))
    return seen[-1], after_second


def test_a_call_with_nothing_executed_since_the_last_replaces_its_newest_history_entry(
    make_policy, tiny_dataset_stats
):
    policy = make_policy(planner="cape")
    observation = task_in_workspace(tiny_dataset_stats)
    history, before = _history_after_three_calls(policy, observation, lambda second: second[0].clone())
    third_state = _normalised(policy, _moved(observation, 0.02))[OBS_STATE]
    assert torch.equal(history[:, :-1], before[:, :-1]) and torch.equal(history[:, -1], third_state)


@pytest.mark.parametrize("left_over", ["none", "foreign", "padding only"])
def test_where_nothing_tells_the_executed_periods_a_call_adds_one_history_entry(
    make_policy, tiny_dataset_stats, left_over
):
    policy = make_policy(planner="cape")
    observation = task_in_workspace(tiny_dataset_stats)
    foreign = _chunk(make_policy(planner="mpd"), observation)[0, :6]
    given = {"none": lambda second: None, "foreign": lambda second: foreign,
             "padding only": lambda second: torch.zeros(10, 9)}[left_over]
    history, before = _history_after_three_calls(policy, observation, given)
    third_state = _normalised(policy, _moved(observation, 0.02))[OBS_STATE]
    assert torch.equal(history[:, :-1], before[:, 1:]) and torch.equal(history[:, -1], third_state)


def test_executed_states_are_appended_instead_of_the_executed_targets(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="cape")
    seen = _seen_histories(policy)
    observation = task_in_workspace(tiny_dataset_stats)
    first = _chunk(policy, observation)
    start = _normalised(policy, observation)[OBS_STATE]
    between = torch.stack([_normalised(policy, _moved(observation, d))[OBS_STATE] for d in (0.003, 0.006)], dim=1)
    later = _normalised(policy, _moved(observation, 0.01))[OBS_STATE]
    # The left-over says 5 periods; the executor observed 3 (2 between the calls, then the current one).
    _chunk(policy, _moved(observation, 0.01), 1, first[0, 5:15].clone(), executed_states=between)
    assert torch.equal(seen[-1], torch.cat([start.unsqueeze(1), between, later.unsqueeze(1)], dim=1))


def test_executed_states_on_the_first_call_are_the_past_with_the_oldest_repeated(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="cape")
    seen = _seen_histories(policy)
    observation = task_in_workspace(tiny_dataset_stats)
    past = torch.stack([_normalised(policy, _moved(observation, -d))[OBS_STATE] for d in (0.006, 0.003)], dim=1)
    _chunk(policy, observation, executed_states=past)
    now = _normalised(policy, observation)[OBS_STATE].unsqueeze(1)
    assert torch.equal(seen[-1], torch.cat([past[:, :1], past, now], dim=1))


@pytest.mark.parametrize(("states", "message"), [
    (torch.zeros(1, 2, 7), r"executed_states: expected shape \(1, k, 9\) \(the batch's size\), got \(1, 2, 7\)"),
    (torch.zeros(2, 2, 9), r"executed_states: expected shape \(1, k, 9\)"),
    (torch.zeros(2, 9), r"executed_states: expected shape \(1, k, 9\)"),
    (torch.full((1, 2, 9), float("nan")), "executed_states: expected finite states, got NaN or inf"),
    (torch.zeros(1, 2, 9, dtype=torch.long), "executed_states: expected floating-point states"),
    (np.zeros((1, 2, 9)), "executed_states: expected a tensor"),
])
def test_bad_executed_states_name_the_field(make_policy, tiny_dataset_stats, states, message):
    policy = make_policy()
    with pytest.raises(ValueError, match=message):
        _chunk(policy, task_in_workspace(tiny_dataset_stats), executed_states=states)
    assert policy.planned_trajectory() is None and not policy._history


def test_the_executed_count_of_a_left_over_at_the_goal_is_its_suffixs_start():
    goal, a, b = torch.ones(9), torch.zeros(9), torch.full((9,), 0.5)
    chunk = torch.stack([a, b, goal, goal, goal])
    assert executed_before(chunk, chunk[3:]) == 3  # not 2, the first slice equal to (goal, goal)
    assert executed_before(chunk, chunk[1:3]) == 1
    assert executed_before(chunk, torch.stack([b, a])) is None
    assert executed_before(chunk, chunk[:0]) is None


# --- LeRobot's RTC queue and latency tracker driving the MuJoCo env ------------------------------------

WORKSPACE_STATS = {ACTION: {"min": np.r_[0.25, -0.45, 0.0, -np.ones(6)].astype(np.float32),
                            "max": np.r_[0.75, 0.45, 0.35, np.ones(6)].astype(np.float32)}}


# Beyond the paper's inference (evaluation.methods.EXTENDED_INFERENCE): best of K, the check and its
# escalation, the hand's spheres and the arm's links, all of which must keep the committed prefix.
EXTENDED = {"collision_geometry": "hand_wrist", "plan_candidates": 4, "prior_check": True, "arm_links": True}


@pytest.fixture(scope="module", params=[{}, EXTENDED], ids=["paper", "extended"])
def cape_checkpoint(tmp_path_factory, request):
    """A tiny, randomly initialised `cape` checkpoint with workspace-sized action statistics."""
    directory = tmp_path_factory.mktemp("rtc_cape")
    config = tiny_config(**request.param)
    torch.manual_seed(0)
    CapePolicy(config, dataset_stats=WORKSPACE_STATS).save_pretrained(directory)
    for pipeline in make_cape_pre_post_processors(config, dataset_stats=WORKSPACE_STATS):
        pipeline.save_pretrained(directory)
    return directory


EPISODE_SEED = 34  # an Env3 episode this random network does not end within a few steps, at either delay


def _policy_batch(observation: dict) -> dict:
    """A single env's observation as the batch of one that LeRobot's preprocessor expects."""
    from lerobot.envs.utils import preprocess_observation

    return preprocess_observation({key: value[None] for key, value in observation.items()})


def _rtc_episode(policy, preprocessor, postprocessor, env, seed: int, latency_s: float) -> dict:
    """rtc.py's inference loop and robot loop, in simulated time: each call is charged `latency_s` (fixed,
    so that the delay is the same on any machine), during which the arm executes the queue."""
    policy.reset()
    torch.manual_seed(0)
    observation, _ = env.reset(seed=seed)
    rtc = RTCConfig(execution_horizon=10)
    queue, tracker, threshold = ActionQueue(rtc), LatencyTracker(), 30  # rtc.py's defaults
    run = {"executed": [], "holds": 0, "chunks": [], "conditioned": []}
    last_target = observation["agent_pos"].copy()
    done = False

    def tick():
        nonlocal observation, done, last_target
        action = queue.get()
        if action is None:
            run["holds"] += 1  # nothing queued: the arm holds its last target
        else:
            run["executed"].append(action)
            last_target = action.numpy()
        observation, _, terminated, truncated, _ = env.step(last_target)
        done = terminated or truncated

    while not done:
        if queue.qsize() > threshold:
            tick()
            continue
        index_before = queue.get_action_index()
        left_over = queue.get_left_over()
        if left_over is not None:
            left_over = _normalize_prev_actions_length(left_over, target_steps=rtc.execution_horizon)
        delay = math.ceil(tracker.max() / CONTROL_PERIOD) if tracker.max() else 0
        actions = policy.predict_action_chunk(preprocessor(_policy_batch(observation)), inference_delay=delay,
                                              prev_chunk_left_over=left_over)
        original = actions.squeeze(0).clone()
        processed = postprocessor(actions).squeeze(0)
        if left_over is not None:
            run["conditioned"].append(torch.equal(original[:delay], left_over[:delay]))
        new_delay = math.ceil(latency_s / CONTROL_PERIOD)
        for _ in range(new_delay):  # the arm keeps executing the queue while the policy thinks
            if not done:
                tick()
        tracker.add(latency_s)
        queue.merge(original, processed, new_delay, index_before)
        run["chunks"].append(processed)
    run["steps"], run["outcome"] = env._episode["steps"], env._episode["outcome"]
    return run


@pytest.mark.parametrize("latency_s", [0.05, 0.25])
def test_lerobots_rtc_queue_and_latency_tracker_drive_an_episode_with_no_jump(cape_checkpoint, latency_s):
    policy = CapePolicy.from_pretrained(cape_checkpoint).eval()
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(cape_checkpoint))
    env = PandaClutterEnv("medium", "full", max_episode_steps=30, point_cloud_size=512)
    run = _rtc_episode(policy, preprocessor, postprocessor, env, EPISODE_SEED, latency_s)
    env.close()
    executed, chunks = run["executed"], run["chunks"]
    assert run["outcome"] in ("success", "collision", "not_completed")
    assert len(executed) + run["holds"] == run["steps"]
    assert len(chunks) > 1 and run["conditioned"] and all(run["conditioned"])
    # Only the first call, with no latency measured yet, finds nothing queued: a counted hold, then every
    # executed target follows the one before it inside some chunk.
    assert run["holds"] == math.ceil(latency_s / CONTROL_PERIOD)
    for before, after in zip(executed, executed[1:], strict=False):
        assert any(
            torch.equal(chunk[i], before) and torch.equal(chunk[i + 1], after)
            for chunk in chunks for i in range(len(chunk) - 1)
        ), "an executed target does not follow the previous one in any chunk"


def test_the_repositorys_full_run_checkpoint_saved_before_the_real_time_fields_runs_under_lerobots_rtc_engine():
    """A checkpoint saved by an earlier version of this package (checkpoints/full_run/cape: before rtc_escalation,
    rtc_plan_candidates and guidance_points_per_segment existed) loads after the upgrade, each field it lacks at its
    default, and takes the README's camera settings from the command line as lerobot-rollout passes them."""
    import json
    from pathlib import Path

    from lerobot.configs.policies import PreTrainedConfig

    path = Path(__file__).resolve().parents[2] / "checkpoints" / "full_run" / "cape" / "pretrained_model"
    saved = json.loads((path / "config.json").read_text())
    assert not {"rtc_escalation", "rtc_plan_candidates", "guidance_points_per_segment"} & set(saved)
    default = CapePolicy.from_pretrained(path).config
    assert (default.rtc_escalation, default.rtc_plan_candidates, default.guidance_points_per_segment) == (True, None, 1)
    config = PreTrainedConfig.from_pretrained(path, cli_overrides=["--rtc_escalation=false", "--rtc_plan_candidates=1"])
    policy = CapePolicy.from_pretrained(path, config=config).eval()
    assert (policy.config.rtc_escalation, policy.config.rtc_plan_candidates) == (False, 1)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(path))
    env = PandaClutterEnv("medium", "full", max_episode_steps=12, point_cloud_size=512)
    run = _rtc_episode(policy, preprocessor, postprocessor, env, 0, 0.05)
    env.close()
    assert len(run["chunks"]) > 1 and run["outcome"] in ("success", "collision", "not_completed")
    assert all(torch.isfinite(chunk).all() for chunk in run["chunks"])
    assert policy.first_plan_rungs == [0] and set(policy.refinement_rungs) <= {0}  # no ladder under RTC
