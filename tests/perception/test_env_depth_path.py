"""The env's wrist regime through `lerobot_cape.perception` against the render-segmented path, and "
"its config."""

from dataclasses import dataclass

import draccus
import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig
from scipy.spatial import cKDTree

from lerobot_cape.envs.configs import PandaClutterEnvConfig
from lerobot_cape.envs.mjcf import SCENE_CAMERA
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.perception import RobotBodyFilter
from lerobot_cape.perception.filters import _hull_planes
from lerobot_cape.robot.panda_model import load_panda_scene

# Two 1 cm voxels' points lie within a voxel diagonal of each other.
VOXEL_DIAGONAL = 0.0174


def _play(env: PandaClutterEnv, seed: int, steps: int) -> np.ndarray:
    """Straight towards the goal, 3 cm per step (the same actions whatever the cloud); the "
    "accumulated cloud."""
    observation, _ = env.reset(seed=seed)
    for _ in range(steps):
        current, goal = observation["agent_pos"].astype(float), observation["goal"].astype(float)
        action = np.concatenate([current[:3] + np.clip(goal[:3] - current[:3], -0.03, 0.03), goal[3:]])
        observation, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return env._seen.points


def _surface_distance(env: PandaClutterEnv, points: np.ndarray) -> np.ndarray:
    obstacles = env.layout.obstacles
    return np.min(np.stack([o.surface_distance(points.astype(np.float64)) for o in obstacles]), axis=0)


def test_wrist_regime_through_perception_covers_the_obstacle_surface_the_render_path_sees():
    # Validation episode 0 of medium: the arm passes within a few cm of the clutter. Measured on 10 validation
    # episodes (a trained policy): at most 7 of 2535 render-path points lacked a new-path point within a
    # voxel diagonal (obstacle pixels behind the arm, which the render path sees through).
    clouds = {}
    for segmentation in ("robot_model", "render"):
        env = PandaClutterEnv("medium", "wrist", layout_split="validation", wrist_segmentation=segmentation)
        clouds[segmentation] = _play(env, seed=0, steps=8)
        if segmentation == "robot_model":
            on_obstacles = _surface_distance(env, clouds[segmentation])
        env.close()
    new, old = clouds["robot_model"], clouds["render"]
    assert len(old) > 300
    # No robot, table or target point is left: every point lies on an obstacle (0.4 mm measured).
    assert on_obstacles.max() < 1e-3
    missing = cKDTree(new).query(old)[0] > VOXEL_DIAGONAL
    assert missing.mean() <= 0.01
    assert np.all(cKDTree(old).query(new)[0] <= VOXEL_DIAGONAL)


def test_front_camera_is_a_command_line_env_field_that_adds_the_front_view_without_robot_points():
    @dataclass
    class Cli:
        env: EnvConfig

    args = ["--env.type=panda_clutter", "--env.task=medium_wrist", "--env.front_camera=true"]
    cli = draccus.parse(Cli, args=[*args, "--env.front_camera_height=96", "--env.front_camera_width=128"])
    assert cli.env.front_camera and cli.env.gym_kwargs["front_camera_size"] == (96, 128)
    kwargs = {**cli.env.gym_kwargs, "layout_split": "validation", "render_mode": None}
    with_front = PandaClutterEnv(
        "medium", "wrist", **{k: v for k, v in kwargs.items() if k != "max_episode_steps"}
    )
    assert with_front._depth_cameras == {} and with_front.front_camera_size == (96, 128)
    front_points = _play(with_front, seed=0, steps=0)
    assert SCENE_CAMERA in with_front._depth_cameras
    # The front camera sees the whole arm: all of it is removed at the 1 mm margin.
    assert _surface_distance(with_front, front_points).max() < 1e-3
    with_front.close()
    wrist_only = PandaClutterEnv("medium", "wrist", layout_split="validation")
    assert len(front_points) > len(_play(wrist_only, seed=0, steps=0))
    wrist_only.close()


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"task": "medium_full", "front_camera": True}, "front_camera: expected a wrist-regime task"),
        ({"task": "medium_wrist", "front_camera": "yes"}, "front_camera: expected true or false, got 'yes'"),
        ({"task": "medium_wrist", "front_camera_height": 0}, "front_camera_height: expected a positive int"),
    ],
)
def test_the_env_config_refuses_a_bad_front_camera(fields, message):
    with pytest.raises(ValueError, match=message):
        PandaClutterEnvConfig(**fields)


def test_robot_filter_hull_grid_answers_as_every_hull_face_would():
    model = load_panda_scene()
    robot = RobotBodyFilter(model, margin=0.001)
    rng = np.random.default_rng(0)
    for geom in (model.geom("robot_link4_c0").id, model.geom("hand_c0").id):
        mesh = int(model.geom_dataid[geom])
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        planes = _hull_planes(model.mesh_vert[start : start + count])
        center, half = model.geom_aabb[geom, :3], model.geom_aabb[geom, 3:]
        points = (center + rng.uniform(-1.3, 1.3, (20000, 3)) * (half + 0.01)).astype(np.float32)
        every_face = (points @ planes[:, :3].T + planes[:, 3]).max(axis=1) < 0.001
        assert 0.05 < every_face.mean() < 0.5
        assert np.array_equal(robot._hulls[geom].within_margin(points), every_face)


def test_wrist_segmentation_is_a_command_line_env_field_and_bad_values_name_it():
    @dataclass
    class Cli:
        env: EnvConfig

    base = ["--env.type=panda_clutter", "--env.task=medium_wrist"]
    assert draccus.parse(Cli, args=base).env.gym_kwargs["wrist_segmentation"] == "robot_model"
    render = draccus.parse(Cli, args=[*base, "--env.wrist_segmentation=render"]).env
    env = PandaClutterEnv("medium", "wrist", layout_split="validation", render_mode=None,
                          wrist_segmentation=render.gym_kwargs["wrist_segmentation"])
    assert env.wrist_segmentation == "render"
    env.close()
    with pytest.raises(ValueError, match="wrist_segmentation: expected 'robot_model' or 'render', got 'perfect'"):
        PandaClutterEnvConfig(task="medium_wrist", wrist_segmentation="perfect")
    with pytest.raises(ValueError, match="front_camera: expected wrist_segmentation 'robot_model'"):
        PandaClutterEnvConfig(task="medium_wrist", front_camera=True, wrist_segmentation="render")
