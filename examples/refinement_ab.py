"""Refinement wall time of two CAPE settings A/B in one process, and whether their episodes agree.

    python examples/refinement_ab.py --policy-path <pretrained_model dir> --task hard_full \
        --b '{"arm_links": false}'
    python examples/refinement_ab.py --policy-path <pretrained_model dir> --task hard_full \
        --b '{"trace_network": false}'
    python examples/refinement_ab.py --policy-path <pretrained_model dir> --task hard_full --b-unbounded-search

Runs the Table I row `--method` (default CAPE, its settings from `evaluation.methods`) on `--episodes`
validation episodes of `--task`, as A (the row's settings plus `--a`) and B (plus `--b`), alternating A and
B `--rounds` times, and prints each variant's median and mean refinement, its median first plan, and how
many episodes the two ended identically (outcome, steps, path length). Timings on a shared or virtual CPU drift between runs by
up to a third; alternating in one process is what makes the two comparable.

`--b-unbounded-search` runs B with the nearest-point search unbounded (`within` ignored), the search the
cost used before it stopped at the spheres' reach: B then measures what the bound saves, and the episode
comparison checks that it changes nothing.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from contextlib import contextmanager
from pathlib import Path

from lerobot_cape.evaluation.methods import Job, method_settings
from lerobot_cape.evaluation.reproduce import spread_episodes
from lerobot_cape.evaluation.runner import run_job
from lerobot_cape.policy import collision_cost


@contextmanager
def unbounded_search(enabled: bool):
    bounded = collision_cost.nearest_obstacle_distance
    if enabled:
        collision_cost.nearest_obstacle_distance = (
            lambda centres, cloud, within=None, steps=None: bounded(centres, cloud, steps=steps))
    try:
        yield
    finally:
        collision_cost.nearest_obstacle_distance = bounded


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--method", default="CAPE", choices=["CAPE", "MPD+Refine"])
    parser.add_argument("--task", default="hard_full")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--a", type=json.loads, default={}, help="settings added to the row's for A (JSON)")
    parser.add_argument("--b", type=json.loads, default={}, help="settings added to the row's for B (JSON)")
    parser.add_argument("--b-unbounded-search", action="store_true")
    args = parser.parse_args()
    inference = {"guidance_space": "metric", "guidance_scale": 0.05}  # the main job's shared settings
    variants = {"A": (args.a, False), "B": (args.b, args.b_unbounded_search)}
    times, first_plans, episodes = {"A": [], "B": []}, {"A": [], "B": []}, {"A": {}, "B": {}}
    for round_ in range(args.rounds):
        for name, (extra, unbounded) in variants.items():
            job = Job(args.method, args.task, spread_episodes(args.episodes),
                      {**method_settings(args.method, args.task), **extra}, f"ab{round_}{name}", inference=inference)
            with tempfile.TemporaryDirectory() as out, unbounded_search(unbounded):
                records = run_job(args.policy_path, job, Path(out), {"layout_split": "validation"},
                                  show_progress=False)
            times[name] += [t for r in records for t in r.refinement_s]
            first_plans[name] += [t for r in records for t in r.first_plan_s]
            episodes[name].update({r.seed: (r.outcome, r.steps, round(r.path_length, 9)) for r in records})
    for name, (extra, unbounded) in variants.items():
        label = json.dumps(extra) + (" unbounded search" if unbounded else "")
        print(f"{name} {label}: refinement median {1000 * statistics.median(times[name]):.2f} ms, mean "
              f"{1000 * statistics.mean(times[name]):.2f} ms, of {len(times[name])}; first plan median "
              f"{1000 * statistics.median(first_plans[name]):.2f} ms, of {len(first_plans[name])}")
    same = sum(episodes["A"][s] == episodes["B"][s] for s in episodes["A"])
    print(f"episodes ended identically (outcome, steps, path length): {same} of {len(episodes['A'])}")


if __name__ == "__main__":
    main()
