"""The real-time reports (issue 21): each row without latency and at its own, the forced-latency sweep and SR
by obstacle speed, from records with the runner's real field set."""

import json
from dataclasses import asdict

import pytest

from lerobot_cape.evaluation import report
from lerobot_cape.evaluation.methods import ROWS
from lerobot_cape.evaluation.runner import EpisodeRecord


def _record(study, method, task, seed, outcome, *, latency=None, periods=None, latency_s=None, held=None,
            speeds=None):
    """One episode as `runner.run_job` writes it: 30 + 10 * seed steps of 0.1 s."""
    scene, regime = task.rsplit("_", 1)
    steps = 30 + 10 * seed
    return asdict(EpisodeRecord(
        scene=scene, regime=regime, layout=seed, initial_pose=0, seed=seed, outcome=outcome, steps=steps,
        path_length=0.6, turning_angle=1.0, mean_squared_jerk=20.0,
        min_clearance=0.0 if outcome == "collision" else 0.02, hand_collision=False, ik_unreachable_steps=0,
        study=study, method=method, task=task, overrides={"planner": ROWS[method]["planner"]}, inference={},
        effective={}, first_plan_s=[0.05], refinement_s=[0.02, 0.02],
        time_to_goal_s=steps * 0.1 if outcome == "success" else None,
        latency_mode=latency, latency_s=latency_s,
        mean_latency_s=sum(latency_s) / len(latency_s) if latency_s else None, held_s=held,
        latency_periods=periods, obstacle_speeds=speeds))


def _episodes(study, method, task, outcomes, **fields):
    return [_record(study, method, task, seed, outcome, **fields) for seed, outcome in enumerate(outcomes)]


S, C, N = "success", "collision", "not_completed"
# Table I's jobs, whose medium_full cells the real-time table shares as its no-latency cells.
TABLE = [*_episodes("table", "CAPE", "medium_full", [S, S, S, C]), *_episodes("table", "MPD", "medium_full", [S, C]),
         *_episodes("table", "CAPE", "hard_full", [S, S])]
OWN = {"latency": "modelled", "latency_s": [0.05, 0.07]}
REALTIME = [
    *[{**r, "held_s": 0.2 + 0.2 * (r["seed"] % 2)} for r in _episodes("realtime", "CAPE", "medium_full", [S, S, C, C], **OWN)],
    *_episodes("realtime", "MPD", "medium_full", [S, C, C, C], **OWN),
    *_episodes("realtime", "CAPE", "crossing_full", [S, S, S, S], speeds=[0.25]),
    # Fastest obstacles 0.1 (the first bin's lower end), 0.2, 0.3 (the last bin's upper end) and 0.3.
    *[_record("realtime", "CAPE", "crossing_full", seed, outcome, speeds=speeds, **OWN)
      for seed, (outcome, speeds) in enumerate([(S, [0.1]), (S, [0.2]), (C, [0.12, 0.3]), (S, [0.3])])],
    *_episodes("realtime", "OMPL oracle", "crossing_full", [S, S], speeds=[0.2]),
]
SWEEP = [
    *_episodes("latency_sweep", "CAPE", "crossing_full", [S, S], latency="fixed", periods=0.0, latency_s=[0.0]),
    *_episodes("latency_sweep", "CAPE", "crossing_full", [S, C], latency="fixed", periods=2.0, latency_s=[0.2]),
    *_episodes("latency_sweep", "CAPE", "crossing_full", [C, N], latency="fixed", periods=8.0, latency_s=[0.8]),
    *_episodes("latency_sweep", "MPD+Refine", "crossing_full", [S, C], latency="fixed", periods=0.0,
               latency_s=[0.0]),
    *_episodes("latency_sweep", "MPD+Refine", "crossing_full", [N, N], latency="fixed", periods=8.0,
               latency_s=[0.8]),
]
RECORDS = TABLE + REALTIME + SWEEP

ARROWS = [
    "| Policy | Env3: Medium (Full) | Env4: Hard (Full) | Crossing (Full) | Late (Full) | Env3: Medium (Limited) "
    "| Crossing (Limited) | Late (Limited) |",
    "| MPD | 0.50 → 0.25 | - | - | - | - | - | - |",
    "| CAPE | 0.75 → 0.50 | 1.00 → - | 1.00 → 0.75 | - | - | - | - |",
    "| OMPL oracle | - | - | 1.00 → - | - | - | - | - |",
]


def test_no_latency_cells_share_table_ones_jobs_and_own_latency_cells_are_the_realtime_studys():
    table = report.realtime_table(RECORDS)
    assert list(table) == ["MPD", "CAPE", "OMPL oracle"]  # ROWS' order; only the rows the study ran
    medium = table["CAPE"]["medium_full"]
    assert (medium["none"]["episodes"], medium["none"]["SR"]) == (4, 0.75)  # Table I's job
    assert (medium["own"]["episodes"], medium["own"]["SR"], medium["own"]["CR"]) == (4, 0.5, 0.5)
    assert medium["own"]["mean_latency_ms"] == pytest.approx(60.0)
    assert medium["own"]["held_s"] == pytest.approx(0.3)
    assert medium["own"]["time_to_goal_median_s"] == pytest.approx(3.5)  # seeds 0 and 1: 3.0 and 4.0 s
    assert medium["none"]["mean_latency_ms"] is None and medium["none"]["held_s"] is None
    assert table["CAPE"]["hard_full"].keys() == {"none"}
    assert table["OMPL oracle"] == {"crossing_full": {"none": table["OMPL oracle"]["crossing_full"]["none"]}}


def test_the_realtime_studys_own_no_latency_job_is_used_instead_of_table_ones_never_both():
    own_job = _episodes("realtime", "CAPE", "medium_full", [C])
    cell = report.realtime_table(TABLE + own_job)["CAPE"]["medium_full"]
    assert (cell["none"]["episodes"], cell["none"]["SR"]) == (1, 0.0)


def test_a_measured_latency_counts_as_the_rows_own_and_a_forced_one_does_not():
    measured = _episodes("realtime", "CAPE", "late_full", [S, C], latency="measured", latency_s=[0.1])
    forced = _episodes("realtime", "CAPE", "late_full", [C], latency="fixed", periods=1.0, latency_s=[0.1])
    cell = report.realtime_table(measured + forced)["CAPE"]["late_full"]
    assert cell.keys() == {"own"} and (cell["own"]["episodes"], cell["own"]["SR"]) == (2, 0.5)


def test_table_one_is_unaffected_by_the_realtime_studies():
    assert report.table_one(RECORDS) == report.table_one(TABLE)
    assert "OMPL oracle" not in report.table_one(RECORDS)


def test_the_realtime_markdown_shows_sr_arrows_outcomes_and_timing_at_own_latency():
    text = report.realtime_markdown(report.realtime_table(RECORDS))
    lines = text.splitlines()
    assert lines[0] == "### SR: no latency → own modelled latency"
    for line in ARROWS:
        assert line in lines
    outcomes = text.split("### SR/CR/NCR at own latency")[1].split("###")[0]
    assert "| CAPE | 0.50/0.50/0.00 | - | 0.75/0.25/0.00 | - | - | - | - |" in outcomes
    assert "OMPL oracle" not in outcomes  # no row at own latency for the row that runs without one
    timing = text.split("median time to goal (s), at own latency")[1]
    assert "| CAPE | 60 / 0.30 / 3.5 | - | 60 / - / 4.0 | - | - | - | - |" in timing
    assert "Episodes per cell: 2, 4." in text


def test_the_latency_sweep_has_a_cell_per_forced_latency():
    table = report.latency_sweep_table(RECORDS)
    assert list(table) == ["MPD+Refine", "CAPE"]
    assert list(table["CAPE"]["crossing_full"]) == ["0", "2", "8"]
    assert [s["SR"] for s in table["CAPE"]["crossing_full"].values()] == [1.0, 0.5, 0.0]
    assert table["CAPE"]["crossing_full"]["8"]["NCR"] == 0.5
    assert table["CAPE"]["crossing_full"]["2"]["mean_latency_ms"] == pytest.approx(200.0)
    text = report.latency_sweep_markdown(table)
    assert "### Crossing (Full)" in text
    assert "| Policy \\ latency (control periods) | 0 | 2 | 8 |" in text
    assert "| MPD+Refine | 0.50/0.50/0.00 | - | 0.00/0.00/1.00 |" in text
    assert "| CAPE | 1.00/0.00/0.00 | 0.50/0.50/0.00 | 0.00/0.50/0.50 |" in text


def test_a_latency_sweep_record_without_its_forced_latency_is_named():
    bad = _record("latency_sweep", "CAPE", "crossing_full", 0, S, latency="modelled")
    with pytest.raises(ValueError, match="latency_periods: expected 'fixed'"):
        report.latency_sweep_table([bad])


def test_speed_bins_take_each_episodes_fastest_obstacle_with_both_range_ends_inside():
    assert [report.speed_bin(v) for v in (0.05, 0.1, report.SPEED_EDGES[1], 0.2, 0.3, 0.4)] == [0, 0, 1, 1, 2, 2]
    table = report.speed_table(RECORDS)
    assert list(table) == ["CAPE"]  # own latency only: the oracle and the no-latency episodes are left out
    bins = table["CAPE"]["crossing_full"]
    assert [(b["episodes"], b["SR"]) for b in bins] == [(1, 1.0), (1, 1.0), (2, 0.5)]
    assert (bins[0]["low"], bins[-1]["high"]) == (0.1, 0.3)
    text = report.speed_markdown(table)
    assert "| Policy | Task | 0.10-0.17 m/s | 0.17-0.23 m/s | 0.23-0.30 m/s |" in text
    assert "| CAPE | Crossing (Full) | 1.00 (n=1) | 1.00 (n=1) | 0.50 (n=2) |" in text


def test_the_plots_are_written_and_without_records_there_is_none(tmp_path):
    for name, plot in (("sr_vs_latency.png", report.plot_sr_vs_latency),
                       ("sr_vs_obstacle_speed.png", report.plot_sr_vs_obstacle_speed)):
        assert plot(RECORDS, tmp_path / name) and (tmp_path / name).stat().st_size > 0
        assert not plot(TABLE, tmp_path / f"none_{name}") and not (tmp_path / f"none_{name}").exists()


def _write_run(directory, records):
    episodes = directory / "episodes"
    episodes.mkdir(parents=True)
    jobs = {}
    for r in records:
        latency = f"-latency_{r['latency_mode']}{r['latency_periods'] or ''}" if r["latency_mode"] else ""
        jobs.setdefault(f"{r['study']}-{r['method'].replace(' ', '_')}-{r['task']}{latency}", []).append(r)
    for name, rs in jobs.items():
        (episodes / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rs))
    return list(jobs)


RUN_INFO = {"command": "cape-reproduce", "config": "reproduce_realtime.json", "layout_split": "eval"}


def test_write_report_and_cape_report_carry_the_realtime_sections(tmp_path, capsys):
    run = tmp_path / "run"
    _write_run(run, RECORDS)
    (run / "videos").mkdir()
    (run / "videos" / "realtime-CAPE-crossing_full-latency_modelled-seed3-success.mp4").write_bytes(b"\0")
    (run / "videos" / "table-CAPE-medium_full-seed0-success.mp4").write_bytes(b"\0")
    text = report.write_report(run, RUN_INFO)
    for section in ("## Table I", "## Real time", "## Latency sweep", "## SR vs obstacle speed",
                    "## Real-time videos"):
        assert f"\n{section}\n" in text
    assert ("- [realtime-CAPE-crossing_full-latency_modelled-seed3-success.mp4]"
            "(videos/realtime-CAPE-crossing_full-latency_modelled-seed3-success.mp4)") in text
    assert "table-CAPE-medium_full-seed0" not in text
    assert "![sr_vs_latency.png](sr_vs_latency.png)" in text and "![sr_vs_obstacle_speed.png]" in text
    assert (run / "sr_vs_latency.png").stat().st_size > 0 and (run / "sr_vs_obstacle_speed.png").stat().st_size > 0
    results = json.loads((run / "results.json").read_text())
    assert results["realtime"]["CAPE"]["crossing_full"]["own"]["SR"] == 0.75
    assert list(results["latency_sweep"]["CAPE"]["crossing_full"]) == ["0", "2", "8"]
    assert [b["episodes"] for b in results["speed"]["CAPE"]["crossing_full"]] == [1, 1, 2]
    # The study summaries keep the no-latency and the own-latency jobs of one cell apart.
    crossing = [k for k in results["studies"]["realtime"] if k.startswith("CAPE|crossing_full|")]
    assert len(crossing) == 2 and len(results["studies"]["latency_sweep"]) == 5

    report.main([str(run)])
    page = capsys.readouterr().out
    realtime = text.split("## Real time\n")[1].split("## Real-time videos")[0].strip()
    assert realtime in page  # the real-time, latency sweep and speed tables, cell for cell, from results.json
    for line in ARROWS:
        assert line in page


def test_only_this_runs_realtime_videos_are_listed(tmp_path):
    run = tmp_path / "run"
    jobs = _write_run(run, REALTIME)
    (run / "videos").mkdir()
    (run / "videos" / "realtime-CAPE-crossing_full-latency_modelled-seed1-success.mp4").write_bytes(b"\0")
    (run / "videos" / "realtime-CAPE-crossing_full-old_settings-seed1-success.mp4").write_bytes(b"\0")
    assert report.realtime_videos(run, jobs) == ["videos/realtime-CAPE-crossing_full-latency_modelled-seed1-success.mp4"]
    assert len(report.realtime_videos(run)) == 2


def test_a_run_of_realtime_jobs_alone_renders_without_table_one(tmp_path, capsys):
    run = tmp_path / "run"
    _write_run(run, REALTIME)
    text = report.write_report(run, RUN_INFO)
    assert "## Table I" not in text and "\n## Real time\n" in text and "## Latency sweep" not in text
    assert json.loads((run / "results.json").read_text())["table_one"] == {}
    report.main([str(run / "results.json")])
    page = capsys.readouterr().out
    assert "## Table I" not in page and "\n\n## Real time\n\n### SR: no latency" in page
    assert "evaluation episodes (= sampler seeds) 0, 1, 2, 3." in page


def test_a_run_without_the_realtime_studies_has_no_realtime_sections(tmp_path):
    run = tmp_path / "run"
    _write_run(run, TABLE)
    text = report.write_report(run, RUN_INFO)
    assert "## Table I" in text
    for section in ("Real time", "Latency sweep", "SR vs obstacle speed", "Real-time videos", "sr_vs_latency"):
        assert section not in text
    results = json.loads((run / "results.json").read_text())
    assert (results["realtime"], results["latency_sweep"], results["speed"]) == ({}, {}, {})
    assert not (run / "sr_vs_latency.png").exists() and not (run / "sr_vs_obstacle_speed.png").exists()
    page = report.results_document(results, "run")
    assert "Real time" not in page and "Latency sweep" not in page


def test_the_real_time_targets_are_checked_against_their_thresholds_on_the_cells_that_have_them():
    targets = {(t["target"].split(" ")[0] + " " + t["target"].split(" ")[-1], t["task"]): (t["measured"], t["met"])
               for t in report.realtime_targets(report.realtime_results(RECORDS))}
    assert targets == {
        ("CAPE's without", "medium_full"): ("0.75 -> 0.50", False),
        ("CAPE's without", "crossing_full"): ("1.00 -> 0.75", False),
        ("CAPE's 0.90", "crossing_full"): ("0.75", False),
        # MPD+Refine has no real-time job on crossing: its latency sweep's 0 periods stands in.
        ("CAPE latency", "crossing_full"): ("0.50 against 0.50", False),
        ("the 0.98", "crossing_full"): ("1.00", True),
        # CAPE's successes at 3.0, 4.0, 6.0 s against the oracle's 3.0, 4.0 s.
        ("CAPE's oracle's", "crossing_full"): ("4.00 s against 3.50 s (1.14 x)", True),
    }
    text = report.realtime_targets_markdown(report.realtime_targets(report.realtime_results(RECORDS)))
    assert "| the oracle's SR >= 0.98 | Crossing (Full) | 1.00 | yes |" in text and "2 of 6 met." in text
    # No other row ran at its own latency on crossing: the margin target is left out, not counted as met.
    assert not any("0.15 above" in t["target"] for t in report.realtime_targets(report.realtime_results(RECORDS)))
    assert report.realtime_targets({}) == [] and report.realtime_targets_markdown([]) == ""
