"""Obstacle-free plan quality of a checkpoint on held-out demonstrations (docs/results.md, Training).

For each episode of a dataset the policy has not trained on (e.g. `cape-make-dataset --num-trajectories
40 --root data/val40 --seed 99`), plans once from noise between the episode's start and goal with an
empty cloud (no guidance) and compares the plan with the RRT demonstration: path lengths, the largest
gap between waypoints, and the mean distance from each plan waypoint to the demonstration.

    python examples/plan_quality.py --policy-path results/train/checkpoints/last/pretrained_model \
        --dataset-root data/val40
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from lerobot_cape.constants import OBS_GOAL, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_STATE
from lerobot_cape.policy.modeling_cape import CapePolicy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--dataset-root", required=True)
    parser.add_argument("--episodes", type=int, default=40)
    args = parser.parse_args()

    torch.manual_seed(0)
    policy = CapePolicy.from_pretrained(args.policy_path)
    policy.config.planner = "mpd"  # one plan from noise per task
    policy.reset()
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=args.policy_path)
    dataset = LeRobotDataset("local/held_out", root=args.dataset_root)
    states = np.stack(dataset.hf_dataset[OBS_STATE])
    goals = np.stack(dataset.hf_dataset[OBS_GOAL])
    episode_index = np.array(dataset.hf_dataset["episode_index"])

    rows = []
    for episode in range(min(args.episodes, dataset.num_episodes)):
        frames = np.where(episode_index == episode)[0]
        demo = np.concatenate([states[frames], goals[frames[:1]]])[:, :3]
        policy.reset()
        batch = preprocessor({
            OBS_STATE: torch.from_numpy(states[frames[0]]).float(),
            OBS_GOAL: torch.from_numpy(goals[frames[0]]).float(),
            OBS_POINT_CLOUD: torch.zeros(16, 3),
            OBS_POINT_CLOUD_MASK: torch.zeros(16),  # empty cloud: no guidance
        })
        with torch.inference_mode():
            policy.select_action(batch)
        plan = policy.planned_trajectory()[0, :, :3].numpy()
        gaps = np.linalg.norm(np.diff(plan, axis=0), axis=1)
        deviation = np.mean([np.min(np.linalg.norm(demo - p, axis=1)) for p in plan])
        rows.append((gaps.sum(), np.linalg.norm(np.diff(demo, axis=0), axis=1).sum(), gaps.max(), deviation))
    plan_length, demo_length, max_gap, deviation = np.array(rows).T
    print(f"{len(rows)} tasks: plan length {plan_length.mean():.3f} m (demonstration {demo_length.mean():.3f} m), "
          f"largest waypoint gap {max_gap.mean():.3f} m, mean distance to the demonstration {deviation.mean():.3f} m")


if __name__ == "__main__":
    main()
