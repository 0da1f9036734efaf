"""The results pages in docs/ are what `cape-report` makes of the shipped results.json of their run, so a
table there cannot drift from the run it names."""

import json
from pathlib import Path

import pytest

from lerobot_cape.evaluation.report import results_document

DOCS = Path(__file__).resolve().parents[2] / "docs"
RUNS = sorted(DOCS.glob("results_*.json"))


def test_the_default_size_run_is_shipped_with_its_page():
    assert DOCS / "results_default.json" in RUNS


@pytest.mark.parametrize("results_json", RUNS, ids=lambda p: p.stem)
def test_a_results_page_equals_cape_report_of_its_runs_results_json(results_json):
    page = results_json.with_suffix(".md")
    command = f"docs/{results_json.name} --out docs/{page.name}"
    expected = results_document(json.loads(results_json.read_text()), command)
    assert page.read_text() == expected, f"regenerate it: cape-report {command}"


def test_the_readme_links_the_default_size_page():
    assert "(docs/results_default.md)" in (DOCS.parent / "README.md").read_text()


def test_a_page_tells_the_stages_summed_time_from_the_wall_clock():
    # The default run trains the DP rows beside CAPE, so its stages summed exceed the time the run took.
    results = json.loads((DOCS / "results_default.json").read_text())
    run = results["run"]
    assert run["wall_time_s"] > run["this_invocation_s"]
    page = (DOCS / "results_default.md").read_text()
    assert (f"stage times summed {run['wall_time_s']} s (stages that ran side by side each counted whole), "
            f"{run['this_invocation_s']} s of wall clock in its last invocation.") in page
