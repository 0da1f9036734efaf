"""Obstacle point clouds: on the obstacle surfaces, fixed size with documented padding, and what the wrist camera sees."""

import mujoco
import numpy as np
import pytest

from lerobot_cape.envs.cameras import WRIST_CAMERA, WristDepthCamera
from lerobot_cape.envs.layouts import get_layout
from lerobot_cape.envs.mjcf import build_model, obstacle_xml
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.envs.point_cloud import (
    VoxelCloud,
    exposed_area,
    fixed_size_cloud,
    sample_obstacle_surfaces,
)
from lerobot_cape.envs.scenes import BOX, CYLINDER, Obstacle
from lerobot_cape.robot.panda_model import OBSTACLE_GROUP, obstacle_geom_ids, panda_scene_xml


def _surface_distance(points, obstacles):
    return np.min(np.stack([o.surface_distance(points) for o in obstacles]), axis=0)


def test_full_cloud_points_lie_on_obstacle_surfaces_area_weighted():
    obstacles = (
        Obstacle(BOX, (0.5, 0.1, 0.05), (0.03, 0.02, 0.05), 0.4),
        Obstacle(CYLINDER, (0.4, -0.2, 0.1), (0.06, 0.1), 0.0),
    )
    points = sample_obstacle_surfaces(obstacles, 20_000, np.random.default_rng(0))
    assert points.shape == (20_000, 3)
    assert np.max(_surface_distance(points, obstacles)) < 1e-9
    assert np.min(points[:, 2]) >= 0.0  # nothing below the table
    share = np.mean(obstacles[0].surface_distance(points) < 1e-9)
    expected = exposed_area(obstacles[0]) / (exposed_area(obstacles[0]) + exposed_area(obstacles[1]))
    assert share == pytest.approx(expected, abs=0.01)


def test_full_cloud_points_touch_the_simulated_obstacle_geoms():
    layout = get_layout("hard", 0)
    probe_radius = 0.001
    probe = (
        f'<body name="probe" mocap="true">'
        f'<geom name="probe" type="sphere" size="{probe_radius}" contype="0" conaffinity="0"/></body>'
    )
    obstacles_xml = "".join(obstacle_xml(i, o) for i, o in enumerate(layout.obstacles))
    model = mujoco.MjModel.from_xml_string(panda_scene_xml(extra_worldbody=obstacles_xml + probe))
    data = mujoco.MjData(model)
    probe_id, obstacle_ids = model.geom("probe").id, obstacle_geom_ids(model)
    for point in sample_obstacle_surfaces(layout.obstacles, 100, np.random.default_rng(1)):
        data.mocap_pos[0] = point
        mujoco.mj_kinematics(model, data)
        # MuJoCo's own signed distance: a probe sphere centred on a surface point penetrates by its radius.
        distance = min(mujoco.mj_geomDistance(model, data, probe_id, int(g), 0.1, None) for g in obstacle_ids)
        assert distance == pytest.approx(-probe_radius, abs=1e-6)


def test_small_cloud_is_zero_padded_with_mask_zero_and_large_cloud_subsampled_reproducibly():
    points = np.random.default_rng(0).uniform(size=(10, 3))
    cloud, mask = fixed_size_cloud(points, 16, np.random.default_rng(0))
    assert cloud.dtype == mask.dtype == np.float32
    assert np.array_equal(mask, np.r_[np.ones(10), np.zeros(6)])
    assert np.all(cloud[10:] == 0) and np.allclose(cloud[:10], points)
    many = np.random.default_rng(1).uniform(size=(100, 3))
    first, mask = fixed_size_cloud(many, 16, np.random.default_rng(5))
    again, _ = fixed_size_cloud(many, 16, np.random.default_rng(5))
    assert np.array_equal(first, again) and mask.sum() == 16
    assert len({tuple(p) for p in first}) == 16  # no point twice
    assert all(any(np.allclose(p, q) for q in many.astype(np.float32)) for p in first)


def test_voxel_cloud_keeps_one_point_per_voxel_and_stops_growing():
    cloud = VoxelCloud(0.01)
    points = np.random.default_rng(0).uniform(0, 0.1, size=(5000, 3))
    cloud.add(points)
    count = len(cloud.points)
    assert count <= 1000
    keys = np.floor(cloud.points / 0.01).astype(int)
    assert len(np.unique(keys, axis=0)) == count
    cloud.add(points + 1e-4)
    assert len(cloud.points) <= count + 400  # only voxels the shift crossed into
    cloud.add(cloud.points.copy())
    assert len(cloud.points) == len(np.unique(np.floor(cloud.points / 0.01).astype(int), axis=0))


def test_depth_back_projection_agrees_with_mujoco_ray_casts():
    layout = get_layout("hard", 0)
    model = build_model(layout)
    data = mujoco.MjData(model)
    data.qpos[:7] = layout.initial_poses[0].qpos
    mujoco.mj_forward(model, data)
    camera = WristDepthCamera(model, 48, 64, max_depth=3.0)
    points = camera.world_points(data)
    camera.close()
    # One point per 1 cm voxel (the perception path's downsampling): 24 on this 48 x 64 view.
    assert len(points) > 20
    cam = model.camera(WRIST_CAMERA).id
    origin = data.cam_xpos[cam]
    groups = np.zeros(6, dtype=np.uint8)
    groups[OBSTACLE_GROUP] = 1
    geom_id = np.zeros(1, dtype=np.int32)
    for point in points[:: max(1, len(points) // 40)]:
        direction = point - origin
        distance = np.linalg.norm(direction)
        hit = mujoco.mj_ray(model, data, origin, direction / distance, groups, 1, -1, geom_id)
        assert hit == pytest.approx(distance, abs=5e-3)


def test_wrist_cloud_holds_only_seen_obstacle_surfaces_never_robot_or_table():
    env = PandaClutterEnv("hard", "wrist", point_cloud_size=4096)
    observation, _ = env.reset(seed=0)
    obstacles = env.layout.obstacles
    cam = env.model.camera(WRIST_CAMERA).id
    first = observation["point_cloud"][observation["point_cloud_mask"] > 0].astype(np.float64)
    assert len(first) > 0
    assert np.max(_surface_distance(first, obstacles)) < 3e-3
    # Every point of the first view lies inside the camera's frustum at reset.
    local = (first - env.data.cam_xpos[cam]) @ env.data.cam_xmat[cam].reshape(3, 3)
    depth = -local[:, 2]
    tan_half_fovy = np.tan(np.deg2rad(env.model.cam_fovy[cam]) / 2)
    height, width = env.wrist_camera_size
    assert np.all(depth > 0)
    assert np.all(np.abs(local[:, 1]) / depth <= tan_half_fovy * (1 + 1e-3))
    assert np.all(np.abs(local[:, 0]) / depth <= tan_half_fovy * width / height * (1 + 1e-3))
    start = observation["agent_pos"].astype(np.float64)
    for k in range(8):
        action = start.copy()
        action[:3] += [0.0, -0.02 * k, 0.02]
        observation, *_ = env.step(action)
    later = observation["point_cloud"][observation["point_cloud_mask"] > 0].astype(np.float64)
    assert len(later) >= len(first)
    distance = _surface_distance(later, obstacles)
    assert np.max(distance) < 3e-3  # robot and table points would be far from every obstacle surface
    # The full cloud sees more than the wrist camera can.
    assert len(later) < 4096
    env.close()
