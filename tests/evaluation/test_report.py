"""Table I and the collision diagnosis from episode records."""

import json

import pytest

from lerobot_cape.evaluation.report import collisions_markdown, load_records, table_one, table_one_markdown


def _record(method, outcome, hand=False, seed=0, refinements=(0.01,)):
    return {"study": "table", "method": method, "task": "hard_full", "seed": seed, "overrides": {},
            "outcome": outcome, "steps": 10, "hand_collision": hand, "min_clearance": 0.0, "path_length": 0.5,
            "first_plan_s": [0.1], "refinement_s": list(refinements)}


def test_rates_hand_share_and_frequency_come_from_the_records():
    records = [_record("CAPE", "success", seed=0), _record("CAPE", "collision", hand=True, seed=1),
               _record("CAPE", "collision", hand=False, seed=2), _record("CAPE", "not_completed", seed=3)]
    cell = table_one(records)["CAPE"]["cells"]["hard_full"]
    assert (cell["SR"], cell["CR"], cell["NCR"]) == (0.25, 0.5, 0.25)
    assert cell["hand_collision_share"] == 0.5
    assert cell["seeds"] == [0, 1, 2, 3]
    assert table_one(records)["CAPE"]["hz"] == pytest.approx(100.0)
    assert "| CAPE | - | - | - | 0.25/0.50/0.25 | - | 100.00 |" in table_one_markdown(table_one(records))
    assert "2 (1 hand, 1 arm only)" in collisions_markdown(table_one(records))


def test_a_cell_without_collisions_reports_zero():
    records = [_record("MPD", "success"), _record("MPD", "not_completed", seed=1)]
    assert "0 (0 hand, 0 arm only)" in collisions_markdown(table_one(records))


def test_the_report_reads_only_this_runs_jobs_not_an_earlier_runs_files_left_in_the_folder(tmp_path):
    episodes = tmp_path / "episodes"
    episodes.mkdir()
    # An earlier run with other settings left its file; this run's job has another name (settings differ).
    (episodes / "table-CAPE-hard_full-old_settings.jsonl").write_text(json.dumps(_record("CAPE", "collision")) + "\n")
    (episodes / "table-CAPE-hard_full-new_settings.jsonl").write_text(json.dumps(_record("CAPE", "success")) + "\n")
    assert len(load_records(tmp_path)) == 2
    current = load_records(tmp_path, ["table-CAPE-hard_full-new_settings", "table-MPD-hard_full-not_run"])
    assert [r["outcome"] for r in current] == ["success"]
    cell = table_one(current)["CAPE"]["cells"]["hard_full"]
    assert (cell["episodes"], cell["SR"]) == (1, 1.0)


def test_cape_report_rebuilds_the_runs_tables_from_its_results_json_alone(tmp_path):
    from lerobot_cape.evaluation.report import main, write_report

    episodes = tmp_path / "run" / "episodes"
    episodes.mkdir(parents=True)
    records = [{**_record("CAPE", "success", seed=0), "turning_angle": 2.0, "mean_squared_jerk": 30.0},
               _record("CAPE", "collision", hand=True, seed=3)]
    (episodes / "table-CAPE-hard_full.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    run_info = {"command": "cape-reproduce", "config": "reproduce_default.json", "layout_split": "eval",
                "commit": "abc1234", "settings": {"data": {"seed": 0}, "train": {"seed": 1000, "steps": 5}}}
    report = write_report(tmp_path / "run", run_info)
    (tmp_path / "run" / "episodes" / "table-CAPE-hard_full.jsonl").unlink()  # the page needs results.json only
    page = tmp_path / "results.md"
    main([str(tmp_path / "run" / "results.json"), "--out", str(page)])
    text = page.read_text()
    table = report.split("## Table I")[1].split("## Run")[0].strip()
    assert table in text  # the same tables as the run's own report, cell for cell
    assert "commit abc1234" in text and "evaluation episodes (= sampler seeds) 0, 3" in text


def test_cape_report_names_what_it_expected_for_a_file_that_is_not_a_runs_results(tmp_path):
    from lerobot_cape.evaluation.report import main

    other = tmp_path / "results.json"
    other.write_text(json.dumps({"episodes": 3}))
    with pytest.raises(SystemExit, match="expected a cape-reproduce results.json"):
        main([str(other)])
    with pytest.raises(SystemExit, match="expected a readable results.json"):
        main([str(tmp_path / "missing.json")])
