"""The real-time study is deterministic in the `modelled` and `fixed` modes (issue 21's target): the same config
and calibration, run twice into two folders, gives the same episodes call for call, whatever the machine's load
did to the wall clock in between."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_cape.evaluation.realtime import ALL_UNIT_COSTS, CALIBRATION_VERSION

pytestmark = pytest.mark.slow

ROWS = ["CAPE", "MPD+Refine", "DP+Guidance", "OMPL (true geometry)", "OMPL (observed cloud)"]
# What an episode's outcome is made of; the wall times (first_plan_s, refinement_s, wall_s) are the machine's.
COMPARED = ("outcome", "steps", "latency_s", "held_s", "time_to_goal_s", "path_length", "min_clearance",
            "latency_periods", "obstacle_speeds")


def _run(out: Path, config: Path, cape: Path, dp: Path) -> dict:
    command = [sys.executable, "-m", "lerobot_cape.evaluation.reproduce", "--config", str(config), "--out", str(out),
               "--policy-path", str(cape), "--dp-policy-path", str(dp)]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-3000:]
    records = {}
    for path in sorted((out / "episodes").glob("*.jsonl")):
        for line in path.read_text().splitlines():
            record = json.loads(line)
            if record["latency_mode"] in ("modelled", "fixed"):
                records[(path.name, record["seed"])] = {k: record.get(k) for k in COMPARED}
    return records


def test_two_runs_of_the_real_time_study_give_identical_episodes(tmp_path, tiny_cape_checkpoint,
                                                                 tiny_dp_row_checkpoints):
    calibration = tmp_path / "calibration.json"
    calibration.write_text(json.dumps({"version": CALIBRATION_VERSION,
                                       "unit_costs": dict.fromkeys(ALL_UNIT_COSTS, 2e-4),
                                       "network_pass_s": {"1": 2e-3, "4": 5e-3, "16": 1e-2}}))
    config = tmp_path / "realtime.json"
    config.write_text(json.dumps({
        "env": {"max_episode_steps": 30, "layout_split": "validation"},
        "inference": {"guidance_space": "metric", "guidance_scale": 0.05},
        "realtime": {"tasks": ["crossing_full"], "methods": ROWS, "episodes": 2,
                     "latency": {"mode": "modelled", "calibration": str(calibration)},
                     "latency_sweep": {"periods": [2], "episodes": 2}},
    }))
    dp = tiny_dp_row_checkpoints["DP+Guidance"]
    first = _run(tmp_path / "a", config, tiny_cape_checkpoint, dp)
    second = _run(tmp_path / "b", config, tiny_cape_checkpoint, dp)
    assert len(first) == 2 * len(ROWS) * 2  # every row at its modelled latency and at 2 periods, 2 episodes each
    assert first == second
    modelled = [r for (name, _), r in first.items() if "latency_modelled" in name]
    assert all(r["latency_s"] and all(t > 0 for t in r["latency_s"]) for r in modelled)  # each call was charged
