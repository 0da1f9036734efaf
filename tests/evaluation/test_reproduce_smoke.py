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
    assert results["episodes"] == episodes * len(METHODS)
    lines = [json.loads(line) for path in (smoke_results / "episodes").glob("*.jsonl")
             for line in path.read_text().splitlines()]
    assert len(lines) == episodes * len(METHODS)
    assert all(r["outcome"] in {"success", "collision", "not_completed"} for r in lines)
    assert all(r["inference"] == config["inference"] for r in lines)  # the shared settings were run


def test_refining_methods_report_a_refinement_frequency_and_mpd_does_not(smoke_results):
    table = json.loads((smoke_results / "results.json").read_text())["table_one"]
    assert table["MPD"]["hz"] is None
    assert table["CAPE"]["hz"] is None or table["CAPE"]["hz"] > 0  # None only if every episode ended at once
    markdown = (smoke_results / "results.md").read_text()
    assert "| CAPE |" in markdown and "| CAPE (paper) |" in markdown
    assert "## Collisions: hand or arm" in markdown


def test_a_video_is_written_per_requested_episode(smoke_results):
    videos = sorted((smoke_results / "videos").glob("*.mp4"))
    assert len(videos) == len(METHODS)  # videos: 1 per method in the smoke config
    assert all(v.stat().st_size > 1000 for v in videos)


def test_a_rerun_reuses_finished_stages_and_keeps_the_results(smoke_results):
    before = {p.name: p.read_text() for p in (smoke_results / "episodes").glob("*.jsonl")}
    command = [sys.executable, "-m", "lerobot_cape.evaluation.reproduce",
               "--config", str(CONFIG_DIR / "reproduce_smoke.json"), "--out", str(smoke_results)]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-4000:]
    assert "[data] reusing" in completed.stdout and "[train] reusing" in completed.stdout
    assert {p.name: p.read_text() for p in (smoke_results / "episodes").glob("*.jsonl")} == before
