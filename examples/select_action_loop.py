"""Drive a robot with a trained `cape` policy from your own control loop, with your own point cloud.

The policy needs, every control step: the current end-effector pose (9-D: position in metres +
6-D rotation, world frame), the goal pose, and the obstacle point cloud in the world frame (for
example back-projected from an RGB-D camera, robot and table removed), and, when the checkpoint
guides the arm's links too (`arm_links`, as `cape-reproduce` trains it), the Panda's 7 joint angles.
It returns the next end-effector target pose, which your controller (IK + joint servos) tracks.

Here the "robot" is the bundled MuJoCo Panda and the "camera" is its obstacle cloud, but nothing
below uses LeRobot's rollout or the env's observation format: swap in your own state, goal and cloud.

    python examples/select_action_loop.py --policy-path results/train/checkpoints/last/pretrained_model
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from lerobot.policies.factory import make_pre_post_processors

from lerobot_cape.constants import OBS_GOAL, OBS_JOINTS, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_STATE
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.policy.modeling_cape import CapePolicy


def pad_cloud(points: np.ndarray, size: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Any (K, 3) cloud -> the fixed-size (size, 3) cloud and its mask the policy takes.

    Padding rows are zeros with mask 0; a larger cloud is subsampled. An empty cloud (K = 0) is allowed
    and means "no obstacle seen yet": the plan is then unguided.
    """
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(points) > size:
        points = points[np.random.default_rng(0).choice(len(points), size, replace=False)]
    cloud, mask = np.zeros((size, 3), np.float32), np.zeros(size, np.float32)
    cloud[: len(points)], mask[: len(points)] = points, 1.0
    return cloud, mask


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--planner", default="cape", choices=["cape", "mpd", "mpd_refine", "dp_guidance"])
    parser.add_argument("--seed", type=int, default=0, help="benchmark episode to play")
    args = parser.parse_args()

    policy = CapePolicy.from_pretrained(args.policy_path)
    policy.config.planner = args.planner
    policy.reset()  # re-reads the inference settings
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=args.policy_path)

    robot = PandaClutterEnv(scene="medium", regime="full", max_episode_steps=200)
    observation, _ = robot.reset(seed=args.seed)
    goal = observation["goal"]  # your task's goal pose
    obstacle_points = observation["point_cloud"][observation["point_cloud_mask"] > 0]  # your camera's points
    for step in range(200):  # noqa: B007 (20 s at 10 Hz; `step` is reported after the loop)
        cloud, mask = pad_cloud(obstacle_points)
        batch = preprocessor({
            OBS_STATE: torch.from_numpy(observation["agent_pos"]).float(),  # current end-effector pose
            OBS_GOAL: torch.from_numpy(goal).float(),
            OBS_POINT_CLOUD: torch.from_numpy(cloud),
            OBS_POINT_CLOUD_MASK: torch.from_numpy(mask),
            OBS_JOINTS: torch.from_numpy(observation["joint_positions"]).float(),  # read with arm_links only
        })
        with torch.inference_mode():
            target = postprocessor(policy.select_action(batch))[0].numpy()  # 9-D pose, metres
        observation, _, terminated, truncated, info = robot.step(target)  # your controller tracks it
        if terminated or truncated:
            break
    plan = policy.planned_trajectory()[0, :, :3].numpy()
    hz = 1.0 / np.mean(policy.refinement_wall_times) if policy.refinement_wall_times else float("nan")
    print(f"{info['outcome']} after {step + 1} steps; last plan from {plan[0].round(3)} to {plan[-1].round(3)}; "
          f"refinement frequency {hz:.1f} Hz")
    robot.close()


if __name__ == "__main__":
    main()
