"""Depth frames rendered in MuJoCo -> world points: on the surfaces seen, without robot, table or target."""

import mujoco
import numpy as np
import pytest
import torch
from lerobot.processor import PolicyProcessorPipeline

from lerobot_cape.constants import OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK
from lerobot_cape.envs.mjcf import SCENE_CAMERA, obstacle_xml, scene_camera_xml
from lerobot_cape.envs.scenes import BOX, CYLINDER, Obstacle
from lerobot_cape.perception import (
    DepthCamera,
    DepthPointCloud,
    KeepOutBox,
    PinholeIntrinsics,
    RobotBodyFilter,
    TablePlane,
    mujoco_camera_pose,
    mujoco_depth_camera,
)
from lerobot_cape.perception.processor import DepthToPointCloudProcessorStep, camera_to_dict
from lerobot_cape.robot.panda_model import (
    HOME_QPOS,
    OBSTACLE_GROUP,
    ROBOT_VISUAL_GROUP,
    TABLE_GROUP,
    panda_scene_xml,
)

ARM_JOINTS = [f"robot_joint{i + 1}" for i in range(7)]
# Two obstacles beside the arm at its home pose, one touching distance of the hand's reach.
OBSTACLES = (
    Obstacle(BOX, (0.5, 0.12, 0.08), (0.03, 0.03, 0.08), 0.3),
    Obstacle(CYLINDER, (0.45, -0.15, 0.1), (0.03, 0.1), 0.0),
)


def _render_depth(model, data, camera, height, width, groups):
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    option.geomgroup[list(groups)] = 1
    option.sitegroup[:] = 0
    with mujoco.Renderer(model, height, width) as renderer:
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera=camera, scene_option=option)
        return renderer.render().copy()


@pytest.fixture(scope="module")
def panda_scene():
    xml = panda_scene_xml(
        extra_worldbody=scene_camera_xml() + "".join(obstacle_xml(i, o) for i, o in enumerate(OBSTACLES))
    )
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    data.qpos[:7] = HOME_QPOS
    mujoco.mj_forward(model, data)
    everything = _render_depth(
        model, data, SCENE_CAMERA, 240, 320, (TABLE_GROUP, OBSTACLE_GROUP, ROBOT_VISUAL_GROUP)
    )
    obstacles_only = _render_depth(model, data, SCENE_CAMERA, 240, 320, (OBSTACLE_GROUP,))
    return model, data, everything, obstacles_only


def _surface_distance(points):
    return np.min(np.stack([o.surface_distance(points.astype(np.float64)) for o in OBSTACLES]), axis=0)


def test_rendered_box_back_projects_onto_its_faces_within_a_millimetre():
    box_center, half = np.array([0.0, 0.0, 0.8]), np.array([0.12, 0.08, 0.1])
    xml = f"""<mujoco><visual><global offwidth="320" offheight="240"/></visual><worldbody>
      <camera name="cam" pos="0.35 -0.4 1.3" xyaxes="0.75 0.66 0 -0.35 0.4 0.85" fovy="55"/>
      <geom type="box" pos="{" ".join(map(str, box_center))}" size="{" ".join(map(str, half))}"
            euler="0 0 0.4"/>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    depth = _render_depth(model, data, "cam", 240, 320, (0,))
    camera = mujoco_depth_camera(model, "cam", 240, 320, max_depth=5.0)
    cloud = DepthPointCloud([camera], voxel_size=0.002, table_plane=None)
    points = cloud.frame_points("cam", depth).astype(np.float64)
    assert len(points) > 1000
    local = (points - data.geom_xpos[0]) @ data.geom_xmat[0].reshape(3, 3)
    q = np.abs(local) - half
    signed = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    assert np.abs(signed).max() < 1e-3
    # Three faces are in view from above and the side.
    assert len({tuple(np.sign(p) * (np.abs(p) > half - 1e-3)) for p in local}) >= 3


def test_robot_and_table_points_are_removed_and_obstacle_points_kept(panda_scene):
    model, data, everything, obstacles_only = panda_scene
    camera = mujoco_depth_camera(model, SCENE_CAMERA, 240, 320, max_depth=3.0)
    pose = mujoco_camera_pose(data, model.camera(SCENE_CAMERA).id)
    raw = DepthPointCloud([camera], table_plane=None).frame_points(
        camera.name, everything, world_from_camera=pose
    )
    assert np.mean(_surface_distance(raw) > 0.01) > 0.5  # the frame is mostly robot and table
    robot = RobotBodyFilter(model, ARM_JOINTS)
    filtered = DepthPointCloud([camera], robot=robot).frame_points(camera.name, everything, HOME_QPOS, pose)
    assert np.max(_surface_distance(filtered)) < 3e-3
    truth = DepthPointCloud([camera], table_plane=TablePlane()).frame_points(
        camera.name, obstacles_only, world_from_camera=pose
    )
    # What the robot hides is gone; the rest of the obstacles' voxels are kept.
    kept = np.min(np.linalg.norm(truth[:, None] - filtered[None], axis=2), axis=1) < 0.015
    assert kept.mean() > 0.9
    assert filtered[:, 2].min() > TablePlane().margin


def test_table_plane_removes_the_table_and_nothing_above_its_margin(panda_scene):
    model, data, everything, _ = panda_scene
    camera = mujoco_depth_camera(model, SCENE_CAMERA, 240, 320, max_depth=3.0)
    pose = mujoco_camera_pose(data, model.camera(SCENE_CAMERA).id)
    with_table = DepthPointCloud([camera], table_plane=None).frame_points(
        camera.name, everything, world_from_camera=pose
    )
    without = DepthPointCloud([camera], table_plane=TablePlane(margin=0.01)).frame_points(
        camera.name, everything, world_from_camera=pose
    )
    assert np.sum(np.abs(with_table[:, 2]) < 2e-3) > 500
    assert without[:, 2].min() > 0.01
    above = with_table[with_table[:, 2] > 0.012]
    assert len(without) == pytest.approx(len(above), rel=0.05)


def test_keep_out_box_removes_the_target_object():
    target = KeepOutBox(center=(0.5, 0.12, 0.08), half_size=(0.03, 0.03, 0.08), margin=0.005)
    points = np.array([[0.5, 0.12, 0.08], [0.53, 0.12, 0.1], [0.6, 0.12, 0.08]], dtype=np.float32)
    assert target.inside(points).tolist() == [True, True, False]


def test_millimetre_frames_and_metre_frames_give_the_same_points_and_invalid_pixels_are_dropped(panda_scene):
    model, data, everything, _ = panda_scene
    metres = mujoco_depth_camera(model, SCENE_CAMERA, 240, 320, max_depth=3.0)
    millimetres = DepthCamera(**{**metres.__dict__, "depth_unit": "mm"})
    pose = mujoco_camera_pose(data, model.camera(SCENE_CAMERA).id)
    depth_mm = np.round(everything * 1000).astype(np.uint16)[..., None]  # RealSense's (H, W, 1) z16
    a = DepthPointCloud([metres], table_plane=None).frame_points(
        metres.name, everything, world_from_camera=pose
    )
    b = DepthPointCloud([millimetres], table_plane=None).frame_points(
        metres.name, depth_mm, world_from_camera=pose
    )
    # Rounding to millimetres moves some points across voxel boundaries: each cloud lies within a voxel
    # diagonal of the other.
    for x, y in ((a, b), (b, a)):
        assert np.max(np.min(np.linalg.norm(x[::50, None] - y[None], axis=2), axis=1)) < 0.0175
    holes = everything.copy()
    holes[:120] = 0.0
    holes[120:, :10] = np.nan
    holes[120:, 10:20] = np.inf
    kept = DepthPointCloud([metres], table_plane=None).frame_points(
        metres.name, holes, world_from_camera=pose
    )
    assert np.all(np.isfinite(kept)) and 0 < len(kept) < len(a)


def test_bad_intrinsics_non_rigid_pose_and_wrong_depth_shape_raise_clear_errors():
    with pytest.raises(ValueError, match="intrinsics.fx: expected a finite focal length > 0"):
        PinholeIntrinsics(-500.0, 500.0, 320.0, 240.0, 640, 480)
    with pytest.raises(ValueError, match="intrinsics.cx: expected a principal point inside the image"):
        PinholeIntrinsics(500.0, 500.0, 900.0, 240.0, 640, 480)
    intrinsics = PinholeIntrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)
    sheared = np.eye(4)
    sheared[0, 1] = 0.3
    with pytest.raises(ValueError, match="world_from_camera: expected a rigid transform"):
        DepthCamera("front", intrinsics, world_from_camera=sheared)
    camera = DepthCamera("front", intrinsics, world_from_camera=np.eye(4))
    cloud = DepthPointCloud([camera], table_plane=None)
    with pytest.raises(
        ValueError, match=r"observation.images.front: expected a depth image of shape \(480, 640\)"
    ):
        cloud.frame_points("front", np.ones((240, 320), dtype=np.uint16))
    with pytest.raises(ValueError, match="depth_unit: expected one of"):
        DepthCamera("front", intrinsics, depth_unit="cm", world_from_camera=np.eye(4))


def test_robot_filter_works_on_any_mjcf_with_mesh_links():
    # A one-link robot whose link is a convex mesh (a 10 cm cube) on a hinge: nothing Panda-specific.
    vertices = " ".join(f"{x} {y} {z}" for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05))
    xml = f"""<mujoco><asset><mesh name="cube" vertex="{vertices}"/></asset><worldbody>
      <body name="base"><joint name="swing" type="hinge" axis="0 0 1"/>
        <geom type="mesh" mesh="cube" pos="0.3 0 0"/></body>
      <geom name="floor_box" type="box" pos="0 0 -1" size="1 1 0.1"/>
    </worldbody></mujoco>"""
    robot = RobotBodyFilter(mujoco.MjModel.from_xml_string(xml), margin=0.01)
    points = np.array(
        [[0.3, 0, 0], [0.355, 0, 0], [0.37, 0, 0], [0, 0.3, 0], [0, 0, -0.95]], dtype=np.float32
    )
    assert robot.outside(points, [0.0]).tolist() == [False, False, True, True, True]
    assert robot.outside(points, [np.pi / 2]).tolist() == [True, True, True, False, True]


def test_processor_step_turns_robot_depth_frames_into_an_accumulated_fixed_size_cloud(panda_scene):
    model, data, everything, _ = panda_scene
    metres = mujoco_depth_camera(model, SCENE_CAMERA, 240, 320, max_depth=3.0, name="front_depth")
    pose = mujoco_camera_pose(data, model.camera(SCENE_CAMERA).id)
    camera = DepthCamera(
        **{**metres.__dict__, "depth_unit": "mm", "world_from_camera": tuple(map(tuple, pose))}
    )
    step = DepthToPointCloudProcessorStep(cameras=[camera_to_dict(camera)], point_cloud_size=512)
    pipeline = PolicyProcessorPipeline(steps=[step])
    frame = np.round(everything * 1000).astype(np.uint16)[..., None]
    half = frame.copy()
    half[:, 160:] = 0  # the first frame sees only the left half
    first = pipeline(
        {
            "observation.images.front_depth": torch.from_numpy(half.astype(np.int32)),
            "observation.joint_positions": torch.tensor(HOME_QPOS),
        }
    )
    second = pipeline(
        {
            "observation.images.front_depth": torch.from_numpy(frame.astype(np.int32)),
            "observation.joint_positions": torch.tensor(HOME_QPOS),
        }
    )
    assert first[OBS_POINT_CLOUD].shape == (512, 3) and first[OBS_POINT_CLOUD_MASK].shape == (512,)
    assert "observation.images.front_depth" not in second
    assert 0 < first[OBS_POINT_CLOUD_MASK].sum() < second[OBS_POINT_CLOUD_MASK].sum()
    real = second[OBS_POINT_CLOUD][second[OBS_POINT_CLOUD_MASK] > 0].numpy()
    assert np.max(_surface_distance(real)) < 3e-3
    pipeline.reset()
    again = pipeline(
        {
            "observation.images.front_depth": torch.from_numpy(half.astype(np.int32)),
            "observation.joint_positions": torch.tensor(HOME_QPOS),
        }
    )
    assert torch.equal(again[OBS_POINT_CLOUD], first[OBS_POINT_CLOUD])


def test_auto_pixel_stride_keeps_the_full_resolution_cloud_at_voxel_resolution(panda_scene):
    from scipy.spatial import cKDTree

    model, data, _, _ = panda_scene
    frame = _render_depth(model, data, SCENE_CAMERA, 480, 640, (OBSTACLE_GROUP,))
    camera = mujoco_depth_camera(model, SCENE_CAMERA, 480, 640, max_depth=2.5)
    pose = mujoco_camera_pose(data, model.camera(SCENE_CAMERA).id)
    assert DepthPointCloud([camera]).pixel_strides == {SCENE_CAMERA: 1}  # every pixel unless asked
    auto = DepthPointCloud([camera], pixel_stride="auto")
    assert auto.pixel_strides == {SCENE_CAMERA: 2}  # fx 515 px: 2 pixels are 9.7 mm apart at 2.5 m
    strided = auto.frame_points(camera.name, frame, world_from_camera=pose)
    full = DepthPointCloud([camera], pixel_stride=1).frame_points(camera.name, frame, world_from_camera=pose)
    assert len(full) > 200
    # Every full-resolution voxel keeps a neighbour within a voxel diagonal (measured: 365 of 476 voxels
    # kept, every full-resolution point within 12.9 mm of one of them).
    assert np.mean(cKDTree(strided).query(full)[0] <= 0.0174) >= 0.99
    assert np.all(cKDTree(full).query(strided)[0] <= 0.0174)
    with pytest.raises(ValueError, match="pixel_stride: expected 'auto' or a positive int, got 0"):
        DepthPointCloud([camera], pixel_stride=0)
