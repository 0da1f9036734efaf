"""When a benchmark episode's collision with a moving obstacle happened relative to that obstacle's motion: the
time since it last turned back or stopped, and how far a linear extrapolation made 0.3 / 0.6 / 1.0 s before
the collision was from where the obstacle then was (the layouts' true motion, `MovingObstacle`). Reads the episode
records of `cape-reproduce` or `runner.run_job` (`episodes/*.jsonl`, records with `collision_obstacles`).

    python examples/moving_collision_timing.py RECORDS.jsonl [--split validation]
"""

import argparse
import json
from pathlib import Path

import numpy as np

from lerobot_cape.envs.layouts import get_layout
from lerobot_cape.envs.panda_clutter_env import CONTROL_PERIOD


def turns(obstacle, until: float, dt: float = 0.002) -> np.ndarray:
    """Times (s) at which the obstacle's motion along its line turned back or stopped, up to `until`."""
    times = np.arange(0.0, until + 1e-9, dt)
    direction = np.sign(np.gradient(obstacle.distance_travelled(times), times))
    return times[1:][np.diff(direction) != 0]


def extrapolation_error(obstacle, t: float, ahead: float) -> float | None:
    """m between the obstacle at t and its position extrapolated linearly from t - ahead (None before t = 0)."""
    t0 = t - ahead
    if t0 - CONTROL_PERIOD < 0:
        return None
    velocity = (obstacle.position(t0) - obstacle.position(t0 - CONTROL_PERIOD)) / CONTROL_PERIOD
    return float(np.linalg.norm(obstacle.position(t0) + velocity * ahead - obstacle.position(t)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("records")
    parser.add_argument("--split", default="validation", choices=("eval", "validation"))
    args = parser.parse_args()
    within = total = 0
    for record in map(json.loads, Path(args.records).read_text().splitlines()):
        if record["outcome"] != "collision" or not record.get("collision_obstacles"):
            continue
        layout = get_layout(record["scene"], record["layout"], args.split)
        index, t = record["collision_obstacles"][0], record["steps"] * CONTROL_PERIOD
        if index < len(layout.obstacles):
            print(f"seed {record['seed']}: static obstacle {index}")
            continue
        obstacle = layout.moving[index - len(layout.obstacles)]
        earlier = turns(obstacle, t)
        since = t - earlier[-1] if len(earlier) else None
        errors = [extrapolation_error(obstacle, t, ahead) for ahead in (0.3, 0.6, 1.0)]
        total += 1
        within += since is not None and since < 1.0
        print(f"seed {record['seed']}: t {t:.1f} s, speed {obstacle.speed:.2f} m/s, "
              f"since it turned or stopped {'never' if since is None else f'{since:.2f} s'}, extrapolation error "
              f"0.3 / 0.6 / 1.0 s ahead {' / '.join('-' if e is None else f'{e:.3f}' for e in errors)} m")
    print(f"{within} of {total} collisions with a moving obstacle within 1 s after it turned back or stopped")


if __name__ == "__main__":
    main()
