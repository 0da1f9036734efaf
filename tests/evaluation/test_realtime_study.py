"""The real-time study's jobs (issue 21, item 4): every row with no latency and at its own modelled latency on the
real-time cells, the oracle without latency on the moving scenes only, the latency sweep at forced latencies, one
video per row, Table I's no-latency jobs shared rather than run twice, and bad settings refused by name."""

import json
from pathlib import Path

import pytest

from lerobot_cape.evaluation.methods import METHODS, MOVING_TASKS, ORACLE, REALTIME_CELLS, ROWS
from lerobot_cape.evaluation.reproduce import CALIBRATION_FILE, plan_jobs, resolve_config


def _full_with_realtime() -> dict:
    config = json.loads(resolve_config("reproduce_full").read_text())
    assert "realtime" in config, "the full run carries the real-time study"
    return config


def test_every_row_runs_each_real_time_cell_with_no_latency_and_at_its_own_modelled_latency(tmp_path):
    config = _full_with_realtime()
    jobs = plan_jobs(config, tmp_path)
    realtime = config["realtime"]
    tasks = realtime.get("tasks", [c.task for c in REALTIME_CELLS])
    assert set(tasks) == {c.task for c in REALTIME_CELLS}
    calibration = str(tmp_path / CALIBRATION_FILE)
    for task in tasks:
        for method in ROWS:
            cell = [j for j in jobs if j.method == method and j.task == task and j.study in ("table", "realtime")]
            none = [j for j in cell if not j.latency]
            own = [j for j in cell if j.latency]
            if method == ORACLE:
                assert (len(none), len(own)) == ((1, 0) if task in MOVING_TASKS else (0, 0)), task
                continue
            assert len(none) == 1 and len(own) == 1, (method, task)
            assert own[0].latency == {"mode": "modelled", "calibration": calibration}
            assert own[0].study == "realtime" and len(own[0].episodes) == 100
            # Table I's static cells are the real-time table's no-latency cells: one job, not two.
            table_cell = task in {"medium_full", "hard_full", "medium_wrist"}
            assert none[0].study == ("table" if table_cell else "realtime"), (method, task)
    names = [j.name for j in jobs]
    assert len(names) == len(set(names))


def test_the_latency_sweep_forces_each_latency_on_every_row_but_the_oracle(tmp_path):
    config = _full_with_realtime()
    sweep = config["realtime"]["latency_sweep"]
    jobs = [j for j in plan_jobs(config, tmp_path) if j.study == "latency_sweep"]
    periods = sweep.get("periods", [0, 1, 2, 4, 8])
    assert periods == [0, 1, 2, 4, 8]
    assert {j.task for j in jobs} == set(sweep["tasks"]) and set(sweep["tasks"]) <= set(MOVING_TASKS)
    assert {j.method for j in jobs} == set(METHODS)  # not the oracle: its schedule starts at t = 0
    for task in sweep["tasks"]:
        for method in METHODS:
            forced = sorted(j.latency["periods"] for j in jobs if j.task == task and j.method == method)
            assert forced == periods and all(j.latency["mode"] == "fixed" for j in jobs)


def test_one_video_per_row_on_the_video_scene(tmp_path):
    config = _full_with_realtime()
    task = config["realtime"]["videos"]["task"]
    videos = [j for j in plan_jobs(config, tmp_path) if j.study == "realtime" and j.videos]
    assert sorted(j.method for j in videos) == sorted(ROWS) and {j.task for j in videos} == {task}
    assert all(j.latency for j in videos if j.method != ORACLE)  # each at its own latency


def test_a_top_level_latency_leaves_the_real_time_jobs_their_own(tmp_path):
    config = {"realtime": {"tasks": ["crossing_full"], "methods": ["CAPE", ORACLE], "episodes": 2},
              "latency": {"mode": "fixed", "periods": 1},
              "table": {"episodes": 2, "tasks": ["concept_full"], "methods": ["CAPE"]}}
    jobs = plan_jobs(config, tmp_path)
    by = {(j.study, j.method, j.task, json.dumps(j.latency, sort_keys=True)) for j in jobs}
    fixed = json.dumps({"mode": "fixed", "periods": 1}, sort_keys=True)
    assert ("table", "CAPE", "concept_full", fixed) in by
    assert ("realtime", "CAPE", "crossing_full", "{}") in by
    assert ("realtime", ORACLE, "crossing_full", "{}") in by
    assert len(jobs) == 4


@pytest.mark.parametrize(("realtime", "match"), [
    ({"tasks": ["concept_full"]}, r"realtime.tasks: expected real-time cells among .* got \['concept_full'\]"),
    ({"methods": ["CAPE", "RRT*"]}, r"realtime.methods: expected rows among .* got \['CAPE', 'RRT\*'\]"),
    ({"speed": 1}, r"realtime: expected keys among .* got \['speed'\]"),
    ({"tasks": ["crossing_full"], "videos": {"task": "late_full"}},
     r"realtime.videos.task: expected one of realtime.tasks \['crossing_full'\], got 'late_full'"),
    ({"latency_sweep": {"methods": [ORACLE]}}, r"realtime.latency_sweep.methods: expected rows among"),
    ({"latency": {"mode": "later"}}, r"latency.mode: expected one of .* got 'later'"),
    ({"latency": {"mode": "fixed", "periods": -1}}, r"latency.periods"),
    ({"episodes": 0}, r"realtime.episodes: expected 1..100 episodes per cell, got 0"),
    ({"latency_sweep": {"periods": [0, -2]}},
     r"realtime.latency_sweep.periods: expected a non-empty list of latencies >= 0 \(control periods\), got \[0, -2\]"),
    ({"latency_sweep": {"period": [1]}},
     r"realtime.latency_sweep: expected an object with keys among \['tasks', 'methods', 'periods', 'episodes'\], "
     r"got \['period'\]"),
    ({"latency_sweep": {"episodes": 500}}, r"realtime.latency_sweep.episodes: expected 1..100 episodes per cell"),
    ({"calibration": {"episodes": 0}}, r"realtime.calibration.episodes: expected 1..100 episodes per cell, got 0"),
    ({"videos": "crossing_full"}, r"realtime.videos: expected an object with keys among \['task'\], got 'crossing_full'"),
])
def test_bad_real_time_settings_are_refused_before_anything_runs(tmp_path, realtime, match):
    with pytest.raises(ValueError, match=match):
        plan_jobs({"realtime": {"episodes": 2, **realtime}}, tmp_path)


def test_a_given_calibration_missing_a_rows_unit_costs_is_refused(tmp_path):
    calibration = Path(tmp_path / "partial.json")
    from lerobot_cape.evaluation.realtime import CALIBRATION_VERSION, ROW_UNIT_COSTS, WAYPOINT

    # The OMPL rows' unit costs only: the CAPE row's are missing.
    costs = dict.fromkeys(ROW_UNIT_COSTS[WAYPOINT], 1e-4)
    calibration.write_text(json.dumps({"version": CALIBRATION_VERSION, "unit_costs": costs}))
    plan_jobs({"realtime": {"episodes": 2, "tasks": ["crossing_full"], "methods": ["OMPL (observed cloud)"],
                            "latency": {"mode": "modelled", "calibration": str(calibration)}}}, tmp_path)
    with pytest.raises(ValueError, match=r"latency.calibration: unit_costs: expected every unit cost of .*'cape'"):
        plan_jobs({"realtime": {"episodes": 2, "tasks": ["crossing_full"], "methods": ["CAPE"],
                                "latency": {"mode": "modelled", "calibration": str(calibration)}}}, tmp_path)


def test_a_run_resumed_with_the_dp_checkpoint_extends_its_calibration_with_the_dp_rows(
        tiny_cape_checkpoint, tiny_dp_row_checkpoints, tmp_path, capsys):
    # First invoked without the DP rows' checkpoint (their rows left out), the run calibrated the others and ran
    # episodes under that file; resumed with it, the DP rows' costs are added and no other cost moves.
    from lerobot_cape.evaluation.realtime import LatencySettings
    from lerobot_cape.evaluation.reproduce import calibrate_latency_stage

    config = {"env": {"max_episode_steps": 12, "point_cloud_size": 256},
              "realtime": {"episodes": 1, "tasks": ["medium_full"], "methods": ["CAPE (paper)", "DP"],
                           "latency": {"mode": "modelled", "calibration": "auto"},
                           "calibration": {"task": "concept_full", "episodes": 2}}}
    planned = plan_jobs(config, tmp_path)
    jobs = [j for j in planned if j.latency]
    without_dp = [j for j in jobs if j.method != "DP"]
    path, made = calibrate_latency_stage(config, tmp_path, without_dp, tiny_cape_checkpoint, {None: None})
    assert made and path == tmp_path / CALIBRATION_FILE
    first = json.loads(path.read_text())
    assert "dp_call" not in first["unit_costs"]
    assert calibrate_latency_stage(config, tmp_path, without_dp, tiny_cape_checkpoint, {None: None}) == (path, False)
    assert plan_jobs(config, tmp_path) == planned  # resumed, the run plans its DP jobs under the partial file

    assert calibrate_latency_stage(config, tmp_path, jobs, tiny_cape_checkpoint, {(16, 8): tiny_dp_row_checkpoints["DP"]}) == (
        path, True)
    assert "has no unit costs for ['DP']" in capsys.readouterr().out
    extended = json.loads(path.read_text())
    assert {k: extended["unit_costs"][k] for k in first["unit_costs"]} == first["unit_costs"]
    assert extended["extensions"][0]["methods"] == ["DP"]
    LatencySettings.from_config(jobs[0].latency).require_planners(j.overrides["planner"] for j in jobs)
    assert calibrate_latency_stage(config, tmp_path, jobs, tiny_cape_checkpoint, {(16, 8): tiny_dp_row_checkpoints["DP"]}) == (
        path, False)
