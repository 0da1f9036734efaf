"""The main job end to end at smoke size: data -> lerobot-train -> four methods -> complete results."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_cape.evaluation.methods import METHODS
from lerobot_cape.evaluation.reproduce import CONFIG_DIR

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def smoke_results(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reproduce")
    command = [sys.executable, "-m", "lerobot_cape.evaluation.reproduce",
               "--config", str(CONFIG_DIR / "reproduce_smoke.json"), "--out", str(out)]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert completed.returncode == 0, completed.stdout[-4000:] + completed.stderr[-4000:]
    return out


def test_every_stage_leaves_its_output(smoke_results):
    assert (smoke_results / "dataset" / "meta" / "info.json").exists()
    assert (smoke_results / "train" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").exists()
    for name in ("results.json", "results.md"):
        assert (smoke_results / name).stat().st_size > 0


def test_every_method_ran_the_same_episodes_and_each_is_accounted_for(smoke_results):
    config = json.loads((CONFIG_DIR / "reproduce_smoke.json").read_text())
    episodes = config["table"]["episodes"]
    results = json.loads((smoke_results / "results.json").read_text())
    table = results["table_one"]
    assert set(table) == set(METHODS)
    seeds = {method: row["cells"]["concept_full"]["seeds"] for method, row in table.items()}
    assert len({tuple(s) for s in seeds.values()}) == 1 and len(seeds["CAPE"]) == episodes
    for row in table.values():
        cell = row["cells"]["concept_full"]
        assert cell["episodes"] == episodes
        assert cell["SR"] + cell["CR"] + cell["NCR"] == pytest.approx(1.0)
    # + the trajectory figure's CAPE and MPD, + the real-time study's
    assert results["episodes"] == episodes * len(METHODS) + 2 + len(_realtime_records(smoke_results))
    lines = [json.loads(line) for path in (smoke_results / "episodes").glob("table-*.jsonl")
             for line in path.read_text().splitlines()]
    assert len(lines) == episodes * len(METHODS)
    assert all(r["outcome"] in {"success", "collision", "not_completed"} for r in lines)
    assert all(r["inference"] == config["inference"] for r in lines)  # the shared settings were run


def test_both_ompl_rows_run_the_table_with_plan_times_and_every_method_reports_path_quality(smoke_results):
    results = json.loads((smoke_results / "results.json").read_text())
    for method in ("OMPL (true geometry)", "OMPL (observed cloud)"):
        cell = results["table_one"][method]["cells"]["concept_full"]
        assert cell["SR"] + cell["CR"] + cell["NCR"] == pytest.approx(1.0)
        assert results["table_one"][method]["timing"]["first_plan_ms"] > 0  # one plan per episode at least
    lines = [json.loads(line) for path in (smoke_results / "episodes").glob("table-*.jsonl")
             for line in path.read_text().splitlines()]
    assert all(r["path_length"] >= 0 and r["turning_angle"] >= 0 and r["mean_squared_jerk"] >= 0 for r in lines)
    markdown = (smoke_results / "results.md").read_text()
    assert "## Trajectory quality" in markdown and "## Planning time" in markdown
    assert "| OMPL (observed cloud) |" in markdown


def test_refining_methods_report_a_refinement_frequency_and_mpd_does_not(smoke_results):
    table = json.loads((smoke_results / "results.json").read_text())["table_one"]
    assert table["MPD"]["hz"] is None
    config = smoke_results / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json"
    m = json.loads(config.read_text())["m"]
    cape = [json.loads(line) for path in (smoke_results / "episodes").glob("table-*.jsonl")
            for line in path.read_text().splitlines() if json.loads(line)["method"] == "CAPE"]
    # select_action plans at the first step and refines after every m executed waypoints.
    assert [len(r["refinement_s"]) for r in cape] == [(r["steps"] - 1) // m for r in cape]
    refinements = [t for r in cape for t in r["refinement_s"]]
    if refinements:
        assert table["CAPE"]["hz"] == pytest.approx(len(refinements) / sum(refinements))
    else:
        assert table["CAPE"]["hz"] is None
    markdown = (smoke_results / "results.md").read_text()
    assert "| CAPE |" in markdown and "| CAPE (paper) |" in markdown
    assert "## Collisions: hand or arm" in markdown


def test_a_video_is_written_per_requested_episode(smoke_results):
    videos = sorted((smoke_results / "videos").glob("*.mp4"))
    # videos: 1 per method in the smoke config, one per method of the trajectory figure, and one per row of
    # the real-time study (its own test)
    assert len([v for v in videos if not v.name.startswith("realtime-")]) == len(METHODS) + 2
    assert all(v.stat().st_size > 1000 for v in videos)


def test_the_trajectory_figure_replays_a_table_episode_with_every_plan(smoke_results):
    run = json.loads((smoke_results / "results.json").read_text())["run"]
    figure = run["trajectory_figure"]
    table_seeds = json.loads((smoke_results / "results.json").read_text())["table_one"]["CAPE"]["cells"]
    assert figure["seed"] in table_seeds[figure["task"]]["seeds"]
    assert (smoke_results / f"trajectories_{figure['task']}.png").stat().st_size > 10_000
    for method in ("CAPE", "MPD"):
        (path,) = (smoke_results / "episodes").glob(f"trajectories-{method}-*.jsonl")
        record = json.loads(path.read_text())
        assert record["seed"] == figure["seed"] and record["obstacles"]
        assert len(record["plans"]) == record["steps"] and len(record["executed"]) == record["steps"] + 1


def test_a_rerun_reuses_finished_stages_and_keeps_the_results(smoke_results):
    before = {p.name: p.read_text() for p in (smoke_results / "episodes").glob("*.jsonl")}
    run_before = json.loads((smoke_results / "results.json").read_text())["run"]
    command = [sys.executable, "-m", "lerobot_cape.evaluation.reproduce",
               "--config", str(CONFIG_DIR / "reproduce_smoke.json"), "--out", str(smoke_results)]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-4000:]
    assert "[data] reusing" in completed.stdout and "[train] reusing" in completed.stdout
    assert "[calibrate] reusing" in completed.stdout
    assert {p.name: p.read_text() for p in (smoke_results / "episodes").glob("*.jsonl")} == before
    run_after = json.loads((smoke_results / "results.json").read_text())["run"]
    # the reused stages keep the times they took; the evaluation's time adds up over invocations
    assert (run_after["data_s"], run_after["train_s"]) == (run_before["data_s"], run_before["train_s"]) > (0, 0)
    assert run_after["eval_s"] >= run_before["eval_s"]
    assert run_after["this_invocation_s"] < run_before["this_invocation_s"]
    # each invocation of the folder, in order, with the commit it ran (a resumed run may span several)
    assert len(run_after["invocations"]) == len(run_before["invocations"]) + 1
    assert run_after["invocations"][:-1] == run_before["invocations"]
    assert run_after["invocations"][-1]["command"].endswith(f"--out {smoke_results}")
    # with the software it ran on (an episode may end a step apart under another MuJoCo or torch)
    from importlib.metadata import version
    assert run_after["packages"]["mujoco"] == run_after["invocations"][-1]["packages"]["mujoco"] == version("mujoco")


def _realtime_records(results: Path) -> list[dict]:
    records = []
    for path in sorted((results / "episodes").glob("*.jsonl")):
        if path.name.startswith(("realtime-", "latency_sweep-")):
            records += [json.loads(line) for line in path.read_text().splitlines()]
    return records


def test_the_real_time_study_charges_each_rows_modelled_latency_from_the_runs_own_calibration(smoke_results):
    from lerobot_cape.evaluation.methods import ORACLE, ROWS

    config = json.loads((CONFIG_DIR / "reproduce_smoke.json").read_text())["realtime"]
    calibration = json.loads((smoke_results / "latency_calibration.json").read_text())
    run = json.loads((smoke_results / "results.json").read_text())["run"]
    assert run["realtime_latency"]["calibration_content"] == calibration and run["calibrate_s"] > 0
    records = [r for r in _realtime_records(smoke_results) if r["study"] == "realtime"]
    for method in ROWS:
        mine = [r for r in records if r["method"] == method]
        modes = sorted(str(r["latency_mode"]) for r in mine)
        assert modes == (["None"] * 2 if method == ORACLE else ["None"] * 2 + ["modelled"] * 2), method
        for r in mine:
            assert r["task"] == "crossing_full" and all(0.1 <= s <= 0.3 for s in r["obstacle_speeds"])
            if r["latency_mode"] == "modelled":
                assert len(r["latency_s"]) >= 1 and r["held_s"] >= 0
    cape = [r for r in records if r["method"] == "CAPE" and r["latency_mode"] == "modelled"]
    assert all(r["mean_latency_s"] > 0 for r in cape)  # the network's passes cost time
    sweep = [r for r in _realtime_records(smoke_results) if r["study"] == "latency_sweep"]
    assert sorted((r["method"], r["latency_periods"]) for r in sweep) == sorted(
        (m, float(p)) for m in config["latency_sweep"]["methods"] for p in config["latency_sweep"]["periods"])
    assert all(r["latency_mode"] == "fixed" and r["mean_latency_s"] == pytest.approx(0.1 * r["latency_periods"])
               for r in sweep)


def test_the_real_time_report_has_its_tables_figures_and_one_video_per_row(smoke_results):
    from lerobot_cape.evaluation.methods import ROWS

    markdown = (smoke_results / "results.md").read_text()
    for section in ("## Real time", "## Latency sweep", "## SR vs obstacle speed", "## Real-time videos"):
        assert section in markdown
    for name in ("sr_vs_latency.png", "sr_vs_obstacle_speed.png"):
        assert (smoke_results / name).stat().st_size > 0
    videos = sorted((smoke_results / "videos").glob("realtime-*.mp4"))
    assert len(videos) == len(ROWS) and all(v.stat().st_size > 0 for v in videos)
    assert all("crossing_full" in v.name for v in videos)
