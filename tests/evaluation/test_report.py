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
