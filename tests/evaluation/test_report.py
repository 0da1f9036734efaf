"""Table I and the collision diagnosis from episode records."""

import pytest

from lerobot_cape.evaluation.report import collisions_markdown, table_one, table_one_markdown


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
