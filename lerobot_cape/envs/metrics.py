"""Per-episode outcome records, appended as JSON lines, and the SR/CR/NCR they add up to.

`lerobot-eval` only reports success (eval_info.json); collision and non-completion rates come from
this file, which the environment appends to when built with `metrics_path=...`. Several processes
(AsyncVectorEnv workers) may append to one file: each record is one `write` of one line to a file
opened in append mode, which POSIX keeps whole for lines this short.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

OUTCOMES = ("success", "collision", "not_completed")


@dataclass
class EpisodeMetrics:
    scene: str
    regime: str
    layout: int
    initial_pose: int
    seed: int | None
    outcome: str  # one of OUTCOMES
    steps: int  # control steps taken
    path_length: float  # metres the TCP travelled
    min_clearance: float  # smallest robot-obstacle distance seen, metres (<= 0 on contact)
    hand_collision: bool  # the hand or fingers touched an obstacle
    ik_unreachable_steps: int  # control steps whose target IK could not reach


def append_metrics(path: str | Path, record: EpisodeMetrics) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(asdict(record)) + "\n"
    with open(path, "a") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def read_metrics(path: str | Path) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def outcome_rates(records: list[dict]) -> dict[str, float]:
    """{'SR', 'CR', 'NCR'} over `records` (they sum to 1 by construction)."""
    if not records:
        raise ValueError("records: expected at least one episode record, got none")
    n = len(records)
    counts = {o: sum(r["outcome"] == o for r in records) for o in OUTCOMES}
    return {"SR": counts["success"] / n, "CR": counts["collision"] / n, "NCR": counts["not_completed"] / n}
