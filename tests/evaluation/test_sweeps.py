"""The validation sweeps of the baseline rows (issue 24): the bundled sweep configs plan every point on validation
layouts, and one tiny run of them (two real DP trainings, the MPD and OMPL rows) records each point's settings
and names each row's best setting."""

import json
from pathlib import Path

import pytest

from lerobot_cape.evaluation import reproduce
from lerobot_cape.evaluation.report import main as report_main, sweep_summaries, sweep_summary
from lerobot_cape.evaluation.reproduce import (
    check_dp_chunk,
    plan_jobs,
    resolve_config,
    sweep_points,
    trained_dp_chunk,
)

TASKS = ["concept_full", "medium_wrist", "crossing_full"]  # Env1, Env3 wrist, a moving scene
CHUNKS = {(16, 8), (32, 16), (64, 32)}


def _config(name: str) -> dict:
    return json.loads(resolve_config(name).read_text())


def _points(jobs, method: str, *keys) -> dict:
    """{task: [the point's values of `keys`, per job]} of one method's jobs."""
    points: dict = {}
    for job in jobs:
        if job.method == method:
            points.setdefault(job.task, []).append(tuple(job.overrides[k] for k in keys))
    return points


def test_the_dp_sweep_trains_each_chunk_on_the_full_runs_data_and_steps_and_crosses_guidance_strength():
    config = _config("sweep_dp")
    full = _config("reproduce_full")
    assert config["data"] == full["data"] and config["train_dp"] == full["train_dp"]  # same demonstrations, steps
    jobs = plan_jobs(config)
    assert all(len(job.episodes) == 20 and job.study.startswith("sweep_dp") for job in jobs)
    dp = _points(jobs, "DP", "horizon", "n_action_steps")
    assert sorted(dp) == sorted(TASKS) and all(set(p) == CHUNKS and len(p) == 3 for p in dp.values())
    guided = _points(jobs, "DP+Guidance", "horizon", "n_action_steps", "guidance_scale")
    scales = config["sweeps"]["dp_guidance"]["grid"]["guidance_scale"]
    assert len(scales) == 3 and min(scales) < config["inference"]["guidance_scale"] < max(scales)
    assert all(set(p) == {(*c, s) for c in CHUNKS for s in scales} for p in guided.values())
    for chunk in CHUNKS:
        check_dp_chunk(config, chunk)  # LeRobot accepts every point
    assert trained_dp_chunk(config) == (64, 32)  # the table's training is the (64, 32) point


def test_the_mpd_and_ompl_sweeps_cover_their_grids_on_every_cell():
    jobs = plan_jobs(_config("sweep_mpd"))
    assert all(set(p) == {(4,), (16,), (64,)} for p in _points(jobs, "MPD", "plan_candidates").values())
    refine = _points(jobs, "MPD+Refine", "plan_candidates", "m")
    assert sorted(refine) == sorted(TASKS)
    staged = {(4, 1), (4, 2), (4, 4), (16, 2), (64, 2)}  # m at K 4, then K at m 2
    assert all(set(p) == staged for p in refine.values())
    jobs = plan_jobs(_config("sweep_ompl"))
    ompl = _points(jobs, "OMPL (observed cloud)", "plan_time_limit_s", "m")
    assert sorted(ompl) == sorted(TASKS)
    staged = {(0.25, None), (0.25, 2), (0.25, 8), (1.0, 8), (4.0, 8)}  # the rule at 0.25 s, then the budget at m 8
    assert all(set(p) == staged for p in ompl.values())
    assert len({job.name for job in jobs}) == len(jobs) == 15  # one file per point and task


def test_a_sweep_runs_point_by_point_cheapest_first_so_a_run_cut_short_has_whole_points():
    jobs = plan_jobs(_config("sweep_mpd"))
    refine = [(job.overrides["plan_candidates"], job.overrides["m"], job.task) for job in jobs
              if job.method == "MPD+Refine"]
    points = list(dict.fromkeys(p[:2] for p in refine))
    assert points == [(4, 1), (4, 2), (4, 4), (16, 2), (64, 2)]  # K = 64 (the slowest) last
    # Every task of a point before the next point starts.
    assert refine == [(*point, task) for point in points for task in TASKS]


def test_the_mpd_sweep_runs_the_rows_as_the_table_and_a_sweep_leaves_out_the_settings_it_names():
    config = _config("sweep_mpd")
    settings = {(job.method, job.task): job.settings for job in plan_jobs(config)}
    # The table's time-indexed guidance in the full regime, none under the wrist camera.
    assert settings[("MPD+Refine", "crossing_full")]["obstacle_motion"] == "point_identity"
    assert "obstacle_motion" not in settings[("MPD+Refine", "medium_wrist")]
    for sweep in config["sweeps"].values():
        sweep["without"] = ["obstacle_motion", "motion_horizon_s"]
    for job in plan_jobs(config):
        assert "obstacle_motion" not in job.settings and "motion_horizon_s" not in job.settings
    config["sweeps"]["mpd"]["without"] = "obstacle_motion"
    with pytest.raises(ValueError, match="sweeps.mpd.without: expected a list of setting names, got 'obstacle_motion'"):
        plan_jobs(config)


def test_a_sweep_runs_on_validation_layouts_only():
    config = {**_config("sweep_ompl"), "env": {"layout_split": "eval"}}
    with pytest.raises(ValueError, match="env.layout_split: a config with sweeps runs on validation layouts only"):
        plan_jobs(config)


def test_a_chunk_lerobot_refuses_fails_before_training():
    config = _config("sweep_dp")  # down_dims of 3 stages: horizons in multiples of 8; n_obs_steps 2
    with pytest.raises(ValueError, match=r"horizon: expected a multiple of 2\*\*len\(down_dims\) = 8"):
        check_dp_chunk(config, (20, 8))
    with pytest.raises(ValueError, match=r"n_action_steps: expected 1..horizon - n_obs_steps \+ 1 = 15"):
        check_dp_chunk(config, (16, 16))
    with pytest.raises(ValueError, match="expected horizon and n_action_steps together"):
        sweep_points("dp", {"horizon": [16, 32]})
    assert sweep_points("x", {"a": [{"h": 1, "n": 2}, {"h": 3, "n": 4}], "b": [5, 6]}) == [
        {"h": 1, "n": 2, "b": 5}, {"h": 1, "n": 2, "b": 6}, {"h": 3, "n": 4, "b": 5}, {"h": 3, "n": 4, "b": 6}]


def test_a_staged_grid_runs_each_stage_in_order_and_a_shared_point_once():
    stages = [{"plan_candidates": [4], "m": [1, 2, 4]}, {"plan_candidates": [4, 16, 64], "m": [2]}]
    assert sweep_points("mpd_refine", stages) == [
        {"plan_candidates": 4, "m": 1}, {"plan_candidates": 4, "m": 2}, {"plan_candidates": 4, "m": 4},
        {"plan_candidates": 16, "m": 2}, {"plan_candidates": 64, "m": 2}]
    with pytest.raises(ValueError, match=r"sweeps.mpd_refine.grid\[1\]: expected an object of axes"):
        sweep_points("mpd_refine", [stages[0], [16, 64]])
    with pytest.raises(ValueError, match="expected a grid or a non-empty list of grids, got"):
        sweep_points("mpd_refine", [])


def test_the_bundled_mpd_refine_sweep_is_a_coordinate_search_from_k4():
    grid = _config("sweep_mpd")["sweeps"]["mpd_refine"]["grid"]
    points = sweep_points("mpd_refine", grid)
    assert points[:3] == [{"plan_candidates": 4, "m": m} for m in (1, 2, 4)]
    assert {p["plan_candidates"] for p in points} == {4, 16, 64} and {p["m"] for p in points} == {1, 2, 4}


def _record(k: int, outcome: str, seconds: float) -> dict:
    return {"study": "sweep_mpd", "method": "MPD", "task": "concept_full", "seed": 0, "outcome": outcome,
            "overrides": {"planner": "mpd", "plan_candidates": k}, "first_plan_s": [seconds], "refinement_s": [],
            "steps": 10, "hand_collision": False, "path_length": 1.0, "turning_angle": 0.0,
            "mean_squared_jerk": 0.0}


def test_the_best_point_has_the_highest_sr_and_a_tie_goes_to_the_faster_call():
    records = [_record(4, "collision", 0.1), _record(16, "success", 0.5), _record(64, "success", 0.9)]
    best = sweep_summary(records, {"plan_candidates": [4, 16, 64]})["best"]["MPD"]
    assert best["settings"] == {"plan_candidates": 16} and "tied with 1 other" in best["why"]
    records[0]["outcome"] = "success"
    assert sweep_summary(records)["best"]["MPD"]["settings"] == {"plan_candidates": 4}


def test_a_point_cut_short_inside_a_task_does_not_compete():
    records = [_record(4, "success", 0.1), _record(4, "collision", 0.1), _record(16, "success", 0.5)]
    records[1]["seed"] = 1  # K 4 ran two episodes (SR 0.5), K 16 only the first (SR 1.0)
    summary = sweep_summary(records, {"plan_candidates": [4, 16]})
    assert [p["cells"]["concept_full"]["episodes"] for p in summary["points"]] == [2, 1]
    assert summary["best"]["MPD"]["settings"] == {"plan_candidates": 4}


def test_records_of_a_point_outside_a_staged_grid_are_left_out_of_its_summary():
    records = [_record(4, "success", 0.1), _record(16, "success", 0.5), _record(64, "collision", 0.9)]
    for r, m in zip(records, (2, 1, 2), strict=True):
        r["study"], r["method"], r["overrides"]["m"] = "sweep_mpd_refine", "MPD+Refine", m
    grid = [{"plan_candidates": [4], "m": [2]}, {"plan_candidates": [64], "m": [2]}]
    summary = sweep_summaries(records, {"mpd_refine": {"grid": grid}})["mpd_refine"]
    assert summary["settings"] == ["plan_candidates", "m"]
    assert [p["settings"] for p in summary["points"]] == [{"plan_candidates": 4, "m": 2},
                                                           {"plan_candidates": 64, "m": 2}]
    assert summary["best"]["MPD+Refine"]["settings"] == {"plan_candidates": 4, "m": 2}


def test_a_points_planning_call_is_priced_at_a_latency_calibration_from_its_counted_work():
    from lerobot_cape.evaluation.realtime import LatencyModel

    records = [_record(16, "success", 0.5), _record(16, "collision", 0.7)]
    records[0]["work"] = {"network_calls": 25, "network_rows": 100, "network_calls_b4": 25}
    records[1]["work"] = {"network_calls": 25, "network_rows": 100, "network_calls_b4": 25, "cost_gradients": 10}
    records[1]["refinement_s"] = [0.1]  # a second call: three in all
    model = LatencyModel({"call": 0.002, "cost_gradients": 0.003}, network_pass_s={1: 0.001, 16: 0.004})
    point = sweep_summary(records, {"plan_candidates": [16]}, model)["points"][0]
    # per call: 0.002 + (50 passes at batch 4 (0.0016 s, between the table's 1 and 16) + 10 * 0.003) / 3 s
    assert point["modelled_ms_per_call"] == pytest.approx(1000 * (0.002 + (50 * 0.0016 + 0.03) / 3))
    assert sweep_summary(records, {"plan_candidates": [16]})["points"][0]["modelled_ms_per_call"] is None
    del records[0]["work"]["network_calls_b4"]  # from before the passes' batch sizes were kept: not priced
    assert sweep_summary(records, {"plan_candidates": [16]}, model)["points"][0]["modelled_ms_per_call"] is None
    del records[0]["work"]  # a record from before the counts were kept: not priced
    assert sweep_summary(records, {"plan_candidates": [16]}, model)["points"][0]["modelled_ms_per_call"] is None


# --- one tiny run of the bundled sweeps -------------------------------------------------------------------

def _tiny(tmp: Path) -> Path:
    """The bundled sweeps at smoke size in one config, 2 episodes on Env1 per point: two chunks of the DP sweep
    (two real, tiny lerobot-train trainings), DP+Guidance at the first chunk and two strengths, two K of the
    MPD sweep, MPD+Refine at two m, two budgets of the OMPL sweep."""
    smoke = _config("reproduce_smoke")
    dp, mpd, ompl = _config("sweep_dp"), _config("sweep_mpd"), _config("sweep_ompl")
    sweeps = {**dp["sweeps"], **mpd["sweeps"], **ompl["sweeps"]}
    sweeps["dp"]["grid"]["chunk"] = sweeps["dp"]["grid"]["chunk"][:2]
    sweeps["dp_guidance"]["grid"] = {"chunk": sweeps["dp"]["grid"]["chunk"][:1],
                                     "guidance_scale": sweeps["dp_guidance"]["grid"]["guidance_scale"][:2]}
    sweeps["mpd"]["grid"]["plan_candidates"] = sweeps["mpd"]["grid"]["plan_candidates"][:2]
    sweeps["mpd_refine"]["grid"] = {"plan_candidates": [4], "m": [1, 2]}
    sweeps["ompl"]["grid"] = {"plan_time_limit_s": [0.25, 1.0], "m": [None]}
    for sweep in sweeps.values():
        sweep.update(tasks=["concept_full"], episodes=2)
    config = {**dp, "data": {"num_trajectories": 8, "seed": 0}, "train_dp": smoke["train_dp"],
              "env": {**dp["env"], "max_episode_steps": 12}, "sweeps": sweeps}
    path = tmp / "tiny_sweeps.json"
    path.write_text(json.dumps(config, indent=2))
    return path


@pytest.fixture(scope="module")
def tiny_sweeps(tmp_path_factory, tiny_cape_checkpoint):
    tmp = tmp_path_factory.mktemp("sweeps")
    out = tmp / "out"
    argv = ["--config", str(_tiny(tmp)), "--out", str(out),
            "--policy-path", str(tiny_cape_checkpoint)]
    reproduce.main(argv)
    return out, argv


@pytest.mark.slow
def test_each_point_ran_with_its_settings_and_each_chunk_was_trained(tiny_sweeps):
    out, _ = tiny_sweeps
    results = json.loads((out / "results.json").read_text())
    sweeps = results["sweeps"]
    assert {name: len(s["points"]) for name, s in sweeps.items()} == {
        "dp": 2, "dp_guidance": 2, "mpd": 2, "mpd_refine": 2, "ompl": 2}
    assert results["run"]["layout_split"] == "validation" and results["table_one"] == {}
    for chunk in ((16, 8), (32, 16)):
        trained = json.loads((out / f"dp_guidance_h{chunk[0]}_a{chunk[1]}" / "config.json").read_text())
        assert (trained["horizon"], trained["n_action_steps"]) == chunk
    assert not (out / "train").exists()  # CAPE came from --policy-path: nothing else trained
    records = [json.loads(line) for path in (out / "episodes").glob("sweep_*.jsonl")
               for line in path.read_text().splitlines()]
    assert len(records) == 10 * 2
    for sweep in sweeps.values():
        for point in sweep["points"]:
            assert point["episodes"] == 2 and point["cells"]["concept_full"]["episodes"] == 2
            own = [r for r in records if r["method"] == point["method"]
                   and all(r["overrides"][k] == v for k, v in point["settings"].items())]
            assert len(own) == 2
            for record in own:  # what the policy ran with, not only what was asked
                assert {k: record["effective"][k] for k in point["settings"]} == point["settings"]
    assert {p["settings"]["plan_time_limit_s"] for p in sweeps["ompl"]["points"]} == {0.25, 1.0}
    assert all(r["effective"]["guidance_scale"] == 0.0 for r in records if r["method"] == "DP")
    assert {r["effective"]["guidance_scale"] for r in records if r["method"] == "DP+Guidance"} == {0.02, 0.05}
    assert {r["effective"]["m"] for r in records if r["method"] == "MPD+Refine"} == {1, 2}


@pytest.mark.slow
def test_the_report_names_each_rows_best_point_from_the_results(tiny_sweeps, capsys):
    out, _ = tiny_sweeps
    sweeps = json.loads((out / "results.json").read_text())["sweeps"]
    for name, method in (("dp", "DP"), ("mpd", "MPD"), ("ompl", "OMPL (observed cloud)")):
        best = sweeps[name]["best"][method]
        points = [p for p in sweeps[name]["points"] if p["method"] == method]
        top = max(p["mean_SR"] for p in points)
        assert best["mean_SR"] == top and best["settings"] in [p["settings"] for p in points if p["mean_SR"] == top]
        fastest = min(p["plan_ms_per_call"] for p in points if p["mean_SR"] == top)
        assert best["plan_ms_per_call"] == fastest
    capsys.readouterr()
    report_main([str(out), "--sweeps"])
    page = capsys.readouterr().out
    assert page.count("### Sweep `") == 5 and "| DP | 16 | 8 |" in page and "| DP | 32 | 16 |" in page
    best = sweeps["dp"]["best"]["DP"]["settings"]
    assert f"Best DP: horizon={best['horizon']}, n_action_steps={best['n_action_steps']} (" in page
    assert "Best OMPL (observed cloud): plan_time_limit_s=" in page and "## Validation sweeps" in (
        out / "results.md").read_text()


@pytest.mark.slow
def test_the_report_prices_each_points_planning_at_a_calibration(tiny_sweeps, capsys, tmp_path):
    from lerobot_cape.evaluation.realtime import ALL_UNIT_COSTS, CALIBRATION_VERSION

    out, _ = tiny_sweeps
    records = [json.loads(line) for path in (out / "episodes").glob("sweep_*.jsonl")
               for line in path.read_text().splitlines()]
    assert all(r["work"] for r in records)  # every row counted its planning work
    calibration = tmp_path / "calibration.json"
    calibration.write_text(json.dumps({"version": CALIBRATION_VERSION, "unit_costs": dict.fromkeys(ALL_UNIT_COSTS, 1e-4),
                                       "network_pass_s": {"1": 1e-3, "4": 2e-3, "16": 4e-3}}))
    capsys.readouterr()
    report_main([str(out), "--sweeps", "--calibration", str(calibration)])
    page = capsys.readouterr().out
    assert page.count("### Sweep `") == 5 and page.count("modelled ms per call") == 5
    with pytest.raises(SystemExit):
        report_main([str(out), "--calibration", str(calibration)])  # only with --sweeps


@pytest.mark.slow
def test_a_rerun_reuses_the_trainings_and_the_episodes(tiny_sweeps, capsys):
    out, argv = tiny_sweeps
    before = {p.name: p.read_text() for p in (out / "episodes").glob("*.jsonl")}
    capsys.readouterr()
    reproduce.main(argv)
    printed = capsys.readouterr().out
    assert "[train_dp_h16_a8] reusing" in printed and "[train_dp_h32_a16] reusing" in printed
    assert "[eval] 0 jobs, 0 episodes" in printed
    assert {p.name: p.read_text() for p in (out / "episodes").glob("*.jsonl")} == before
