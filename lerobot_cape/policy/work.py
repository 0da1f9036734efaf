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
    # and, per batch size B the network ran at, `network_calls_b<B>`: its passes at that size (a pass's cost
    # is far from linear in B on a CPU, so the latency model prices each size as measured).
    # Diffusion Policy's own network (DP, DP+Guidance: `dp_guidance`), a far larger U-Net than CAPE's.
    "dp_network_calls": "batched forward passes of Diffusion Policy's U-Net",
    # Per waypoint, not per chunk: a pass's cost grows with the chunk's horizon (the DP rows run different ones).
    "dp_network_waypoints": "waypoints through those passes (batch size x horizon, summed)",
    # The OMPL rows (`evaluation.classical`).
    "geometry_checks": "OMPL validity checks against the layout's true obstacles (MuJoCo collision)",
    "cloud_checks": "OMPL validity checks against the received cloud (limits, self-collision, points)",
    "point_distances": "robot-geom-to-point distances those cloud checks computed (mj_geomDistance)",
    "ik_solves": "inverse-kinematics solves (the OMPL rows' joints from observed poses)",
}

NETWORK_PASSES_AT = "network_calls_b"  # + the batch size: the passes of the denoising network at that size

_COUNTS: dict[str, int] = dict.fromkeys(WORK_ITEMS, 0)


def count(item: str, amount: int = 1) -> None:
    _COUNTS[item] = _COUNTS.get(item, 0) + int(amount)


def count_network_pass(batch: int) -> None:
    """One pass of the denoising network over `batch` trajectories."""
    count("network_calls")
    count("network_rows", batch)
    count(f"{NETWORK_PASSES_AT}{batch}")


def snapshot() -> dict[str, int]:
    return dict(_COUNTS)


def since(before: dict[str, int]) -> dict[str, int]:
    """The work done since `before` (a `snapshot()`): every item of WORK_ITEMS, and the batch sizes passed at."""
    return {item: n - before.get(item, 0) for item, n in _COUNTS.items()
            if item in WORK_ITEMS or n - before.get(item, 0)}
