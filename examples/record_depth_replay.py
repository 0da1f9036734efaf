"""Record a short LeRobotDataset of depth frames from the env, then replay it through the depth processor step
into a `cape` policy's `select_action`: the path a real RGB-D camera's recordings take.

The bundled Panda's fixed front camera stands in for a RealSense: its depth is rendered (robot hulls, table,
obstacles, target), rounded to uint16 millimetres and stored as `observation.images.front_depth` with
`info.is_depth_map` (LeRobot's depth convention), the camera's intrinsics and world pose in that feature's
`info`, and the joint positions (robot removal) and the target's box (keep-out) as features of their own.
On replay, `DepthToPointCloudProcessorStep` is built from the dataset's metadata alone and prepended to the
policy's preprocessor. Without `--policy-path` it only builds the clouds and reports them.

    python examples/record_depth_replay.py --policy-path results/train/checkpoints/last/pretrained_model
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_cape.constants import OBS_GOAL, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_STATE, POSE_DIM
from lerobot_cape.envs.cameras import SceneDepthCamera
from lerobot_cape.envs.mjcf import SCENE_CAMERA, TARGET_NAME
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.perception.processor import (
    OBS_JOINT_POSITIONS,
    DepthToPointCloudProcessorStep,
    camera_to_dict,
    prepend_depth_step,
)

CAMERA = "front_depth"
DEPTH_KEY = f"observation.images.{CAMERA}"
TARGET_BOX = "observation.target_box"
HEIGHT, WIDTH = 240, 320


def record(root: Path, episode: int, steps: int) -> LeRobotDataset:
    """One episode: the TCP moves in a straight line towards the goal; each step stores the depth frame."""
    env = PandaClutterEnv(scene="medium", regime="full", max_episode_steps=steps)
    observation, _ = env.reset(seed=episode)
    camera = SceneDepthCamera(env.model, SCENE_CAMERA, HEIGHT, WIDTH, max_depth=2.5)
    spec = camera_to_dict(camera.spec)
    features = {
        DEPTH_KEY: {
            "dtype": "image",
            "shape": (HEIGHT, WIDTH, 1),
            "names": ["height", "width", "channels"],
            # A real camera's calibration: intrinsics from the SDK, world_from_camera from a calibration.
            "info": {
                "is_depth_map": True,
                "intrinsics": spec["intrinsics"],
                "world_from_camera": camera.pose(env.data).tolist(),
            },
        },
        OBS_JOINT_POSITIONS: {
            "dtype": "float32",
            "shape": (7,),
            "names": [f"joint{i + 1}" for i in range(7)],
        },
        TARGET_BOX: {"dtype": "float32", "shape": (6,), "names": ["cx", "cy", "cz", "hx", "hy", "hz"]},
        OBS_STATE: {"dtype": "float32", "shape": (POSE_DIM,), "names": None},
        OBS_GOAL: {"dtype": "float32", "shape": (POSE_DIM,), "names": None},
    }
    dataset = LeRobotDataset.create(
        "local/depth_replay", fps=10, features=features, root=root, use_videos=False
    )
    target = env.model.geom(TARGET_NAME).id
    box = np.concatenate([env.model.geom_pos[target], env.model.geom_size[target]]).astype(np.float32)
    start, goal = observation["agent_pos"].copy(), observation["goal"]
    for step in range(steps):
        depth_mm = np.round(camera.render(env.data) * 1000).clip(0, 65535).astype(np.uint16)[..., None]
        dataset.add_frame(
            {
                DEPTH_KEY: depth_mm,
                OBS_JOINT_POSITIONS: env.data.qpos[:7].astype(np.float32),
                TARGET_BOX: box,
                OBS_STATE: observation["agent_pos"],
                OBS_GOAL: goal,
                "task": "reach the goal",
            }
        )
        pose = start + (goal - start) * (step + 1) / steps
        observation, _, terminated, truncated, _ = env.step(pose.astype(np.float32))
        if terminated or truncated:
            break
    dataset.save_episode()
    dataset.finalize()
    camera.close()
    env.close()
    return dataset


def depth_step_from_metadata(dataset: LeRobotDataset) -> DepthToPointCloudProcessorStep:
    """The processor step as a user builds it from a recording: the camera's calibration from its feature."""
    info = dataset.meta.features[DEPTH_KEY]["info"]
    camera = {
        "name": CAMERA,
        "intrinsics": info["intrinsics"],
        "depth_unit": "mm",  # LeRobot returns depth frames as uint16 millimetres by default
        "world_from_camera": info["world_from_camera"],
        "max_depth": 2.5,
    }
    return DepthToPointCloudProcessorStep(cameras=[camera], keep_out_key=TARGET_BOX, robot_margin=0.01)


def draw(path: Path, depth_mm: np.ndarray, points: np.ndarray, camera: dict) -> None:
    """The depth frame with the cloud projected back onto it (OpenCV pinhole), and the cloud from above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    intrinsics, pose = camera["intrinsics"], np.asarray(camera["world_from_camera"])
    local = (points - pose[:3, 3]) @ pose[:3, :3]  # world -> camera frame (x right, y down, z forward)
    u = intrinsics["fx"] * local[:, 0] / local[:, 2] + intrinsics["cx"]
    v = intrinsics["fy"] * local[:, 1] / local[:, 2] + intrinsics["cy"]
    depth_m = np.where(depth_mm < 2500, depth_mm / 1000, np.nan)
    figure, (image, top) = plt.subplots(1, 2, figsize=(12, 4.6), gridspec_kw={"width_ratios": [1.35, 1]})
    shown = image.imshow(depth_m, cmap="gray")
    figure.colorbar(shown, ax=image, fraction=0.035, label="depth (m); white: no reading")
    dots = image.scatter(u, v, c=points[:, 2], s=4, cmap="autumn", vmin=0, vmax=0.2)
    image.set_title("front depth frame, obstacle cloud (robot, table, target removed)")
    image.set_axis_off()
    top.scatter(points[:, 1], points[:, 0], c=points[:, 2], s=4, cmap="autumn", vmin=0, vmax=0.2)
    top.set_aspect("equal")
    top.invert_xaxis()
    top.set_xlabel("world y (m)")
    top.set_ylabel("world x (m)")
    top.set_title(f"the same {len(points)} points from above")
    figure.colorbar(dots, ax=top, fraction=0.04, label="height above the table (m)")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    print(f"figure written to {path}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy-path", default=None)
    parser.add_argument("--episode", type=int, default=0, help="benchmark episode to record")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--root", type=Path, default=None, help="dataset folder (default: a temporary one)")
    parser.add_argument(
        "--figure", type=Path, default=None, help="PNG of the last cloud over its depth frame"
    )
    args = parser.parse_args()

    root = args.root or Path(tempfile.mkdtemp()) / "depth_replay"
    if root.exists():
        shutil.rmtree(root)
    record(root, args.episode, args.steps)
    dataset = LeRobotDataset("local/depth_replay", root=root)
    first = dataset[0][DEPTH_KEY]
    print(
        f"recorded {dataset.num_frames} frames to {root}; {DEPTH_KEY} comes back as {tuple(first.shape)} "
        f"{first.dtype}, {int(first.max())} at most"
    )

    step = depth_step_from_metadata(dataset)
    if args.policy_path:
        from lerobot.policies.factory import make_pre_post_processors

        from lerobot_cape.policy.modeling_cape import CapePolicy

        policy = CapePolicy.from_pretrained(args.policy_path)
        pre, post = make_pre_post_processors(policy.config, pretrained_path=args.policy_path)
        pre = prepend_depth_step(pre, step)
        policy.reset()
    else:
        pre = None
    step.reset()
    sizes, processing, targets = [], [], []
    for index in range(dataset.num_frames):
        item = dataset[index]
        frame = {key: item[key] for key in (DEPTH_KEY, OBS_JOINT_POSITIONS, TARGET_BOX, OBS_STATE, OBS_GOAL)}
        start = time.perf_counter()
        if pre is None:
            out = step.observation(frame)
            sizes.append(int(out[OBS_POINT_CLOUD_MASK].sum()))
            processing.append(time.perf_counter() - start)
            continue
        batch = pre(frame)
        processing.append(time.perf_counter() - start)
        sizes.append(int(batch[OBS_POINT_CLOUD_MASK].sum()))
        with torch.inference_mode():
            targets.append(post(policy.select_action(batch))[0].numpy())
    cloud = (out if pre is None else batch)[OBS_POINT_CLOUD]
    mask = (out if pre is None else batch)[OBS_POINT_CLOUD_MASK].reshape(-1) > 0
    points = cloud.reshape(-1, 3)[mask].numpy()
    print(f"cloud points per step (accumulated, P = {step.point_cloud_size}): {sizes}")
    print(
        f"last cloud spans {points.min(axis=0).round(3)} .. {points.max(axis=0).round(3)} m (x, y, z, world)"
    )
    print(
        f"preprocessing per frame (depth step{' + policy preprocessor' if pre else ''}): median "
        f"{1000 * statistics.median(processing):.2f} ms"
    )
    if args.figure:
        draw(args.figure, item[DEPTH_KEY].numpy().reshape(HEIGHT, WIDTH), points, step.cameras[0])
    if targets:
        hz = 1 / np.mean(policy.refinement_wall_times) if policy.refinement_wall_times else float("nan")
        print(
            f"select_action: {len(targets)} targets, first {targets[0][:3].round(3)}, "
            f"last {targets[-1][:3].round(3)} (m); refinement frequency {hz:.1f} Hz"
        )


if __name__ == "__main__":
    main()
