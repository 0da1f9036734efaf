"""Latency-charged execution of the rows without LeRobot's RTC interface: DP / DP+Guidance (a real tiny
`cape_dp_guidance` checkpoint) and the OMPL rows, on the real MuJoCo env; and `lerobot-eval` with it."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors
from lerobot.scripts.lerobot_eval import rollout

from lerobot_cape.envs.configs import PandaClutterEnvConfig
from lerobot_cape.evaluation import calibrate_latency
from lerobot_cape.evaluation.methods import Job
from lerobot_cape.evaluation.realtime import (
    CALIBRATION_VERSION,
    ROW_UNIT_COSTS,
    LatencyModel,
    LatencySettings,
    RealTimeExecutor,
)
from lerobot_cape.evaluation.reproduce import plan_jobs
from lerobot_cape.evaluation.runner import ENV_TYPE, _EpisodeObserver, _ResetHook, load_policy, run_job

TASK, SEED = "concept_full", 0
PERIOD_STEPS = 50  # physics steps of 2 ms in a 0.1 s control period


@pytest.fixture
def setup():
    """`make(checkpoint, settings, max_episode_steps)` -> (env, policy, processors) as `runner.run_job` builds them."""
    made = []

    def make(checkpoint, settings: dict, max_episode_steps=12, task=TASK):
        env_cfg = make_env_config(ENV_TYPE, task=task, max_episode_steps=max_episode_steps, point_cloud_size=256)
        env = make_env(env_cfg, n_envs=1)[ENV_TYPE][0]
        made.append(env)
        policy, preprocessor, postprocessor = load_policy(checkpoint, env_cfg, settings)
        env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
        return env, policy, (env_preprocessor, env_postprocessor, preprocessor, postprocessor)

    yield make
    for env in made:
        env.close()


def _run(made, latency: dict, seed=SEED):
    env, policy, processors = made
    observer = _EpisodeObserver(policy, render=False, record_plans=False)  # the true-geometry planner's layout
    torch.manual_seed(seed)
    return RealTimeExecutor(LatencySettings.from_config(latency)).run_episode(env, policy, *processors, seed,
                                                                             on_reset=observer.on_reset)


def _synchronous_actions(made, seed=SEED) -> np.ndarray:
    """LeRobot's synchronous rollout's actions, as the runner runs it (the scene set after reset)."""
    env, policy, processors = made
    observer = _EpisodeObserver(policy, render=False, record_plans=False)
    torch.manual_seed(seed)
    return rollout(_ResetHook(env, observer.on_reset), policy, *processors, seeds=[seed])["action"][0].numpy()


def _executed(episode) -> np.ndarray:
    """The target each period's env step ended on."""
    return np.array(episode.actions)


def _calibration(tmp_path, kinds=("rtc", "chunked", "waypoint")) -> str:
    costs = {item: 1e-4 for kind in kinds for item in ROW_UNIT_COSTS[kind]}
    costs.update({"call": 1e-3, "dp_call": 2e-3, "ompl_call": 3e-3, "dp_network_calls": 4e-3,
                  "geometry_checks": 2e-5, "cloud_checks": 3e-5, "point_distances": 1e-6})
    costs = {item: cost for item, cost in costs.items()
             if any(item in ROW_UNIT_COSTS[kind] for kind in kinds)}
    path = tmp_path / f"calibration-{'-'.join(kinds)}.json"
    table = {"network_pass_s": {"1": 1e-3, "4": 2e-3, "16": 4e-3}} if "rtc" in kinds else {}
    path.write_text(json.dumps({"version": CALIBRATION_VERSION, "unit_costs": costs, **table}))
    return str(path)


# DP / DP+Guidance: LeRobot's DiffusionPolicy, chunked (n_action_steps = 4 here), without RTC's interface.

def test_dp_at_latency_zero_reproduces_the_synchronous_rollouts_actions(setup, tiny_dp_checkpoint):
    made = setup(tiny_dp_checkpoint, {"planner": "lerobot_dp_guidance"})
    synchronous = _synchronous_actions(made)
    episode = _run(made, {"mode": "fixed", "periods": 0})
    executed = _executed(episode)
    assert len(executed) >= 8 and episode.held_s == 0.0
    np.testing.assert_array_equal(executed, synchronous[: len(executed)])
    assert [call.period for call in episode.calls] == list(range(0, len(executed), 4))  # every n_action_steps


def test_a_dp_chunk_arriving_late_drops_the_periods_already_executed_and_the_wait_is_held(setup, tiny_dp_checkpoint):
    episode = _run(setup(tiny_dp_checkpoint, {"planner": "lerobot_dp"}, max_episode_steps=14),
                   {"mode": "fixed", "periods": 2.5})
    first, second, third = episode.calls[:3]
    assert (first.takeover_step, first.origin, first.delay) == (125, 2, 0)  # planned where the arm held
    # Re-planned once n_action_steps = 4 periods of the chunk had passed (periods 2-5), arriving at 6.5 periods.
    assert (second.period, second.origin, second.takeover_step, second.delay) == (6, 6, 6 * PERIOD_STEPS + 125, 2)
    assert third.period == 10  # 4 periods after the second chunk's origin, once it has arrived
    # Period 8: the first chunk's last target (run out) until the takeover, then the new chunk's target of
    # period 8 - its first two targets (periods 6, 7) are dropped, as LeRobot's RTC action queue drops them.
    (begin, before), (switch, after) = episode.segments[8]
    assert (begin, switch) == (0, 25)
    np.testing.assert_array_equal(before, first.targets[-1])
    np.testing.assert_array_equal(after, second.targets[8 - 6])
    # Held: the first 2.5 periods, then periods 6, 7 and half of 8 on the run-out chunk, and again 10-12.5.
    assert episode.held_s == pytest.approx(0.25 + 0.25 + 0.25)


def test_dp_guidance_modelled_latency_charges_its_network_passes_and_cost_gradients(setup, tiny_dp_checkpoint,
                                                                                   tmp_path):
    made = setup(tiny_dp_checkpoint, {"planner": "lerobot_dp_guidance"})
    latency = {"mode": "modelled", "calibration": _calibration(tmp_path)}
    model = LatencySettings.from_config(latency).model
    first, again = _run(made, latency), _run(made, latency)
    assert [c.latency_s for c in first.calls] == [c.latency_s for c in again.calls]
    np.testing.assert_array_equal(_executed(first), _executed(again))
    policy = made[1]
    for call in first.calls:
        assert call.kind == "chunked"
        assert call.work["dp_network_calls"] == policy.diffusion.num_inference_steps  # one pass per DDPM step
        assert call.work["cost_gradients"] == policy.config.guided_timesteps  # guided steps; the CAPE net: none
        assert call.work["network_calls"] == 0
        assert call.latency_s == pytest.approx(model.seconds(call.work, "chunked"))
        assert call.latency_s > model.unit_costs["dp_call"] + 20 * model.unit_costs["dp_network_calls"] - 1e-12


def test_a_calibration_without_a_rows_unit_costs_is_refused_naming_them(setup, tiny_dp_checkpoint, tmp_path):
    made = setup(tiny_dp_checkpoint, {"planner": "lerobot_dp"})
    with pytest.raises(ValueError, match=r"latency.calibration: unit_costs: expected every unit cost of "
                                         r"CapeDPGuidancePolicy .*, got none for \['dp_call', 'dp_network_calls'"):
        _run(made, {"mode": "modelled", "calibration": _calibration(tmp_path, kinds=("rtc",))})
    partial = tmp_path / "partial.json"
    cape_costs = json.loads((tmp_path / "calibration-rtc.json").read_text())["unit_costs"]
    partial.write_text(json.dumps({"version": CALIBRATION_VERSION, "unit_costs": {**cape_costs, "dp_call": 1e-3}}))
    with pytest.raises(ValueError, match=r"unit_costs: expected every unit cost .* of the chunked planners it "
                                         r"times, got none for \['dp_network_calls', 'dp_network_waypoints'\]"):
        LatencyModel.load(partial)
    # cape-reproduce refuses it before any job runs.
    config = {"table": {"episodes": 1, "tasks": [TASK], "methods": ["CAPE", "OMPL (observed cloud)"]},
              "latency": {"mode": "modelled", "calibration": str(tmp_path / "calibration-rtc.json")}}
    with pytest.raises(ValueError, match=r"expected every unit cost of planner 'ompl_observed_cloud' .*, got none "
                                         r"for \['ompl_call', 'geometry_checks'"):
        plan_jobs(config)
    assert plan_jobs({**config, "table": {**config["table"], "methods": ["CAPE"]}})


def test_the_calibration_command_fits_the_dp_and_ompl_rows_unit_costs(tiny_cape_checkpoint, tiny_dp_row_checkpoints,
                                                                      tmp_path, capsys):
    out = tmp_path / "calibration.json"
    dp = tiny_dp_row_checkpoints["DP+Guidance"]
    calibrate_latency.main(["--policy-path", str(tiny_cape_checkpoint), "--dp-policy-path", str(dp),
                            "--methods", "DP+Guidance,OMPL (true geometry)", "--task", TASK, "--episodes", "3",
                            "--max-episode-steps", "12", "--point-cloud-size", "256", "--out", str(out)])
    printed = capsys.readouterr().out
    assert "DP+Guidance:" in printed and "OMPL (true geometry):" in printed
    model = LatencySettings.from_config({"mode": "modelled", "calibration": str(out)}).model
    assert set(model.unit_costs) == set(ROW_UNIT_COSTS["chunked"]) | set(ROW_UNIT_COSTS["waypoint"])
    # (One DP configuration makes the network passes proportional to the calls: the fit may book them as
    # either; the modelled times are what must agree.)
    rows = model.calibration["fit"]["rows"]
    # 12 control periods an episode, so that a loaded machine's slower calls still leave several per episode.
    # OMPL (true geometry) plans once an episode: 3 timed episodes, the untimed warm-up one before them not counted.
    assert rows["DP+Guidance"]["calls"] >= 3 and rows["OMPL (true geometry)"]["calls"] == 3
    for row in rows.values():
        assert 0.3 < row["modelled_mean_s"] / row["measured_mean_s"] < 3.0
    # What the observed cloud would count was not timed: that row is refused under this file.
    assert "cloud_checks" in model.calibration["fit"]["unexercised"]


# The OMPL rows: planned from where the committed prefix leaves the arm, charged their planning.

def test_ompl_true_geometry_plans_once_while_the_arm_holds_and_then_follows_its_path(setup):
    made = setup(None, {"planner": "ompl_true_geometry"}, max_episode_steps=8)
    synchronous = _synchronous_actions(made)
    at_zero = _run(made, {"mode": "fixed", "periods": 0})
    np.testing.assert_array_equal(_executed(at_zero), synchronous[: len(at_zero.actions)])
    episode = _run(made, {"mode": "fixed", "periods": 1.5})
    (call,) = episode.calls
    assert (call.period, call.takeover_step, call.origin, call.kind) == (0, 75, 1, "waypoint")
    np.testing.assert_array_equal(call.targets, at_zero.calls[0].targets)  # the same plan, from the same start
    assert len(call.targets) > 8  # a path, not the goal commanded after a failed query
    assert episode.held_s == pytest.approx(0.15)


def test_ompl_observed_cloud_replans_from_the_end_of_the_committed_prefix(setup):
    # m = 3: a re-plan every 3 targets of a plan (the default re-plans only on newly seen points). The wall-clock
    # budget per plan is lifted so that the check budget alone ends a plan, as on any machine.
    made = setup(None, {"planner": "ompl_observed_cloud", "m": 3, "plan_time_limit_s": 60.0}, max_episode_steps=12)
    synchronous = _synchronous_actions(made)
    at_zero = _run(made, {"mode": "fixed", "periods": 0})
    assert len(at_zero.calls) >= 3
    np.testing.assert_array_equal(_executed(at_zero), synchronous[: len(at_zero.actions)])
    episode = _run(made, {"mode": "fixed", "periods": 2})
    assert len(episode.calls) >= 2
    for previous, call in zip(episode.calls, episode.calls[1:], strict=False):
        assert call.delay == 2 and call.origin == call.period
        # Its first two targets are what the arm executes meanwhile: the committed chunk's, untouched.
        for j in range(2):
            committed = previous.targets[min(call.period + j - previous.origin, len(previous.targets) - 1)]
            np.testing.assert_array_equal(call.targets[j], committed)
        # The plan goes on from there: its first own waypoint one spacing (2.5 cm of TCP travel) away.
        assert np.linalg.norm(call.targets[2, :3] - call.targets[1, :3]) < 0.05
        assert call.period >= previous.takeover_step / PERIOD_STEPS  # one call at a time


def test_ompl_observed_cloud_modelled_latency_is_its_counted_work_and_a_rerun_is_identical(setup, tmp_path):
    made = setup(None, {"planner": "ompl_observed_cloud", "m": 3}, max_episode_steps=10)
    latency = {"mode": "modelled", "calibration": _calibration(tmp_path)}
    model = LatencySettings.from_config(latency).model
    first, again = _run(made, latency), _run(made, latency)
    assert [c.latency_s for c in first.calls] == [c.latency_s for c in again.calls]
    assert [c.work for c in first.calls] == [c.work for c in again.calls]
    np.testing.assert_array_equal(_executed(first), _executed(again))
    for call in first.calls:
        assert call.work["cloud_checks"] > 0 and call.work["point_distances"] > 0
        assert call.latency_s == pytest.approx(model.seconds(call.work, "waypoint"))
    assert first.calls[0].work["ik_solves"] == 2  # the start and the goal configuration


def test_the_main_jobs_dp_and_ompl_rows_run_under_latency_and_record_it(tiny_dp_checkpoint, tmp_path):
    env = {"max_episode_steps": 4, "point_cloud_size": 256}
    for method, checkpoint, settings in (("DP+Guidance", tiny_dp_checkpoint, {"planner": "lerobot_dp_guidance"}),
                                         ("OMPL (true geometry)", None, {"planner": "ompl_true_geometry"})):
        job = Job(method, TASK, (0,), settings, latency={"mode": "fixed", "periods": 1})
        (record,) = run_job(checkpoint, job, tmp_path, env, show_progress=False)
        assert record.latency_mode == "fixed" and record.mean_latency_s == pytest.approx(0.1), method
        assert record.held_s >= 0.1 - 1e-9, method  # the first plan's period at least


def test_the_ompl_oracle_and_bad_lerobot_eval_latency_fields_are_refused(setup):
    made = setup(None, {"planner": "ompl_oracle"}, max_episode_steps=3)
    with pytest.raises(ValueError, match="policy: expected a planner the latency-charged executor supports, got "
                                         "the OMPL oracle"):
        _run(made, {"mode": "fixed", "periods": 1})
    with pytest.raises(ValueError, match=r"latency.mode: expected one of \['fixed', 'modelled', 'measured'\], "
                                         r"got 'instant'"):
        PandaClutterEnvConfig(task=TASK, latency_mode="instant")
    with pytest.raises(ValueError, match="latency.periods: expected a finite number >= 0, got -1"):
        PandaClutterEnvConfig(task=TASK, latency_mode="fixed", latency_periods=-1)
    with pytest.raises(ValueError, match="latency_periods: expected none without latency_mode, got 2"):
        PandaClutterEnvConfig(task=TASK, latency_periods=2)
    with pytest.raises(ValueError, match="eval.batch_size: expected 1 with env.latency_mode .*, got 2"):
        PandaClutterEnvConfig(task=TASK, latency_mode="fixed", latency_periods=1).create_envs(2)


@pytest.mark.slow
def test_lerobot_eval_runs_the_latency_charged_executor(tiny_cape_checkpoint, tmp_path):
    def evaluate(name, *latency):
        output, metrics = tmp_path / name, tmp_path / f"{name}.jsonl"
        command = [
            os.path.join(os.path.dirname(sys.executable), "lerobot-eval"),
            f"--policy.path={tiny_cape_checkpoint}", "--policy.device=cpu", "--env.type=panda_clutter",
            f"--env.task={TASK}", "--env.max_episode_steps=6", "--env.point_cloud_size=256",
            f"--env.metrics_path={metrics}", "--env.render_height=48", "--env.render_width=64",
            "--eval.n_episodes=1", "--eval.batch_size=1", "--seed=0", f"--output_dir={output}", *latency,
        ]
        result = subprocess.run(command, capture_output=True, text=True, timeout=300,
                                env={**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"})
        assert result.returncode == 0, result.stderr[-3000:]
        info = json.loads((output / "eval_info.json").read_text())
        assert info["overall"]["n_episodes"] == 1
        (record,) = [json.loads(line) for line in metrics.read_text().splitlines()]
        return result.stderr + result.stdout, record

    logs, charged = evaluate("charged", "--env.latency_mode=fixed", "--env.latency_periods=2")
    # The executor's own account: the first plan arrives after 2 periods (held), the second call at period 4
    # (m = 2 periods of the chunk that took over at 2); nothing else held in 6 periods.
    assert "latency-charged episode (seed 0, fixed)" in logs
    assert "2 planner calls, mean latency 0.2 s, held 0.200 s" in logs
    _, synchronous = evaluate("synchronous")
    # The same episode; the charged one held still for its first plan's 2 periods, so its arm path differs.
    assert charged["seed"] == synchronous["seed"] == 0
    assert charged["path_length"] != synchronous["path_length"]
