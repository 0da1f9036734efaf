"""How far the executed TCP path strays from the plan being executed (the README's tracking figures).

Runs benchmark episodes with every plan recorded and measures, after each control step, the distance
from the TCP to the polyline of the plan that step executed, how far the TCP moved in that step, and
the widest gap between consecutive waypoints of every plan executed. A collision whose last steps are centimetres off the plan is the controller cutting a
corner of a plan it could not follow in one step, not the plan running into the obstacle.

    python examples/tracking_error.py --policy-path results_full/train/checkpoints/last/pretrained_model \
        --tasks hard_full,concept_full --methods CAPE,MPD+Refine
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from lerobot_cape.evaluation.methods import METHODS, Job
from lerobot_cape.evaluation.reproduce import spread_episodes
from lerobot_cape.evaluation.runner import run_job

OFF_PLAN = 0.03  # m: farther than this from the plan counts as not following it


def distance_to_polyline(point: np.ndarray, polyline: np.ndarray) -> float:
    start, end = polyline[:-1], polyline[1:]
    segment = end - start
    t = np.clip(((point - start) * segment).sum(1) / np.maximum((segment * segment).sum(1), 1e-12), 0.0, 1.0)
    return float(np.min(np.linalg.norm(start + t[:, None] * segment - point, axis=1)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--tasks", default="hard_full,concept_full")
    parser.add_argument("--methods", default="CAPE,MPD+Refine")
    parser.add_argument("--episodes", type=int, default=20, help="spread over the layouts, as the ablations")
    parser.add_argument("--guidance-space", default="metric")
    parser.add_argument("--guidance-scale", type=float, default=0.05)
    args = parser.parse_args()
    inference = {"guidance_space": args.guidance_space, "guidance_scale": args.guidance_scale}

    out = Path(tempfile.mkdtemp(prefix="cape_tracking_"))
    for task in args.tasks.split(","):
        for method in args.methods.split(","):
            job = Job(method, task, spread_episodes(args.episodes), dict(METHODS[method]), "tracking",
                      record_plans=True, inference=inference)
            records = run_job(args.policy_path, job, out)
            deviations, spacing, moves, collisions_off_plan, collisions = [], [], [], 0, 0
            for r in records:
                executed, plans = np.asarray(r.executed), [np.asarray(p) for p in r.plans]
                # plans[k] is the plan step k executed; executed[k + 1] is where that step left the TCP.
                steps = [distance_to_polyline(executed[k + 1], plan) for k, plan in enumerate(plans)]
                deviations += steps
                spacing += [float(np.linalg.norm(np.diff(plan, axis=0), axis=1).max()) for plan in plans]
                moves += np.linalg.norm(np.diff(executed, axis=0), axis=1).tolist()
                if r.outcome == "collision":
                    collisions += 1
                    collisions_off_plan += max(steps[-3:]) > OFF_PLAN
            deviations, spacing, moves = np.asarray(deviations), np.asarray(spacing), np.asarray(moves)
            success = np.mean([r.outcome == "success" for r in records])
            print(f"{method} on {task}, {len(records)} episodes: SR {success:.2f}; TCP to the executed plan "
                  f"median {100 * np.median(deviations):.1f} cm, 90th percentile "
                  f"{100 * np.percentile(deviations, 90):.1f} cm, max {100 * deviations.max():.1f} cm; TCP step median "
                  f"{100 * np.median(moves):.1f} cm, max {100 * moves.max():.1f} cm; widest waypoint gap of a plan "
                  f"median {100 * np.median(spacing):.1f} cm, 90th percentile {100 * np.percentile(spacing, 90):.1f} cm; "
                  f"{collisions} collisions, {collisions_off_plan} of them with the TCP over "
                  f"{100 * OFF_PLAN:.0f} cm off the plan in the last 3 steps", flush=True)


if __name__ == "__main__":
    main()
