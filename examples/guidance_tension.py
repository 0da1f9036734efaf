"""The guidance-denoising tension on one validation layout: one first plan per guidance setting.

Plays the first observation of a validation episode (CAPE_LAYOUT_SPLIT=validation layouts, never the
evaluation ones) and prints, for lambda = 0 and for each (lambda, guidance space), the plan's smallest
clearance to the obstacle cloud, its collision cost and its path length (the README's diagnosis).

    CAPE_LAYOUT_SPLIT=validation python examples/guidance_tension.py \
        --policy-path results/train/checkpoints/last/pretrained_model --scene medium --seed 5
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from lerobot.policies.factory import make_pre_post_processors

from lerobot_cape.constants import OBS_GOAL, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_STATE
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.policy.modeling_cape import CapePolicy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--scene", default="medium")
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()

    policy = CapePolicy.from_pretrained(args.policy_path)
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=args.policy_path)
    env = PandaClutterEnv(scene=args.scene, regime="full")
    observation, _ = env.reset(seed=args.seed)
    cloud = observation["point_cloud"][observation["point_cloud_mask"] > 0]
    batch = preprocessor({
        OBS_STATE: torch.from_numpy(observation["agent_pos"]).float(),
        OBS_GOAL: torch.from_numpy(observation["goal"]).float(),
        OBS_POINT_CLOUD: torch.from_numpy(observation["point_cloud"]).float(),
        OBS_POINT_CLOUD_MASK: torch.from_numpy(observation["point_cloud_mask"]).float(),
    })
    clearance_threshold = policy.config.sphere_radius + policy.config.safety_margin
    for scale, space in [(0.0, "normalized"), (0.2, "normalized"), (0.2, "metric"), (1.0, "normalized"),
                         (1.0, "metric")]:
        policy.config.guidance_scale, policy.config.guidance_space = scale, space
        policy.reset()  # re-reads the inference settings
        torch.manual_seed(0)  # the same noise for every setting
        with torch.inference_mode():
            policy.select_action(batch)
        plan = policy.planned_trajectory()[0, :, :3].numpy()
        clearance = np.linalg.norm(cloud[None] - plan[:, None], axis=2).min(axis=1)
        cost = np.maximum(0.0, clearance_threshold - clearance).sum()
        length = np.linalg.norm(np.diff(plan, axis=0), axis=1).sum()
        print(f"lambda {scale:<4} {space:<10}: smallest clearance {clearance.min():.3f} m, cost {cost:.3f}, "
              f"path length {length:.2f} m")
    env.close()


if __name__ == "__main__":
    main()
