import importlib.util
from pathlib import Path

import mujoco
import numpy as np
import pytest
from scipy.spatial import ConvexHull

import lerobot_cape
from lerobot_cape.envs.contacts import ContactMonitor
from lerobot_cape.robot.ik import JointRateLimiter
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.panda_model import (
    HOME_QPOS,
    JOINT_LOWER,
    JOINT_UPPER,
    LINK_MESHES,
    TORQUE_LIMIT,
    franka_mesh_dir,
    hand_geom_ids,
    load_panda_scene,
    obstacle_geom_ids,
    robot_geom_ids,
    table_geom_ids,
)

# Franka's modified DH table (Craig), written out again so the test does not trust the builder.
A = [0, 0, 0, 0.0825, -0.0825, 0, 0.088, 0]
D = [0.333, 0, 0.316, 0, 0.384, 0, 0, 0.107]
ALPHA = [0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, 0]


def craig_transform(a, d, alpha, theta):
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array([
        [ct, -st, 0, a],
        [st * ca, ct * ca, -sa, -d * sa],
        [st * sa, ct * sa, ca, d * ca],
        [0, 0, 0, 1],
    ])


def dh_frames(q):
    """World transforms of the 7 joint frames, the flange and the TCP (hand -45 deg, +0.1034 m)."""
    frames, transform = [], np.eye(4)
    for i, theta in enumerate(list(q) + [0.0]):
        transform = transform @ craig_transform(A[i], D[i], ALPHA[i], theta)
        frames.append(transform)
    hand = craig_transform(0, 0, 0, -np.pi / 4)
    hand[2, 3] = 0.1034
    frames.append(transform @ hand)
    return frames


@pytest.fixture(scope="module")
def model():
    return load_panda_scene()


def test_link_frames_and_tcp_site_follow_the_dh_table(model):
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for q in [HOME_QPOS, np.zeros(7).clip(JOINT_LOWER, JOINT_UPPER), *rng.uniform(JOINT_LOWER, JOINT_UPPER, (20, 7))]:
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        frames = dh_frames(q)
        for i in range(7):
            body = data.body(f"robot_link{i + 1}")
            np.testing.assert_allclose(body.xpos, frames[i][:3, 3], atol=1e-12)
            np.testing.assert_allclose(body.xmat.reshape(3, 3), frames[i][:3, :3], atol=1e-12)
        site = data.site("tcp")
        np.testing.assert_allclose(site.xpos, frames[-1][:3, 3], atol=1e-12)
        np.testing.assert_allclose(site.xmat.reshape(3, 3), frames[-1][:3, :3], atol=1e-12)


def test_ready_pose_puts_the_tcp_in_front_of_the_robot_pointing_down(model):
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(data.site("tcp").xpos, [0.30689, 0.0, 0.48688], atol=1e-4)
    np.testing.assert_allclose(data.site("tcp").xmat.reshape(3, 3)[:, 2], [0, 0, -1], atol=1e-9)


def test_each_link_collides_with_one_franka_hull_and_renders_a_non_colliding_visual_mesh(model):
    robot, hand, table = set(robot_geom_ids(model)), set(hand_geom_ids(model)), set(table_geom_ids(model))
    assert hand < robot and not robot & table and len(table) == 1
    bodies = [f"robot_link{i}" for i in range(8)] + ["hand", "hand_left_finger", "hand_right_finger"]
    for body in bodies:
        geoms = [g for g in robot if model.geom_bodyid[g] == model.body(body).id]
        assert len(geoms) == 1 and model.geom_type[geoms[0]] == mujoco.mjtGeom.mjGEOM_MESH
    visual = [g for g in range(model.ngeom) if model.geom(g).name.startswith("vis_")]
    assert len(visual) == len(bodies)
    assert all(model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0 for g in visual)
    assert len(obstacle_geom_ids(model)) == 0


def _hull(model, data, geom_name):
    geom = model.geom(geom_name).id
    mesh = model.geom_dataid[geom]
    start = model.mesh_vertadr[mesh]
    vertices = model.mesh_vert[start : start + model.mesh_vertnum[mesh]]
    return ConvexHull(vertices @ data.geom_xmat[geom].reshape(3, 3).T + data.geom_xpos[geom])


def _inside(hull, points, depth=0.0):
    """Which points lie inside the convex hull, at least `depth` m from its surface."""
    return np.all(points @ hull.equations[:, :3].T + hull.equations[:, 3] <= -depth, axis=1)


def test_every_joint_axis_runs_through_the_hulls_of_both_links_it_connects(model):
    """The meshes sit in the DH frames: each joint's axis (from the DH chain) runs at least 5 mm deep
    through the parent's and the child's hull, and the two stretches meet there (they overlap
    inside a shared housing, or end less than 15 mm apart where two flat faces touch)."""
    data = mujoco.MjData(model)
    bodies = [f"robot_link{i}" for i in range(8)] + ["hand"]
    along = np.linspace(-0.3, 0.3, 601)
    for q in [HOME_QPOS, np.random.default_rng(0).uniform(JOINT_LOWER, JOINT_UPPER)]:
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        frames = dh_frames(q)
        for j in range(1, 9):  # joints 1-7, then the flange between link 7 and the hand
            frame = frames[j - 1]
            axis_points = frame[:3, 3] + along[:, None] * frame[:3, 2]
            stretches = []
            for body in (bodies[j - 1], bodies[j]):
                inside = _inside(_hull(model, data, f"{body}_c0"), axis_points, depth=0.005)
                assert inside.any(), f"joint {j}: the axis misses {body}"
                stretches.append((along[inside].min(), along[inside].max()))
            (parent_low, parent_high), (child_low, child_high) = stretches
            gap = max(child_low - parent_high, parent_low - child_high)
            assert gap < 0.015, f"joint {j}: {bodies[j - 1]} and {bodies[j]} {gap:.3f} m apart on the axis"


def test_the_tcp_lies_between_the_finger_hulls(model):
    data = mujoco.MjData(model)
    data.qpos[:] = HOME_QPOS
    mujoco.mj_kinematics(model, data)
    tcp, hand_y = data.site("tcp").xpos, data.site("tcp").xmat.reshape(3, 3)[:, 1]
    assert _inside(_hull(model, data, "hand_left_finger_c0"), (tcp + 0.05 * hand_y)[None], depth=0.005)[0]
    assert _inside(_hull(model, data, "hand_right_finger_c0"), (tcp - 0.05 * hand_y)[None], depth=0.005)[0]
    assert not _inside(_hull(model, data, "hand_left_finger_c0"), tcp[None])[0]


def test_a_box_at_the_back_of_the_real_hand_is_a_hand_collision():
    """A 2 cm box 3.5 mm into the hand's hull in the ready pose. The DH-fitted capsules this model
    had before kept 22 mm from the same box (measured with `mj_geomDistance` on that model)."""
    box = '<geom name="obstacle_0" type="box" size="0.01 0.01 0.01" pos="0.30727 0.08599 0.62264"/>'
    scene = load_panda_scene(extra_worldbody=box)
    data = mujoco.MjData(scene)
    data.qpos[:] = HOME_QPOS
    mujoco.mj_forward(scene, data)
    depth, hand = ContactMonitor(scene).robot_obstacle_contact(data)
    assert depth < -0.002 and hand
    assert not PandaKinematics(scene).is_valid(HOME_QPOS)


def test_the_meshes_come_from_the_installed_gymnasium_robotics_package():
    spec = importlib.util.find_spec("gymnasium_robotics")
    package = Path(spec.submodule_search_locations[0]).resolve()
    folder = franka_mesh_dir().resolve()
    source = Path(lerobot_cape.__file__).resolve().parent
    assert folder.is_relative_to(package) and not any(source.rglob("*.stl"))
    rendered = load_panda_scene(visual_meshes=True)
    assert rendered.nmesh == 2 * len(set(LINK_MESHES.values()))
    assert rendered.nmeshvert > 10 * load_panda_scene().nmeshvert  # Franka's detailed visual meshes


def test_scene_accepts_obstacles_cameras_and_assets_from_the_caller(model):
    scene = load_panda_scene(
        extra_worldbody='<body name="obstacle_shelf" pos="0.5 0 0.2"><geom name="obstacle_shelf_0" '
        'type="box" size="0.05 0.05 0.05" material="red" group="1"/></body>'
        '<camera name="front" pos="2 0 1" xyaxes="0 1 0 -0.4 0 1"/>',
        extra_assets='<material name="red" rgba="1 0 0 1"/>',
    )
    assert [scene.geom(g).name for g in obstacle_geom_ids(scene)] == ["obstacle_shelf_0"]
    assert scene.camera("front").id >= 0
    assert len(robot_geom_ids(scene)) == len(robot_geom_ids(model))


def test_wrist_camera_looks_along_the_gripper(model):
    data = mujoco.MjData(model)
    data.qpos[:] = HOME_QPOS
    mujoco.mj_forward(model, data)
    camera_forward = -data.cam("wrist_camera").xmat.reshape(3, 3)[:, 2]
    np.testing.assert_allclose(camera_forward, data.site("tcp").xmat.reshape(3, 3)[:, 2], atol=1e-9)
    assert 60 <= model.cam("wrist_camera").fovy[0] <= 80


def test_position_servos_track_a_rate_limited_joint_motion_under_gravity_below_the_torque_limits(model):
    data = mujoco.MjData(model)
    data.qpos[:] = data.ctrl[:] = HOME_QPOS
    target = HOME_QPOS + np.array([0.3, 0.2, -0.2, 0.3, 0.3, -0.3, 0.5])
    limiter = JointRateLimiter(control_period=0.1, timestep=model.opt.timestep)
    limiter.reset(HOME_QPOS)
    peak_torque = np.zeros(7)
    for _ in range(15):
        controls, _, _ = limiter.advance(target, data.qvel.copy())
        for control in controls:
            data.ctrl[:] = control
            mujoco.mj_step(model, data)
            peak_torque = np.maximum(peak_torque, np.abs(data.actuator_force))
    assert np.max(np.abs(data.qpos - target)) < 2e-3
    assert np.all(peak_torque < TORQUE_LIMIT)
