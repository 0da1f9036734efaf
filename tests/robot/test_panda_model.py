import mujoco
import numpy as np
import pytest

from lerobot_cape.robot.panda_model import (
    HOME_QPOS,
    JOINT_LOWER,
    JOINT_UPPER,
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


def test_each_link_has_several_collision_primitives_and_helpers_partition_them(model):
    robot, hand, table = set(robot_geom_ids(model)), set(hand_geom_ids(model)), set(table_geom_ids(model))
    assert hand < robot and not robot & table and len(table) == 1
    for i in range(1, 8):
        body = model.body(f"robot_link{i}").id
        assert sum(model.geom_bodyid[g] == body for g in robot) >= 2
    assert all(model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0
               for g in range(model.ngeom) if model.geom(g).name.startswith("vis_"))
    assert len(obstacle_geom_ids(model)) == 0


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


def test_position_servos_hold_and_track_joint_targets_under_gravity(model):
    data = mujoco.MjData(model)
    data.qpos[:] = HOME_QPOS
    target = HOME_QPOS + np.array([0.3, 0.2, -0.2, 0.3, 0.3, -0.3, 0.5])
    data.ctrl[:] = target
    for _ in range(int(1.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert np.max(np.abs(data.qpos - target)) < 2e-3
