"""Counts of the work planning does, for a latency model that charges each call for it.

`evaluation.realtime` turns a planning call's counts into simulated time at unit costs calibrated on
the machine (`cape-calibrate-latency`), so that a table's latencies are deterministic: the same call
costs the same on every rerun, whatever else the machine is doing. The counters are process-wide
integers incremented where the work happens; read them with `snapshot()` before a call and
`since(before)` after it.
"""

from __future__ import annotations

# What each counter counts:
WORK_ITEMS: dict[str, str] = {
    "network_calls": "batched forward passes of the denoising network",
    "network_rows": "trajectories through those passes (the sum of their batch sizes)",
    "cost_gradients": "collision-cost evaluations with their gradient (guided denoising steps)",
    "nearest_queries": "nearest-obstacle searches (the guidance cost's and the prior-quality check's)",
    "nearest_points": "sphere centres looked up by those searches",
    "arm_predictions": "waypoints whose arm-link spheres were predicted from the joint angles",
    # Diffusion Policy's own network (DP, DP+Guidance: `dp_guidance`), a far larger U-Net than CAPE's.
    "dp_network_calls": "batched forward passes of Diffusion Policy's U-Net",
    "dp_network_rows": "chunks through those passes (the sum of their batch sizes)",
    # The OMPL rows (`evaluation.classical`).
    "geometry_checks": "OMPL validity checks against the layout's true obstacles (MuJoCo collision)",
    "cloud_checks": "OMPL validity checks against the received cloud (limits, self-collision, points)",
    "point_distances": "robot-geom-to-point distances those cloud checks computed (mj_geomDistance)",
    "ik_solves": "inverse-kinematics solves (the OMPL rows' joints from observed poses)",
}

_COUNTS: dict[str, int] = dict.fromkeys(WORK_ITEMS, 0)


def count(item: str, amount: int = 1) -> None:
    _COUNTS[item] += int(amount)


def snapshot() -> dict[str, int]:
    return dict(_COUNTS)


def since(before: dict[str, int]) -> dict[str, int]:
    """The work done since `before` (a `snapshot()`)."""
    return {item: _COUNTS[item] - before[item] for item in WORK_ITEMS}
