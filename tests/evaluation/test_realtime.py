"""Latency-charged execution (`evaluation.realtime`): a real tiny `cape` checkpoint on the real MuJoCo env."""

import json

import numpy as np
import pytest
import torch
from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors
from lerobot.scripts.lerobot_eval import rollout

from lerobot_cape.evaluation import calibrate_latency
from lerobot_cape.evaluation.methods import Job
from lerobot_cape.evaluation.realtime import (
    CALIBRATION_VERSION,
    UNIT_COSTS,
    LatencyModel,
    LatencySettings,
    RealTimeExecutor,
)
from lerobot_cape.evaluation.reproduce import plan_jobs
from lerobot_cape.evaluation.runner import ENV_TYPE, load_policy, run_job

TASK, SEED, STEPS = "concept_full", 0, 10
PASS_TABLE = {"1": 2e-3, "4": 4e-3, "16": 8e-3, "64": 2e-2}  # seconds of one network pass by batch size
PERIOD_STEPS = 50  # physics steps of 2 ms in a 0.1 s control period


@pytest.fixture
def setup(tiny_cape_checkpoint):
    """`make(**overrides)` -> (env, policy, processors) as `runner.run_job` builds them."""
    made = []

    def make(max_episode_steps=STEPS, task=TASK, **overrides):
        env_cfg = make_env_config(ENV_TYPE, task=task, max_episode_steps=max_episode_steps, point_cloud_size=256)
        env = make_env(env_cfg, n_envs=1)[ENV_TYPE][0]
        made.append(env)
        policy, preprocessor, postprocessor = load_policy(tiny_cape_checkpoint, env_cfg,
                                                          {"planner": "cape", **overrides})
        env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
        return env, policy, (env_preprocessor, env_postprocessor, preprocessor, postprocessor)

    yield make
    for env in made:
        env.close()


def _run(setup_made, latency: dict, seed=SEED, **hooks):
    env, policy, processors = setup_made
    torch.manual_seed(seed)
    tcp = []
    episode = RealTimeExecutor(LatencySettings.from_config(latency)).run_episode(
        env, policy, *processors, seed,
        after_env_update=lambda e: tcp.append(np.asarray(e.call("_tcp_pose")[0]).copy()), **hooks)
    return episode, np.array(tcp)


def _calibration(tmp_path, **changes) -> str:
    costs = {"call": 1e-3, "cost_gradients": 1e-3, "nearest_queries": 1e-4, "nearest_points": 1e-6,
             "arm_predictions": 1e-4}
    data = {"version": CALIBRATION_VERSION, "unit_costs": costs, "network_pass_s": PASS_TABLE, **changes}
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(data))
    return str(path)


def test_fixed_latency_zero_reproduces_the_synchronous_rollouts_targets(setup):
    # The tiny checkpoint's history of H = 4 states, one per control period in both: the executor tells the
    # policy the states of the periods between its calls (`executed_states`).
    env, policy, processors = setup()
    assert policy.config.history_length > policy.config.m > 1
    torch.manual_seed(SEED)
    synchronous = rollout(env, policy, processors[0], processors[1], processors[2], processors[3], seeds=[SEED])
    episode, _ = _run((env, policy, processors), {"mode": "fixed", "periods": 0})

    assert episode.held_s == 0.0
    assert all(len(segments) == 1 for segments in episode.segments)  # every period one target, from its start
    targets = np.array([segments[0][1] for segments in episode.segments], dtype=np.float32)
    np.testing.assert_array_equal(targets, synchronous["action"][0, : len(targets)].numpy())
    assert [call.period for call in episode.calls] == list(range(0, len(targets), policy.config.m))


@pytest.mark.parametrize("periods, physics_step", [(0.16, 8), (0.9, 45)])
def test_the_arm_executes_the_previous_chunk_until_the_new_plan_takes_over_at_its_physics_step(
        setup, periods, physics_step):
    episode, _ = _run(setup(), {"mode": "fixed", "periods": periods})
    first, *replans = episode.calls
    assert first.takeover_step == physics_step and first.origin == 0  # planned from where the arm held
    assert episode.segments[0][0][1] is None  # nothing committed: held
    assert replans, "the episode re-planned"
    for previous, call in zip(episode.calls, replans, strict=False):
        assert call.delay == 0  # under one period: no whole period passes before the plan arrives
        assert call.takeover_step == call.period * PERIOD_STEPS + physics_step
        (begin, before), (switch, after) = episode.segments[call.period]
        # the committed (previous) chunk's target until the takeover, the new plan's own from then on
        assert (begin, switch) == (0, physics_step)
        np.testing.assert_array_equal(before, previous.targets[call.period - previous.origin])
        np.testing.assert_array_equal(after, call.targets[call.period - call.origin])
    assert episode.held_s == pytest.approx(physics_step * 0.002)  # the first plan's latency, nothing else


def test_a_16_ms_and_a_90_ms_planner_give_different_trajectories(setup):
    made = setup()
    _, fast = _run(made, {"mode": "fixed", "periods": 0.16})
    _, slow = _run(made, {"mode": "fixed", "periods": 0.9})
    common = min(len(fast), len(slow))  # one episode may end (collide, succeed) before the other
    assert common >= 4
    assert np.abs(fast[:common, :3] - slow[:common, :3]).max() > 1e-3


def test_a_latency_of_several_periods_commits_them_and_tells_the_planner(setup):
    episode, _ = _run(setup(max_episode_steps=14), {"mode": "fixed", "periods": 2.5})
    first, second = episode.calls[:2]
    assert first.takeover_step == 125 and first.origin == 2  # held 2.5 periods, then planned from there
    assert second.period == 4 and second.delay == 2  # periods 4 and 5 pass whole before it arrives
    assert second.takeover_step == 4 * PERIOD_STEPS + 125
    for period in (4, 5):  # the committed prefix is executed, not replaced
        assert len(episode.segments[period]) == 1
        np.testing.assert_array_equal(episode.segments[period][0][1], first.targets[period - first.origin])
    assert [begin for begin, _ in episode.segments[6]] == [0, 25]


def test_with_no_committed_plan_the_arm_holds_still_and_the_hold_is_counted(setup):
    episode, tcp = _run(setup(max_episode_steps=5), {"mode": "fixed", "periods": 3})
    assert list(episode.segments[:3]) == [[(0, None)]] * 3
    np.testing.assert_allclose(tcp[:4, :3], np.repeat(tcp[:1, :3], 4, axis=0), atol=1e-6)  # no jump, no drift
    assert episode.held_s == pytest.approx(0.3)
    assert np.abs(tcp[4, :3] - tcp[0, :3]).max() > 1e-4  # the plan moved it once it arrived


def test_a_plan_that_runs_out_before_the_next_leaves_its_last_target_and_counts_as_held(setup):
    # "mpd" plans once: its 15 targets run out and the last is held until the horizon. (An episode whose
    # random tiny plan collides before then shows nothing: this one, on Env2, reaches the horizon.)
    episode, _ = _run(setup(max_episode_steps=18, task="easy_full", planner="mpd"), {"mode": "fixed", "periods": 0},
                      seed=8)
    (call,) = episode.calls
    executed = [segments[0][1] for segments in episode.segments]
    assert len(executed) > len(call.targets), episode.outcome
    assert all(np.array_equal(target, call.targets[-1]) for target in executed[len(call.targets):])
    assert episode.held_s == pytest.approx(0.1 * (len(executed) - len(call.targets)))


def test_modelled_latency_charges_each_calls_counted_work_and_a_rerun_is_identical(setup, tmp_path):
    made = setup()
    latency = {"mode": "modelled", "calibration": _calibration(tmp_path)}
    model = LatencySettings.from_config(latency).model
    first, first_tcp = _run(made, latency)
    again, again_tcp = _run(made, latency)
    assert [c.latency_s for c in first.calls] == [c.latency_s for c in again.calls]
    assert [c.takeover_step for c in first.calls] == [c.takeover_step for c in again.calls]
    np.testing.assert_array_equal(first_tcp, again_tcp)
    for call in first.calls:
        assert call.work["network_calls"] > 0
        assert call.latency_s == pytest.approx(model.seconds(call.work))
    # A first plan (T denoising steps) costs more than a refinement (delta steps).
    assert first.calls[0].latency_s > first.calls[1].latency_s


@pytest.mark.parametrize("latency, message", [
    ({"mode": "instant"}, r"latency.mode: expected one of \['fixed', 'modelled', 'measured'\], got 'instant'"),
    ({"mode": "fixed", "periods": -1}, r"latency.periods: expected a finite number >= 0, got -1"),
    ({"mode": "fixed"}, r"latency.periods: expected a number of control periods >= 0 for mode 'fixed', got none"),
    ({"mode": "measured", "periods": 2}, r"latency.periods: expected none for mode 'measured'"),
    ({"mode": "modelled"}, r"latency.calibration: expected a calibration file for mode 'modelled', got none"),
    ({"mode": "fixed", "periods": 1, "delay": 2}, r"latency: expected keys among .*, got \['delay'\]"),
])
def test_bad_latency_settings_are_refused_naming_the_field(latency, message):
    with pytest.raises(ValueError, match=message):
        LatencySettings.from_config(latency)


def test_a_calibration_of_another_version_or_missing_a_unit_cost_is_refused(tmp_path):
    with pytest.raises(ValueError, match=rf"version: expected {CALIBRATION_VERSION}, got 0"):
        LatencyModel.load(_calibration(tmp_path, version=0))
    path = tmp_path / "partial.json"
    path.write_text(json.dumps({"version": CALIBRATION_VERSION, "unit_costs": {"call": 1e-3}}))
    with pytest.raises(ValueError, match=r"unit_costs: expected every unit cost .*, got none for \['cost_gradients'"):
        LatencySettings.from_config({"mode": "modelled", "calibration": str(path)})
    with pytest.raises(ValueError, match="latency.calibration: expected a calibration file .* no such file"):
        LatencySettings.from_config({"mode": "modelled", "calibration": str(tmp_path / "missing.json")})
    negative = _calibration(tmp_path, unit_costs=dict.fromkeys(UNIT_COSTS, -1.0))
    with pytest.raises(ValueError, match=r"unit_costs.call: expected a finite number >= 0, got -1.0"):
        LatencyModel.load(negative)


def test_the_calibration_command_writes_a_file_the_modelled_mode_reads_and_prints_its_fit(
        tiny_cape_checkpoint, tmp_path, capsys):
    out = tmp_path / "calibration.json"
    calibrate_latency.main(["--policy-path", str(tiny_cape_checkpoint), "--methods", "CAPE (paper)",
                            "--task", TASK, "--episodes", "2", "--max-episode-steps", "12",
                            "--point-cloud-size", "256", "--out", str(out)])
    printed = capsys.readouterr().out
    assert "in_sample:" in printed and "|modelled/measured - 1| median" in printed
    model = LatencySettings.from_config({"mode": "modelled", "calibration": str(out)}).model
    assert set(model.unit_costs) == set(UNIT_COSTS)
    fit = model.calibration["fit"]["in_sample"]
    assert fit["calls"] >= 4 and 0.5 < fit["total_ratio"] < 2.0


def test_extending_a_calibration_fits_only_the_missing_unit_costs_and_keeps_the_rest(
        tiny_cape_checkpoint, tiny_dp_row_checkpoints, tmp_path, capsys):
    # A run first invoked without the DP rows' checkpoint: its calibration has no DP costs; adding them later
    # must leave every latency already modelled under it as it was.
    out = tmp_path / "calibration.json"
    common = ["--policy-path", str(tiny_cape_checkpoint), "--task", TASK, "--episodes", "2",
              "--max-episode-steps", "12", "--point-cloud-size", "256", "--out", str(out)]
    calibrate_latency.main([*common, "--methods", "CAPE (paper)"])
    before = json.loads(out.read_text())
    with pytest.raises(ValueError, match="unit_costs: expected every unit cost of planner 'lerobot_dp_guidance'"):
        LatencySettings.from_config({"mode": "modelled", "calibration": str(out)}).require_planners(
            ["lerobot_dp_guidance"])
    capsys.readouterr()

    calibrate_latency.main([*common, "--methods", "DP", "--dp-policy-path", str(tiny_dp_row_checkpoints["DP"]),
                            "--extend", str(out)])
    assert "extended with ['dp_call', 'dp_network_calls', 'dp_network_waypoints']" in capsys.readouterr().out
    after = json.loads(out.read_text())
    assert {k: after["unit_costs"][k] for k in before["unit_costs"]} == before["unit_costs"]
    assert after["fit"] == before["fit"] and after["machine"] == before["machine"]
    (extension,) = after["extensions"]
    assert set(extension["unit_costs"]) == {"dp_call", "dp_network_calls", "dp_network_waypoints"}
    assert extension["methods"] == ["DP"] and extension["fit"]["rows"]["DP"]["calls"] >= 1
    assert extension["speed_check"]["median_ratio"] > 0  # the cape network timed again beside the DP rows
    settings = LatencySettings.from_config({"mode": "modelled", "calibration": str(out)})
    settings.require_planners(["cape", "lerobot_dp", "lerobot_dp_guidance"])
    with pytest.raises(ValueError, match=r"--extend: expected rows whose unit costs the calibration lacks, got "
                                         r"\['CAPE \(paper\)'\]"):
        calibrate_latency.main([*common, "--methods", "CAPE (paper)", "--extend", str(out)])
    assert json.loads(out.read_text()) == after  # a refused extension writes nothing


def test_an_extension_timed_on_a_faster_machine_is_priced_in_the_calibrations_seconds(tiny_dp_row_checkpoints,
                                                                                       tmp_path, monkeypatch):
    # The file was fitted on a machine where the cape network's passes took twice what they take here: the DP
    # calls timed here are divided by the speed check's ratio, so the added costs are the file machine's.
    from lerobot_cape.evaluation.realtime import CHUNKED, PlannerCall

    truth = {"dp_call": 4e-3, "dp_network_calls": 2e-3, "dp_network_waypoints": 1e-5}
    rng = np.random.default_rng(1)
    calls = []
    for _ in range(12):
        work = {"dp_network_calls": int(rng.integers(5, 60)), "dp_network_waypoints": int(rng.integers(50, 4000))}
        here = (truth["dp_call"] + sum(truth[item] * n for item, n in work.items())) / 2  # twice as fast here
        calls.append(("DP", PlannerCall(0, 0, here, 0, work, 0, np.zeros((1, 9)), CHUNKED)))
    existing = {"version": CALIBRATION_VERSION, "unit_costs": {"call": 1e-3, "cost_gradients": 1e-4,
                                                               "nearest_queries": 1e-5, "nearest_points": 1e-7,
                                                               "arm_predictions": 1e-5},
                "network_pass_s": {"1": 4e-3, "16": 2e-2}, "fit": {"in_sample": None, "held_out": None, "rows": {}}}
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(existing))
    monkeypatch.setattr(calibrate_latency, "measure_calls", lambda *args, **kwargs: calls)
    monkeypatch.setattr(calibrate_latency, "time_network_passes",
                        lambda policy_path, sizes: {size: existing["network_pass_s"][str(size)] / 2 for size in sizes})
    calibrate_latency.main(["--policy-path", str(tmp_path), "--methods", "DP",
                            "--dp-policy-path", str(tiny_dp_row_checkpoints["DP"]),
                            "--extend", str(path), "--out", str(path)])
    (extension,) = json.loads(path.read_text())["extensions"]
    assert extension["speed_check"]["median_ratio"] == pytest.approx(0.5)
    for item, cost in extension["unit_costs"].items():
        assert cost == pytest.approx(truth[item], rel=1e-6), item


def test_a_fit_with_fixed_unit_costs_recovers_the_others_from_what_is_left():
    from lerobot_cape.evaluation.realtime import CHUNKED, PlannerCall

    truth = {"dp_call": 4e-3, "dp_network_calls": 2e-3, "dp_network_waypoints": 1e-4, "cost_gradients": 5e-4,
             "nearest_queries": 1e-5, "nearest_points": 1e-7}
    fixed = {item: truth[item] for item in ("cost_gradients", "nearest_queries", "nearest_points")}
    rng = np.random.default_rng(0)
    calls = []
    for _ in range(30):
        work = {"dp_network_calls": int(rng.integers(5, 60)), "dp_network_waypoints": int(rng.integers(5, 400)),
                "cost_gradients": int(rng.integers(0, 40)), "nearest_queries": int(rng.integers(0, 40)),
                "nearest_points": int(rng.integers(0, 10000))}
        seconds = truth["dp_call"] + sum(truth[item] * n for item, n in work.items())
        calls.append(PlannerCall(0, 0, seconds, 0, work, 0, np.zeros((1, 9)), CHUNKED))
    fitted = calibrate_latency.fit_unit_costs(calls, fixed=fixed)
    assert set(fitted) == {"dp_call", "dp_network_calls", "dp_network_waypoints"}
    for item, cost in fitted.items():
        assert cost == pytest.approx(truth[item], rel=1e-6)


def test_reproduce_charges_the_configs_latency_to_every_job_and_records_it(tiny_cape_checkpoint, tmp_path):
    config = {"table": {"episodes": 1, "tasks": [TASK], "methods": ["CAPE (paper)"]}}
    (synchronous,) = plan_jobs(config)
    (charged,) = plan_jobs({**config, "latency": {"mode": "fixed", "periods": 1}})
    assert synchronous.latency == {} and charged.latency == {"mode": "fixed", "periods": 1}
    assert charged.name == synchronous.name + "-latency_fixed1"
    with pytest.raises(ValueError, match="latency.periods: expected a finite number >= 0, got -0.5"):
        plan_jobs({**config, "latency": {"mode": "fixed", "periods": -0.5}})

    env = {"max_episode_steps": 4, "point_cloud_size": 256}
    (plain,) = run_job(tiny_cape_checkpoint, Job("CAPE (paper)", TASK, (0,), {"planner": "cape"}), tmp_path, env,
                       show_progress=False)
    assert plain.latency_mode is None and plain.held_s is None
    job = Job("CAPE (paper)", TASK, (0,), {"planner": "cape"}, latency={"mode": "fixed", "periods": 1})
    (record,) = run_job(tiny_cape_checkpoint, job, tmp_path, env, show_progress=False)
    assert record.latency_mode == "fixed" and record.mean_latency_s == pytest.approx(0.1)
    assert record.held_s == pytest.approx(0.1)  # the first plan's period
    line = json.loads((tmp_path / "episodes" / f"{job.name}.jsonl").read_text())
    assert {"latency_mode", "latency_s", "mean_latency_s", "held_s", "time_to_goal_s"} <= set(line)
