"""Per-episode outcome records, appended as JSON lines, and the SR/CR/NCR they add up to.

`lerobot-eval` only reports success (eval_info.json); collision and non-completion rates come from
these records, which `RecordEpisodeMetrics` (applied by the `panda_clutter` env config, as Gymnasium's
`RecordEpisodeStatistics` records returns) keeps for every episode and, with `metrics_path=...`, appends
to a file. Several processes (AsyncVectorEnv workers) may append to one file: each record is one `write`
of one line to a file opened in append mode, which POSIX keeps whole for lines this short.

This module is the one place that turns an episode into its outcome, path length, path quality and
rates; the evaluation imports them from here.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

from lerobot_cape.constants import ENV_STATE
from lerobot_cape.envs.panda_clutter_env import CONTROL_PERIOD, LIMITS

OUTCOMES = ("success", "collision", "not_completed")


@dataclass(kw_only=True)
class EpisodeMetrics:
    """What the environment measured of one finished episode; one JSON line of the metrics file."""

    scene: str
    regime: str
    layout: int
    initial_pose: int
    seed: int | None
    outcome: str  # one of OUTCOMES
    steps: int  # control steps taken
    path_length: float  # metres the TCP travelled
    turning_angle: float  # rad, summed over the executed TCP path (`turning_angle`)
    mean_squared_jerk: float  # m^2/s^6 of the executed TCP path at the control period
    min_clearance: float  # smallest robot-obstacle distance seen, metres (<= 0 on contact)
    hand_collision: bool  # the hand or fingers touched an obstacle
    ik_unreachable_steps: int  # control steps whose target IK could not reach
    # control steps the arm was slowed by Franka's torque / velocity / acceleration (or jerk) limits
    torque_limited_steps: int = 0
    velocity_limited_steps: int = 0
    acceleration_limited_steps: int = 0
    # the obstacles the first contact touched (layout indices; a moving scene's moving ones after its static
    # ones) and whether one of them moves; empty and False without a collision (and in older records)
    collision_obstacles: list[int] = field(default_factory=list)
    moving_collision: bool = False


def append_metrics(path: str | Path, record: EpisodeMetrics) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(asdict(record)) + "\n"
    with open(path, "a") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


class RecordEpisodeMetrics(gym.Wrapper):
    """Records every episode of a `PandaClutterEnv` as an `EpisodeMetrics`, from the env's per-step info.

    After an episode ends, `episode_metrics` holds its record and `tcp_path` its executed TCP positions
    ((steps + 1, 3), the reset's included); the ending step's info carries the record as
    `info["episode_metrics"]`, as `RecordEpisodeStatistics` puts `info["episode"]`. With `path`, each
    record is appended there. An episode cut short from outside (a reset mid-episode, `close()`) is
    recorded as not completed.
    """

    def __init__(self, env: gym.Env, path: str | Path | None = None):
        super().__init__(env)
        self.path = Path(path) if path else None
        self.episode_metrics: EpisodeMetrics | None = None
        self.tcp_path: np.ndarray = np.zeros((0, 3), dtype=np.float32)
        self._running: dict | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._record_unfinished_episode()
        observation, info = self.env.reset(seed=seed, options=options)
        self._running = {"seed": None if seed is None else int(seed), "info": info, "steps": 0,
                         "ik_unreachable_steps": 0, **{f"{limit}_limited_steps": 0 for limit in LIMITS},
                         "positions": [observation[ENV_STATE][:3].copy()]}
        return observation, info

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        running = self._running
        if running is not None:
            running["steps"] += 1
            running["ik_unreachable_steps"] += int(info["ik_unreachable"])
            for limit in LIMITS:
                running[f"{limit}_limited_steps"] += int(info[f"{limit}_limited"])
            running["positions"].append(observation[ENV_STATE][:3].copy())
            running["info"] = info
            if terminated or truncated:
                info = {**info, "episode_metrics": asdict(self._record(info["outcome"]))}
        return observation, reward, terminated, truncated, info

    def close(self):
        self._record_unfinished_episode()
        super().close()

    def _record_unfinished_episode(self) -> None:
        if self._running is not None and self._running["steps"] > 0:
            self._record("not_completed")
        self._running = None

    def _record(self, outcome: str) -> EpisodeMetrics:
        running, env = self._running, self.env.unwrapped
        info = running["info"]
        path = np.asarray(running["positions"])
        self.episode_metrics = EpisodeMetrics(
            scene=env.scene,
            regime=env.regime,
            layout=int(info["layout"]),
            initial_pose=int(info["initial_pose"]),
            seed=running["seed"],
            outcome="not_completed" if outcome == "running" else outcome,
            steps=running["steps"],
            path_length=path_length(path),
            turning_angle=turning_angle(path),
            mean_squared_jerk=mean_squared_jerk(path, CONTROL_PERIOD),
            min_clearance=float(info["min_clearance"]),
            hand_collision=bool(info["hand_collision"]),
            collision_obstacles=[int(i) for i in info.get("collision_obstacles", [])],
            moving_collision=bool(info.get("moving_collision", False)),
            ik_unreachable_steps=running["ik_unreachable_steps"],
            **{f"{limit}_limited_steps": running[f"{limit}_limited_steps"] for limit in LIMITS},
        )
        self.tcp_path = path
        self._running = None
        if self.path is not None:
            append_metrics(self.path, self.episode_metrics)
        return self.episode_metrics


def read_metrics(path: str | Path) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def path_length(positions) -> float:
    """Metres travelled along a (K, 3) sequence of TCP positions."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum()) if len(positions) > 1 else 0.0


def turning_angle(positions, min_step: float = 1e-3) -> float:
    """Summed turning angle (rad) of a (K, 3) TCP path: the angle between each displacement and the
    next, over displacements longer than `min_step` (m), so hovering in place adds no direction noise.
    A straight path gives 0; every detour and zig-zag adds its turns."""
    steps = np.diff(np.asarray(positions, dtype=np.float64).reshape(-1, 3), axis=0)
    steps = steps[np.linalg.norm(steps, axis=1) > min_step]
    if len(steps) < 2:
        return 0.0
    unit = steps / np.linalg.norm(steps, axis=1, keepdims=True)
    return float(np.arccos(np.clip(np.sum(unit[:-1] * unit[1:], axis=1), -1.0, 1.0)).sum())


def mean_squared_jerk(positions, dt: float) -> float:
    """Mean squared jerk (m^2/s^6) of a (K, 3) TCP path sampled every `dt` s (third finite difference)."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if not dt > 0:
        raise ValueError(f"dt: expected a positive sampling period in s, got {dt}")
    if len(positions) < 4:
        return 0.0
    jerk = np.diff(positions, n=3, axis=0) / dt**3
    return float(np.mean(np.sum(jerk**2, axis=1)))


def outcome_rates(records: list[dict]) -> dict[str, float]:
    """{'SR', 'CR', 'NCR'} over `records` (they sum to 1 by construction)."""
    if not records:
        raise ValueError("records: expected at least one episode record, got none")
    n = len(records)
    counts = {o: sum(r["outcome"] == o for r in records) for o in OUTCOMES}
    return {"SR": counts["success"] / n, "CR": counts["collision"] / n, "NCR": counts["not_completed"] / n}
