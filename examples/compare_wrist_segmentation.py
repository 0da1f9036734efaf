"""The wrist regime through `lerobot_cape.perception` against the render-segmented path, same episodes.

    python examples/compare_wrist_segmentation.py --policy-path <pretrained_model dir> [--episodes 20]

Runs a Table I row on Env3 wrist (validation layouts) twice, with `wrist_segmentation="robot_model"` (what
a real depth camera sees, table, target and robot removed by `DepthPointCloud`) and `"render"` (the
obstacles drawn alone), and prints both outcome counts and every episode whose outcome or length differs.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from lerobot_cape.evaluation.methods import METHODS, Job, method_settings
from lerobot_cape.evaluation.reproduce import spread_episodes
from lerobot_cape.evaluation.runner import run_job


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--method", default="CAPE", choices=[m for m in METHODS if "OMPL" not in m and "DP" not in m])
    parser.add_argument("--task", default="medium_wrist")
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    job = Job(args.method, args.task, spread_episodes(args.episodes), method_settings(args.method, args.task))
    runs = {}
    with tempfile.TemporaryDirectory() as out:
        for segmentation in ("robot_model", "render"):
            env = {"layout_split": "validation", "wrist_segmentation": segmentation}
            records = run_job(args.policy_path, job, Path(out) / segmentation, env, show_progress=False)
            runs[segmentation] = {r.seed: (r.outcome, r.steps) for r in records}
            outcomes = [o for o, _ in runs[segmentation].values()]
            print(f"{args.method}, {segmentation:11s}: " + ", ".join(f"{o} {outcomes.count(o)}" for o in sorted(set(outcomes))))
    new, old = runs["robot_model"], runs["render"]
    same = sum(new[s][0] == old[s][0] for s in new)
    print(f"same outcome in {same} of {len(new)} episodes")
    for seed in new:
        if new[seed] != old[seed]:
            print(f"  episode {seed}: robot_model {new[seed]}, render {old[seed]}")


if __name__ == "__main__":
    main()
