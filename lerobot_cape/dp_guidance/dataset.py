"""The RRT LeRobotDataset as Diffusion Policy reads it: `observation.goal` stored as `observation.environment_state`.

    python -m lerobot_cape.dp_guidance.dataset --root data/cape_rrt --output data/cape_rrt_dp

`lerobot-train` refuses `--rename_map` for a policy trained from scratch, and `DiffusionPolicy` accepts a
state-only dataset only with an environment state, so the goal is written under that key by LeRobot's own
`dataset_tools.modify_features`; frames, episodes and every other feature are copied unchanged.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from lerobot.datasets.dataset_tools import modify_features
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_cape.constants import OBS_GOAL

STATS_FILE = Path("meta") / "stats.json"


def goal_as_environment_state(root: Path, output: Path, repo_id: str = "local/cape_rrt_dp") -> LeRobotDataset:
    """Writes the dataset at `root` to `output` with its goal under `observation.environment_state`."""
    source = LeRobotDataset(repo_id, root=root)
    if OBS_GOAL not in source.meta.features:
        raise ValueError(f"{root}: expected a feature {OBS_GOAL!r}, got {sorted(source.meta.features)}")
    goal = np.stack(source.hf_dataset.with_format("numpy")[OBS_GOAL]).astype(np.float32)
    modify_features(
        source,
        add_features={OBS_ENV_STATE: (goal, dict(source.meta.features[OBS_GOAL]))},
        remove_features=[OBS_GOAL],
        output_dir=output,
        repo_id=repo_id,
    )
    # modify_features keeps the statistics of the features it copies only; the goal's are the same numbers.
    stats = json.loads((output / STATS_FILE).read_text())
    stats[OBS_ENV_STATE] = json.loads((root / STATS_FILE).read_text())[OBS_GOAL]
    (output / STATS_FILE).write_text(json.dumps(stats, indent=4))
    return LeRobotDataset(repo_id, root=output)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, required=True, help="a dataset written by cape-make-dataset")
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--repo-id", default="local/cape_rrt_dp")
    args = parser.parse_args(argv)
    dataset = goal_as_environment_state(args.root, args.output, args.repo_id)
    print(f"{dataset.meta.total_episodes} episodes, {dataset.meta.total_frames} frames in {args.output}")


if __name__ == "__main__":
    main()
