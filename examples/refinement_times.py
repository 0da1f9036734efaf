"""Refinement wall times of the CAPE rows on real benchmark episodes (docs/speed.md).

    python examples/refinement_times.py --policy-path results/train/checkpoints/last/pretrained_model

Runs CAPE (paper), CAPE and MPD+Refine with the main job's settings (`evaluation.methods`) on five
validation episodes of each task, one process, and prints the median and mean re-plan time. Timing
only: the validation split keeps the evaluation episodes out of it.
"""

import argparse
import statistics
import tempfile
from pathlib import Path

from lerobot_cape.evaluation.methods import Job, method_settings
from lerobot_cape.evaluation.runner import run_job

GUIDANCE = {"guidance_space": "metric", "guidance_scale": 0.05}  # the main job's shared inference settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--tasks", nargs="+", default=["hard_full", "medium_wrist"])
    parser.add_argument("--episodes", type=int, nargs="+", default=[0, 11, 22, 33, 44])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as out:
        for method in ("CAPE (paper)", "CAPE", "MPD+Refine"):
            for task in args.tasks:
                job = Job(method, task, tuple(args.episodes), method_settings(method, task), "speed",
                          inference=GUIDANCE)
                records = run_job(args.policy_path, job, Path(out), {"layout_split": "validation"},
                                  show_progress=False)
                times = [t for r in records for t in r.refinement_s]
                print(f"{method:13s} {task:13s} {len(times):4d} re-plans: median {1000 * statistics.median(times):7.2f} ms, "
                      f"mean {1000 * statistics.mean(times):7.2f} ms", flush=True)


if __name__ == "__main__":
    main()
