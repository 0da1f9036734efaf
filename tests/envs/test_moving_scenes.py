"""Moving-obstacle scenes: motion as data, kinematic bodies in MuJoCo, clouds that follow them, valid shipped
layouts, refused bad input, the time-windowed voxel cloud and the oracle."""

import dataclasses
import json

import numpy as np
import pytest

import lerobot_cape.envs.panda_clutter_env as panda_clutter_env
from lerobot_cape.envs.contacts import ContactMonitor
from lerobot_cape.envs.layout_generation import (
    GOAL_KEEP_OUT,
    MIN_ROBOT_CLEARANCE,
    START_KEEP_OUT,
    TARGET_KEEP_OUT,
)
from lerobot_cape.envs.layouts import PLANNING_MARGIN, get_layout, layout_file, load_layouts
from lerobot_cape.envs.mjcf import build_model, obstacles_model
from lerobot_cape.envs.moving_obstacles import (
    MOVING_SCENES,
    MOVING_VOXEL_MAX_AGE,
    MovingObstacle,
    check_moving_layout,
)
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.envs.scenes import LAYOUT_SPLITS, MOVING_SCENE_NAMES, N_LAYOUTS, Layout, parse_task
from lerobot_cape.perception import TimedVoxelCloud, VoxelCloud
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.workspace import MAX_TCP_HEIGHT

SPLITS = sorted(LAYOUT_SPLITS)


def _lane(repeat=True, **changes) -> MovingObstacle:
    m = MovingObstacle("box", (0.03, 0.02, 0.05), 0.0, (0.4, -0.2, 0.05), (0.4, 0.2, 0.05), 0.2,
                       phase=0.5 if repeat else 0.0, delay=0.0 if repeat else 0.8, repeat=repeat)
    return dataclasses.replace(m, **changes)


def test_motion_is_a_pure_function_of_time_back_and_forth_or_once_after_a_delay():
    m = _lane()
    assert m.period == pytest.approx(4.0)  # 2 x 0.4 m at 0.2 m/s
    assert np.allclose(m.position(0.0), [0.4, -0.1, 0.05])  # 0.5 s in: 0.1 m along
    assert np.allclose(m.position(1.5), [0.4, 0.2, 0.05])  # at the far end
    assert np.allclose(m.position(2.5), [0.4, 0.0, 0.05])  # on the way back
    times = np.linspace(0.0, 20.0, 401)
    assert np.allclose(m.position(times), m.position(times + m.period))
    assert np.allclose(m.position(times)[7], m.position(float(times[7])))
    speeds = np.linalg.norm(np.diff(m.position(times), axis=0), axis=1) / np.diff(times)
    assert speeds.max() <= 0.2 + 1e-9
    late = _lane(repeat=False)
    assert np.allclose(late.position([0.0, 0.8]), [late.path_start] * 2)  # at rest until the delay
    assert np.allclose(late.position(0.8 + 1.0), [0.4, 0.0, 0.05])
    assert np.allclose(late.position([late.period, 100.0]), [late.path_end] * 2)  # then at rest at the end
    swept = m.swept()
    assert np.all(swept.distance(m.position(times)) == 0.0)  # the swept box holds every position


def test_a_moving_layout_round_trips_through_json_and_static_layouts_keep_their_json():
    layout = get_layout("crossing", 0)
    assert layout.moving and Layout.from_json(json.loads(layout.dumps())) == layout
    assert "moving" in layout.to_json()
    assert "moving" not in get_layout("medium", 0).to_json()
    assert parse_task("late_wrist") == ("late", "wrist")
    assert layout.describe().count("\n  moving ") == len(layout.moving)


@pytest.mark.parametrize("split", SPLITS)
@pytest.mark.parametrize("scene", MOVING_SCENE_NAMES)
def test_shipped_moving_layouts_are_valid_over_every_place_their_obstacles_ever_are(scene, split):
    spec = MOVING_SCENES[scene]
    layouts = load_layouts(scene, split)  # the loader runs check_moving_layout on each
    assert len(layouts) == N_LAYOUTS
    header = {k: v for k, v in json.loads(layout_file(scene, split).read_text()).items()
              if k not in ("layouts", "generated_with")}
    assert header == {"format": 1, "scene": scene, "split": split}
    for layout in layouts:
        counts = sorted(("medium" if max(m.size[:-1]) >= 0.05 else "small") for m in layout.moving)
        assert counts == sorted(c.name for c, n in spec.counts for _ in range(n))
        assert len(layout.obstacles) == 17  # Env3's clutter: 2 medium + 15 small
        goal = np.asarray(layout.goal_pose[:3])
        starts = np.array([p.tcp_pose[:3] for p in layout.initial_poses])
        swept = [m.swept() for m in layout.moving]
        for m, box in zip(layout.moving, swept, strict=True):
            assert spec.speed_range[0] <= m.speed <= spec.speed_range[1] and m.repeat == spec.repeat
            # Too tall to pass over: at the TCP's 0.3 m ceiling at most the planning margin is left over the
            # top, and the fingertips reach below the TCP.
            assert spec.height_range[0] - 1e-9 <= 2 * m.size[-1] <= spec.height_range[1] + 1e-9
            assert MAX_TCP_HEIGHT - 2 * m.size[-1] <= PLANNING_MARGIN + 1e-9
            assert box.distance(goal[None])[0] >= GOAL_KEEP_OUT
            assert box.distance(starts).min() >= START_KEEP_OUT
            target = np.array([[*layout.target_position[:2], box.position[2]]])
            assert box.distance(target)[0] >= TARGET_KEEP_OUT
        # No obstacle, at any time, within MIN_ROBOT_CLEARANCE of the robot parked at a start or the goal.
        model = obstacles_model(tuple(swept))
        checker, monitor = PandaKinematics(model), ContactMonitor(model)
        for q in [p.qpos for p in layout.initial_poses] + [layout.goal_qpos]:
            checker.fk(np.asarray(q))
            assert monitor.clearance(checker.data) >= MIN_ROBOT_CLEARANCE


def test_a_hand_written_layout_with_a_speed_outside_the_range_or_a_path_through_a_start_is_refused():
    layout = get_layout("crossing", 0)
    fast = dataclasses.replace(layout, moving=(dataclasses.replace(layout.moving[0], speed=0.5),) + layout.moving[1:])
    with pytest.raises(ValueError, match=r"moving\[0\]\.speed: expected a speed in \[0\.1, 0\.3\] m/s \(scene "
                                         r"crossing\), got 0\.5"):
        check_moving_layout(fast)
    with pytest.raises(ValueError, match=r"moving\[0\]\.speed"):
        check_moving_layout(Layout.from_json(json.loads(fast.dumps())))
    short = dataclasses.replace(layout, moving=(dataclasses.replace(
        layout.moving[0], size=layout.moving[0].size[:-1] + (0.1,),
        path_start=layout.moving[0].path_start[:2] + (0.1,), path_end=layout.moving[0].path_end[:2] + (0.1,)),
    ) + layout.moving[1:])
    with pytest.raises(ValueError, match=r"moving\[0\]\.size: expected a full height in \[0\.28, 0\.36\] m \(scene "
                                         r"crossing\), got 0\.200"):
        check_moving_layout(short)
    start = np.asarray(layout.initial_poses[2].tcp_pose[:3])
    m = layout.moving[1]
    through = dataclasses.replace(m, path_start=(start[0] - 0.1, start[1], m.size[-1]),
                                  path_end=(start[0] + 0.1, start[1], m.size[-1]))
    crossing_start = dataclasses.replace(layout, moving=(layout.moving[0], through) + layout.moving[2:])
    with pytest.raises(ValueError, match=r"moving\[1\]\.path_start/path_end: expected a path at least 0\.05 m "
                                         r"from every initial TCP, got 0\.000 m from initial pose [0-4]"):
        check_moving_layout(crossing_start)


def _crossing_env(monkeypatch, layout: Layout, regime: str = "full", **kwargs) -> PandaClutterEnv:
    """The env playing `layout` (a hand-made variant of a shipped one) in place of the shipped file."""
    monkeypatch.setattr(panda_clutter_env, "get_layout", lambda scene, index, split=None: layout)
    return PandaClutterEnv(layout.scene, regime, **kwargs)


def test_moving_obstacles_are_mocap_bodies_at_their_position_of_the_simulated_time_and_the_cloud_follows():
    env = PandaClutterEnv("crossing", "full", point_cloud_size=1024)
    observation, _ = env.reset(seed=0)
    layout = env.layout
    n_static = len(layout.obstacles)
    geoms = [env.model.geom(f"obstacle_{n_static + j}").id for j in range(len(layout.moving))]
    assert all(env.model.body_mocapid[env.model.geom_bodyid[g]] >= 0 for g in geoms)  # kinematic
    first = observation["point_cloud"].copy()
    hold = np.asarray(layout.initial_poses[0].tcp_pose)
    for _ in range(5):
        observation, *_ = env.step(hold)
    assert env.data.time == pytest.approx(0.5)
    for j, g in enumerate(geoms):
        assert np.allclose(env.data.geom_xpos[g], layout.moving[j].position(env.data.time), atol=1e-9)
    # Every point of the full cloud lies on an obstacle where it is now.
    now = [*layout.obstacles, *(m.at(env.data.time) for m in layout.moving)]
    distance = np.min([o.surface_distance(observation["point_cloud"]) for o in now], axis=0)
    assert distance.max() < 1e-5
    moved = np.linalg.norm(observation["point_cloud"] - first, axis=1) > 1e-6
    assert 0 < moved.sum() < len(first)  # the moving obstacles' points, and only those, moved
    env.close()


def test_a_moving_obstacle_that_slides_into_the_held_arm_is_a_collision(monkeypatch):
    layout = get_layout("crossing", 0)
    tcp = np.asarray(layout.initial_poses[0].tcp_pose[:3])
    # Hand-made: a post taller than the TCP sliding onto it, which the shipped layouts never have.
    half_height = tcp[2]
    into = MovingObstacle("cylinder", (0.04, half_height), 0.0, (tcp[0], tcp[1] - 0.3, half_height),
                          (tcp[0], tcp[1], half_height), 0.2, phase=0.0, repeat=False)
    env = _crossing_env(monkeypatch, dataclasses.replace(layout, moving=(into,)))
    env.reset(seed=0)
    hold = np.asarray(layout.initial_poses[0].tcp_pose)
    for _ in range(40):
        _, _, terminated, _, info = env.step(hold)
        if terminated:
            break
    assert info["outcome"] == "collision"
    # The record says which obstacle: the moving one, numbered after the static clutter.
    assert info["collision_obstacles"] == [len(layout.obstacles)] and info["moving_collision"]
    # The arm held still (the obstacle is kinematic and pushed it, not the reverse): the obstacle is on its line.
    geom = env.model.geom(f"obstacle_{len(layout.obstacles)}").id
    assert np.allclose(env.data.geom_xpos[geom], into.position(env.data.time), atol=1e-9)
    env.close()


def test_timed_voxel_cloud_forgets_what_no_frame_saw_again_within_its_window():
    cloud = TimedVoxelCloud(0.01, max_age=1.0)
    a, b = np.array([[0.1, 0.1, 0.1]]), np.array([[0.5, 0.5, 0.5]])
    cloud.add(np.vstack([a, b]), time=0.0)
    cloud.add(a, time=0.6)
    assert len(cloud) == 2
    cloud.add(a, time=1.2)  # b last seen at 0.0: gone
    assert np.allclose(cloud.points, a + 0.0, atol=0.01) and len(cloud) == 1
    with pytest.raises(ValueError, match="time: expected frames in non-decreasing time"):
        cloud.add(a, time=1.0)
    with pytest.raises(ValueError, match="max_age: expected a number of seconds > 0, got 0"):
        TimedVoxelCloud(0.01, 0)
    forever = VoxelCloud(0.01)
    forever.add(np.vstack([a, b]), time=0.0)
    forever.add(a, time=100.0)
    assert len(forever) == 2


def test_the_wrist_cloud_of_a_moving_scene_keeps_no_stale_points_but_a_long_window_does():
    seed, window = 36, 0.3  # an episode whose wrist camera sees a moving obstacle go by while the arm holds

    def stale_points(max_age):
        env = PandaClutterEnv("crossing", "wrist", wrist_segmentation="render", voxel_max_age=max_age)
        observation, _ = env.reset(seed=seed)
        layout, hold = env.layout, np.asarray(env.layout.initial_poses[seed % 5].tcp_pose)
        worst = 0.0
        for _ in range(40):
            observation, *_ = env.step(hold)
            points = observation["point_cloud"][observation["point_cloud_mask"] > 0]
            now = [*layout.obstacles, *(m.at(env.data.time) for m in layout.moving)]
            gaps = np.min([o.distance(points) for o in now], axis=0)
            worst = max(worst, float(gaps.max()))
        env.close()
        return worst

    assert PandaClutterEnv("crossing", "wrist").voxel_max_age == MOVING_VOXEL_MAX_AGE
    assert PandaClutterEnv("medium", "wrist").voxel_max_age is None
    speed = max(m.speed for m in get_layout("crossing", seed // 5).moving)
    # A trail of at most speed x window behind a moving obstacle (plus a voxel's diagonal).
    assert stale_points(window) <= speed * window + 0.02
    assert stale_points(1000.0) > speed * window + 0.02


def _play(policy, env, seed):
    import torch

    from lerobot_cape.constants import ENV_GOAL, ENV_JOINTS, ENV_POINT_CLOUD, ENV_POINT_CLOUD_MASK, ENV_STATE

    observation, info = env.reset(seed=seed)
    policy.reset()
    policy.set_scene(env.layout, info["initial_pose"])
    keys = {"observation.state": ENV_STATE, "observation.goal": ENV_GOAL, "observation.point_cloud": ENV_POINT_CLOUD,
            "observation.point_cloud_mask": ENV_POINT_CLOUD_MASK, "observation.joint_positions": ENV_JOINTS}
    for _ in range(200):
        batch = {k: torch.as_tensor(observation[v])[None] for k, v in keys.items()}
        action = policy.select_action(batch)[0].numpy()
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info["outcome"]
    return info["outcome"]


def test_the_oracle_planner_reaches_the_goal_through_the_moving_obstacles():
    from lerobot_cape.evaluation.classical import ORACLE, load_classical_policy

    policy, _, _ = load_classical_policy({"planner": ORACLE})
    env = PandaClutterEnv("crossing", "full")
    assert _play(policy, env, seed=0) == "success"
    env.close()


def test_shipped_layouts_equal_what_the_moving_generator_regenerates(assert_same_layout):
    from lerobot_cape.envs.moving_layouts import generate_moving_layout

    for scene, index in (("crossing", 11), ("late", 8)):  # two of the quickest to draw
        assert_same_layout(generate_moving_layout(scene, index, "eval"), get_layout(scene, index, "eval"))


def test_build_model_places_moving_obstacles_at_their_start_for_the_planners():
    layout = get_layout("late", 0)
    model = build_model(layout)
    geom = model.geom(f"obstacle_{len(layout.obstacles)}").id
    kinematics = PandaKinematics(model)
    kinematics.fk(np.asarray(layout.goal_qpos))
    assert np.allclose(kinematics.data.geom_xpos[geom], layout.moving[0].path_start, atol=1e-6)


def test_the_depth_processor_step_drops_voxels_no_frame_saw_within_its_window():
    import torch

    from lerobot_cape.constants import OBS_POINT_CLOUD_MASK
    from lerobot_cape.perception import DepthCamera, PinholeIntrinsics
    from lerobot_cape.perception.processor import DepthToPointCloudProcessorStep, camera_to_dict

    camera = DepthCamera("cam", PinholeIntrinsics(40.0, 40.0, 15.5, 11.5, 32, 24), depth_unit="mm",
                         world_from_camera=tuple(map(tuple, np.eye(4))))
    left, right = np.zeros((24, 32, 1), np.uint16), np.zeros((24, 32, 1), np.uint16)
    left[:, :16], right[:, 16:] = 1000, 1000  # a wall 1 m away, seen on one side of the image, then the other

    def points_after(**window):
        step = DepthToPointCloudProcessorStep(cameras=[camera_to_dict(camera)], robot_mjcf=None, table_normal=None,
                                              point_cloud_size=2048, frame_period_s=0.1, **window)
        for frame in (left, right, right):
            out = step.observation({"observation.images.cam": torch.from_numpy(frame)})
        return int(out[OBS_POINT_CLOUD_MASK].sum())

    kept, windowed = points_after(), points_after(voxel_max_age_s=0.15)
    assert windowed > 0 and kept > windowed  # the left half, last seen 0.2 s before, is gone


def test_the_difficulty_check_tells_geometry_from_timing_with_the_swept_volumes_replay():
    from lerobot_cape.envs.moving_layouts import check_episodes

    # Crossing eval episodes 0, 2 and 3: a collision, a plan clear of every place the movers ever are, and
    # a plan through a lane that the obstacle happens not to be on when the arm passes.
    rows = check_episodes("crossing", "eval", range(4), swept=True)
    assert [(r["naive"], r["naive_swept"]) for r in rows if r["episode"] != 1] == [
        ("collision", "collision"), ("success", "success"), ("success", "collision")]
    # A collision in the moving scene is a contact with a place a mover ever is (or the clutter), so the
    # replay against the standing swept volumes collides too.
    assert all(r["naive_swept"] == "collision" for r in rows if r["naive"] == "collision")
    assert all(r["oracle"] == "success" for r in rows)
