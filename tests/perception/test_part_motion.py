"""How a camera's obstacle points move (`perception.part_motion`): parts of successive frames registered, the
velocities carried by the timed cloud and handed to the policy as `observation.point_cloud_velocity`."""

import dataclasses
import re

import numpy as np
import pytest

from lerobot_cape.envs.layouts import get_layout
from lerobot_cape.envs.moving_obstacles import MovingObstacle
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.perception import (
    PartMotion,
    TimedVoxelCloud,
    fixed_size_cloud,
    fixed_size_cloud_and_velocities,
)


def _box_surface(centre, half, seed=0):
    """Random points (about one per cm^2) on the top and two sides of a box, as a camera above and to one side
    sees it."""
    rng = np.random.default_rng(seed)
    hx, hy, hz = half
    faces = []
    for count, corner, u, v in (
        (int(4e4 * hx * hy), (-hx, -hy, hz), (2 * hx, 0, 0), (0, 2 * hy, 0)),  # top
        (int(4e4 * hx * hz), (-hx, -hy, -hz), (2 * hx, 0, 0), (0, 0, 2 * hz)),  # the side facing -y
        (int(4e4 * hy * hz), (hx, -hy, -hz), (0, 2 * hy, 0), (0, 0, 2 * hz)),  # the end facing +x
    ):
        a, b = rng.random((2, count, 1))
        faces.append(np.asarray(corner) + a * np.asarray(u) + b * np.asarray(v))
    return np.concatenate(faces) + np.asarray(centre)


def test_a_part_that_moved_gets_its_velocity_and_a_still_part_none():
    motion = PartMotion()
    still = _box_surface((0.5, 0.3, 0.1), (0.05, 0.05, 0.1), seed=0)
    mover = _box_surface((0.5, -0.2, 0.15), (0.04, 0.06, 0.15), seed=1)
    velocity = np.array([0.0, 0.2, 0.0])
    assert not motion.update(np.concatenate([still, mover]), time=0.0).any()  # the first frame: nothing known
    # The next frame samples the surfaces anew, as a camera's does: no point is the same.
    moved = _box_surface((0.5, -0.2 + 0.1 * velocity[1], 0.15), (0.04, 0.06, 0.15), seed=2)
    again = _box_surface((0.5, 0.3, 0.1), (0.05, 0.05, 0.1), seed=3)
    velocities = motion.update(np.concatenate([again, moved]), time=0.1)
    assert not velocities[: len(again)].any()
    np.testing.assert_allclose(velocities[len(again):], np.broadcast_to(velocity, (len(moved), 3)), atol=0.03)
    # A frame at the same time again tells nothing new; an earlier one is refused by name.
    assert not motion.update(np.concatenate([again, moved]), time=0.1).any()
    with pytest.raises(ValueError, match=re.escape("time: expected frames in non-decreasing time (last 0.1 s), got 0.05 s")):
        motion.update(still, time=0.05)


def test_a_still_part_seen_a_little_further_as_the_camera_moves_is_not_moving():
    motion = PartMotion()
    box = _box_surface((0.5, 0.0, 0.1), (0.06, 0.06, 0.1), seed=0)
    motion.update(box[box[:, 0] < 0.53], time=0.0)
    # A frame later the camera, 2.5 cm on (0.25 m/s), sees 2 cm more of it, sampled anew.
    later = _box_surface((0.5, 0.0, 0.1), (0.06, 0.06, 0.1), seed=1)
    assert not motion.update(later[later[:, 0] < 0.55], time=0.1).any()


@pytest.mark.parametrize("field, value, expected", [
    ("link_distance", 0.0, "link_distance: expected a finite number > 0, got 0.0"),
    ("min_speed", 2.0, "min_speed: expected m/s in [0, max_speed 1.0), got 2.0"),
    ("min_improvement", 0.5, "min_improvement: expected a ratio >= 1, got 0.5"),
    ("trim", 1.5, "trim: expected a fraction in (0, 1], got 1.5"),
    ("min_points", 0, "min_points: expected a positive int, got 0"),
])
def test_bad_estimator_settings_are_refused_by_name(field, value, expected):
    with pytest.raises(ValueError, match=re.escape(expected)):
        PartMotion(**{field: value})


def test_the_timed_cloud_keeps_velocities_of_what_the_latest_frame_saw_only():
    cloud = TimedVoxelCloud(0.01, max_age=1.0)
    a, b = np.array([[0.105, 0.105, 0.105]]), np.array([[0.505, 0.505, 0.505]])
    keys = lambda p: np.floor(p / 0.01).astype(np.int64) @ np.array([1, 1 << 20, 1 << 40])  # noqa: E731
    cloud.add(np.concatenate([a, b]), keys(np.concatenate([a, b])), time=0.0,
              velocities=np.array([[0.0, 0.2, 0.0], [0.0, 0.0, 0.0]]))
    order = np.argsort(keys(np.concatenate([a, b])))
    np.testing.assert_allclose(cloud.velocities, np.array([[0.0, 0.2, 0.0], [0.0, 0.0, 0.0]])[order])
    cloud.add(b, keys(b), time=0.1)  # a is still kept, but no frame shows it moving now
    assert len(cloud) == 2 and not cloud.velocities.any()
    with pytest.raises(ValueError, match="velocities: expected with the points' voxel keys"):
        cloud.add(a, time=0.2, velocities=np.zeros((1, 3)))
    with pytest.raises(ValueError, match=re.escape("velocities: expected finite values of shape (1, 3) (one per point), "
                                                   "got shape (1, 3) with NaN or inf")):
        cloud.add(a, keys(a), time=0.2, velocities=np.full((1, 3), np.nan))


def test_the_cloud_with_velocities_has_the_same_rows_as_without():
    points = np.random.default_rng(0).random((300, 3)).astype(np.float32)
    velocities = np.zeros_like(points)
    velocities[::7] = 0.1
    cloud, mask = fixed_size_cloud(points, 128, np.random.default_rng(5))
    again, mask_again, rows = fixed_size_cloud_and_velocities(points, velocities, 128, np.random.default_rng(5))
    np.testing.assert_array_equal(cloud, again)
    np.testing.assert_array_equal(mask, mask_again)
    moving = np.isin(cloud.view([("", cloud.dtype)] * 3), points[::7].view([("", points.dtype)] * 3)).ravel()
    assert np.all(rows[moving] == np.float32(0.1)) and not rows[~moving].any()


def _crossing_env(monkeypatch, layout, **kwargs):
    from lerobot_cape.envs import panda_clutter_env

    monkeypatch.setattr(panda_clutter_env, "get_layout", lambda scene, index, split=None: layout)
    return PandaClutterEnv("crossing", "wrist", point_cloud_size=4096, **kwargs)


def test_the_wrist_camera_shows_an_obstacle_sliding_past_the_held_arm_moving_and_the_clutter_still(monkeypatch):
    layout = get_layout("crossing", 0)
    tcp = np.asarray(layout.initial_poses[0].tcp_pose[:3])
    # Hand-made: a post sliding across below the camera, clear of the hand.
    post = MovingObstacle("box", (0.04, 0.04, 0.06), 0.0, (tcp[0] + 0.15, tcp[1] - 0.2, 0.06),
                          (tcp[0] + 0.15, tcp[1] + 0.2, 0.06), 0.2, phase=0.0, repeat=True)
    env = _crossing_env(monkeypatch, dataclasses.replace(layout, moving=(post,)), point_cloud_velocity=True)
    assert "point_cloud_velocity" in env.observation_space.spaces
    observation, _ = env.reset(seed=0)
    hold = np.asarray(layout.initial_poses[0].tcp_pose)
    seen_moving = 0
    for _ in range(8):
        observation, *_ = env.step(hold)
        points, velocities = observation["point_cloud"], observation["point_cloud_velocity"]
        real = observation["point_cloud_mask"] > 0.5
        on_post = post.at(env.data.time).surface_distance(points) < 0.015
        moving = np.linalg.norm(velocities, axis=1) > 0
        assert not (moving & ~real).any()
        assert not (moving & ~on_post).sum() > 0.05 * max(1, (real & ~on_post).sum())  # the clutter is still
        if (on_post & real).any() and moving[on_post].mean() > 0.5:
            seen_moving += 1
            np.testing.assert_allclose(np.median(velocities[on_post & moving], axis=0), [0.0, 0.2, 0.0], atol=0.05)
    assert seen_moving >= 3
    env.close()


def test_point_cloud_velocity_needs_the_wrist_regime_with_a_time_window():
    with pytest.raises(ValueError, match=re.escape("point_cloud_velocity: expected the wrist regime with a voxel_max_age")):
        PandaClutterEnv("crossing", "full", point_cloud_velocity=True)
    with pytest.raises(ValueError, match="got regime 'wrist', voxel_max_age None"):
        PandaClutterEnv("medium", "wrist", point_cloud_velocity=True)
    without, _ = PandaClutterEnv("crossing", "wrist", point_cloud_size=64).reset(seed=0)
    assert "point_cloud_velocity" not in without


def test_the_depth_processor_step_hands_the_policy_the_velocities_of_what_moves_in_its_frames():
    import torch

    from lerobot_cape.constants import OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_POINT_CLOUD_VELOCITY
    from lerobot_cape.perception import DepthCamera, PinholeIntrinsics
    from lerobot_cape.perception.processor import DepthToPointCloudProcessorStep, camera_to_dict

    camera = DepthCamera("cam", PinholeIntrinsics(80.0, 80.0, 31.5, 23.5, 64, 48), depth_unit="mm",
                         world_from_camera=tuple(map(tuple, np.eye(4))))

    def frame(shift):
        """A still block on the left, and a block 1 m away whose face is a ridge, `shift` pixels to the right."""
        depth = np.zeros((48, 64, 1), np.uint16)
        depth[10:40, 2:14] = 900
        columns = np.arange(20, 36) + shift
        depth[14:34, columns] = (1000 + 20 * np.abs(np.arange(16) - 7.5))[None, :, None].astype(np.uint16)
        return torch.from_numpy(depth)

    step = DepthToPointCloudProcessorStep(cameras=[camera_to_dict(camera)], robot_mjcf=None, table_normal=None,
                                          point_cloud_size=4096, frame_period_s=0.1, voxel_max_age_s=1.0,
                                          point_motion=True)
    assert OBS_POINT_CLOUD_VELOCITY in step.transform_features({}).get(next(iter(step.transform_features({}))), {})
    for k in range(4):  # 2 px a frame at 80 px per metre-of-depth: 2.5 cm, 0.25 m/s along +x
        out = step.observation({"observation.images.cam": frame(2 * k)})
    points, mask = out[OBS_POINT_CLOUD].numpy(), out[OBS_POINT_CLOUD_MASK].numpy() > 0.5
    velocities = out[OBS_POINT_CLOUD_VELOCITY].numpy()
    block = mask & (points[:, 2] > 0.95)
    still = mask & (points[:, 2] < 0.95)
    assert not velocities[still].any() and not velocities[~mask].any()
    latest = block & (np.linalg.norm(velocities, axis=1) > 0)
    # The block's points of the latest frame (20 x 16 pixels, one voxel each) move; its trail, still in the
    # window but seen by no frame now, does not.
    assert 0.8 * 20 * 16 <= latest.sum() <= 20 * 16 < block.sum()
    # Along +x, slower than it is: a translation registered from the nearest points converges slowly along
    # the ridge's faces (on the wrist camera's frames 0.074 m/s off on average, at 0.2 m/s; part_motion.py).
    velocity = np.median(velocities[latest], axis=0)
    assert 0.1 < velocity[0] <= 0.26 and velocity[0] / np.linalg.norm(velocity) > 0.8
    with pytest.raises(ValueError, match="point_motion: expected with max_age"):
        DepthToPointCloudProcessorStep(cameras=[camera_to_dict(camera)], robot_mjcf=None, point_motion=True)
