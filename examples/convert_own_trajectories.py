"""Turn your own end-effector trajectories into a dataset the `cape` policy trains on.

Each trajectory is a (T, 3) array of TCP positions in metres (world frame: tabletop at z = 0, robot
base at the origin facing +x) with orientations as quaternions (here [w, x, y, z]; pass
`scalar_first=False` for ROS/SciPy [x, y, z, w]) or as Euler angles (`poses_from_position_euler`).
The poses are resampled to one waypoint every 0.025 m of TCP path (the speed the policy learns is
then ~0.25 m/s at 10 Hz) and written as a LeRobotDataset with `observation.state`,
`observation.goal` and `action` (the next waypoint).

    python examples/convert_own_trajectories.py --root data/my_demos
    lerobot-train --policy.type=cape --dataset.repo_id=local/my_demos --dataset.root=data/my_demos ...
"""

import argparse
from pathlib import Path

import numpy as np

from lerobot_cape.data.conversion import (
    MAX_FRAMES,
    poses_from_position_euler,
    poses_from_position_quaternion,
    resample_by_path_length,
    write_dataset,
)


def example_trajectories(rng: np.random.Generator, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Stand-ins for recorded data: arcs over the table, gripper down, quaternions [w, x, y, z]."""
    trajectories = []
    for _ in range(count):
        start, goal = rng.uniform([0.3, -0.4, 0.05], [0.7, 0.4, 0.3], size=(2, 3))
        s = np.linspace(0.0, 1.0, 200)[:, None]
        positions = (1 - s) * start + s * goal
        positions[:, 2] += 0.1 * np.sin(np.pi * s[:, 0])
        yaw = np.linspace(0.0, rng.uniform(-1.0, 1.0), len(s))
        # Gripper pointing down (180 deg about x), then yaw about the world z axis.
        quaternions = np.stack([np.zeros_like(yaw), np.cos(yaw / 2), np.sin(yaw / 2), np.zeros_like(yaw)], axis=1)
        trajectories.append((positions, quaternions))
    return trajectories


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="output folder (must not exist)")
    parser.add_argument("--num-trajectories", type=int, default=10)
    args = parser.parse_args()

    episodes = []
    for positions, quaternions in example_trajectories(np.random.default_rng(0), args.num_trajectories):
        waypoints = resample_by_path_length(poses_from_position_quaternion(positions, quaternions))
        if len(waypoints) <= MAX_FRAMES:
            episodes.append(waypoints)
    # The same from Euler angles (roll, pitch, yaw about the fixed axes):
    euler_pose = poses_from_position_euler(np.array([[0.5, 0.0, 0.2]]), np.array([[np.pi, 0.0, 0.3]]))
    print("9-D pose from RPY:", np.round(euler_pose[0], 3))

    dataset = write_dataset(episodes, args.root, repo_id=f"local/{args.root.name}")
    print(f"wrote {dataset.meta.total_episodes} episodes, {dataset.meta.total_frames} frames to {args.root}")


if __name__ == "__main__":
    main()
