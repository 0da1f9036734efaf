"""Speed of depth -> cloud on this machine: `python -m lerobot_cape.benchmarks.perception_speed`; prints figures,
asserts nothing.

A 640 x 480 depth frame of the bundled Panda among two obstacles, rendered in MuJoCo from the fixed scene
camera and from the wrist camera, converted to uint16 millimetres as a RealSense delivers it, then (1) the
median time of one frame through `DepthPointCloud.frame_points` (back-projection, table plane, voxels,
keep-out, robot) and
(2) CAPE refinements fed that raw frame every step through `DepthToPointCloudProcessorStep` (2048-point cloud,
random network of the default size, batch 1): the median of processing + refinement on the steps that refine.
"""

from __future__ import annotations

import argparse
import statistics
import time

import mujoco
import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_cape.constants import (
    ACTION,
    OBS_GOAL,
    OBS_POINT_CLOUD,
    OBS_POINT_CLOUD_MASK,
    OBS_STATE,
    POSE_DIM,
)
from lerobot_cape.envs.mjcf import SCENE_CAMERA, obstacle_xml, scene_camera_xml
from lerobot_cape.envs.scenes import BOX, CYLINDER, Obstacle
from lerobot_cape.perception.depth_cloud import (
    DepthCamera,
    DepthPointCloud,
    mujoco_camera_pose,
    mujoco_depth_camera,
)
from lerobot_cape.perception.filters import RobotBodyFilter
from lerobot_cape.perception.processor import DepthToPointCloudProcessorStep, camera_to_dict
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.modeling_cape import CapePolicy
from lerobot_cape.robot.panda_model import (
    HOME_QPOS,
    OBSTACLE_GROUP,
    ROBOT_VISUAL_GROUP,
    TABLE_GROUP,
    panda_scene_xml,
)

HEIGHT, WIDTH = 480, 640
OBSTACLES = (
    Obstacle(BOX, (0.5, 0.12, 0.08), (0.03, 0.03, 0.08), 0.3),
    Obstacle(CYLINDER, (0.45, -0.15, 0.1), (0.03, 0.1), 0.0),
)


def _frames():
    xml = panda_scene_xml(
        extra_worldbody=scene_camera_xml() + "".join(obstacle_xml(i, o) for i, o in enumerate(OBSTACLES))
    )
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    data.qpos[:7] = HOME_QPOS
    mujoco.mj_forward(model, data)
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    option.geomgroup[[TABLE_GROUP, OBSTACLE_GROUP, ROBOT_VISUAL_GROUP]] = 1
    option.sitegroup[:] = 0
    frames = {}
    with mujoco.Renderer(model, HEIGHT, WIDTH) as renderer:
        renderer.enable_depth_rendering()
        for name in (SCENE_CAMERA, "wrist_camera"):
            renderer.update_scene(data, camera=name, scene_option=option)
            depth_mm = np.round(renderer.render() * 1000).clip(0, 65535).astype(np.uint16)[..., None]
            metres = mujoco_depth_camera(model, name, HEIGHT, WIDTH, max_depth=2.5)
            pose = tuple(map(tuple, mujoco_camera_pose(data, model.camera(name).id)))
            camera = DepthCamera(
                **{
                    **metres.__dict__,
                    "depth_unit": "mm",
                    "mount_body": None,
                    "body_from_camera": None,
                    "world_from_camera": pose,
                }
            )
            frames[name] = (camera, depth_mm)
    return model, frames


def _random_cape_policy() -> CapePolicy:
    """A randomly initialised network of the default size over a workspace like the benchmark's."""
    config = CapeConfig(device="cpu", push_to_hub=False, planner="cape")
    pose = PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,))
    config.input_features = {OBS_STATE: pose, OBS_GOAL: pose}
    config.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(POSE_DIM,))}
    stats = {
        ACTION: {
            "min": torch.tensor([0.2, -0.4, 0.0] + [-1.0] * 6),
            "max": torch.tensor([0.8, 0.4, 0.3] + [1.0] * 6),
        }
    }
    torch.manual_seed(0)
    return CapePolicy(config, dataset_stats=stats).eval()


def _median_ms(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--steps", type=int, default=41, help="select_action calls fed a raw frame each")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    model, frames = _frames()
    import os

    print(
        f"1-min load average {os.getloadavg()[0]:.2f}; frames {HEIGHT} x {WIDTH} = {HEIGHT * WIDTH} "
        "pixels, uint16 mm"
    )
    for name, (camera, depth) in frames.items():
        for stride in (1, "auto"):
            cloud = DepthPointCloud(
                [camera], robot=RobotBodyFilter(model, [f"robot_joint{i + 1}" for i in range(7)]),
                pixel_stride=stride,
            )
            points = cloud.frame_points(name, depth, HOME_QPOS)
            ms = _median_ms(lambda c=cloud, n=name, d=depth: c.frame_points(n, d, HOME_QPOS), args.repeats)
            print(
                f"depth -> cloud, {name:13s} pixel stride {stride} ({cloud.pixel_strides[name]}): {ms:6.2f} ms "
                f"median of {args.repeats} (target <= 5 ms), {len(points)} points kept"
            )

    camera, depth = frames[SCENE_CAMERA]
    for stride in (1, "auto"):
        step = DepthToPointCloudProcessorStep(cameras=[camera_to_dict(camera)], point_cloud_size=2048,
                                              pixel_stride=stride)
        _refinement_through_processor(step, camera, depth, args.steps, f"pixel stride {stride}")


def _refinement_through_processor(step, camera, depth, steps: int, label: str) -> None:
    policy = _random_cape_policy()
    generator = torch.Generator().manual_seed(1)
    fixed_cloud = torch.rand(1, 2048, 3, generator=generator) * torch.tensor([0.1, 0.4, 0.3]) + torch.tensor(
        [0.45, -0.2, 0.0]
    )
    # Normalised poses: positions apart, the identity rotation (the rotation's statistics span [-1, 1]).
    rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    base = {
        OBS_STATE: torch.tensor([[-0.5, -0.5, -0.5, *rotation]]),
        OBS_GOAL: torch.tensor([[0.5, 0.5, 0.5, *rotation]]),
        OBS_POINT_CLOUD: fixed_cloud,
        OBS_POINT_CLOUD_MASK: torch.ones(1, 2048),
    }
    frame = {
        "observation.images." + camera.name: torch.from_numpy(depth.astype(np.int32)),
        "observation.joint_positions": torch.tensor(HOME_QPOS),
    }
    with torch.inference_mode():
        fixed_cloud_refinements, through_processor = [], []
        for feed_frames in (False, True):
            policy.reset()
            step.reset()
            policy.refinement_wall_times.clear()
            processing = []
            for _ in range(steps):
                start = time.perf_counter()
                observation = dict(base)
                if feed_frames:
                    out = step.observation(dict(frame))
                    observation[OBS_POINT_CLOUD] = out[OBS_POINT_CLOUD][None]
                    observation[OBS_POINT_CLOUD_MASK] = out[OBS_POINT_CLOUD_MASK][None]
                processing.append(time.perf_counter() - start)
                before = len(policy.refinement_wall_times)
                policy.select_action(observation)
                if len(policy.refinement_wall_times) > before:
                    total = processing[-1] + policy.refinement_wall_times[-1]
                    (through_processor if feed_frames else fixed_cloud_refinements).append(total)
    fixed_ms = 1000 * statistics.median(fixed_cloud_refinements)
    raw_ms = 1000 * statistics.median(through_processor)
    print(f"CAPE refinement, fixed 2048-point cloud:          {fixed_ms:6.2f} ms ({1000 / fixed_ms:6.1f} Hz)")
    print(
        f"CAPE refinement + a raw {HEIGHT * WIDTH}-point frame processed ({label}): {raw_ms:6.2f} ms "
        f"({1000 / raw_ms:6.1f} Hz, "
        f"ratio {raw_ms / fixed_ms:4.2f}, target <= 1.5 and >= 100 Hz), median of {len(through_processor)}"
    )


if __name__ == "__main__":
    main()
