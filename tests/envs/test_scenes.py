"""Benchmark scenes: the paper's obstacle counts, seeded and deterministic, valid, and solvable."""

import numpy as np
import pytest

from lerobot_cape.envs.contacts import ContactMonitor
from lerobot_cape.envs.layouts import (
    BASE_KEEP_OUT,
    GOAL_KEEP_OUT,
    MIN_ROBOT_CLEARANCE,
    START_KEEP_OUT,
    TARGET_KEEP_OUT,
    _straight_path_crosses,
    generate_layout,
    get_layout,
)
from lerobot_cape.envs.mjcf import build_model
from lerobot_cape.envs.scenes import (
    LARGE,
    MEDIUM,
    SCENE_NAMES,
    SMALL,
    Layout,
    benchmark_episode,
    parse_task,
)
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.planning import JointSpacePlanner
from lerobot_cape.robot.workspace import MAX_TCP_HEIGHT, MIN_START_GOAL_DISTANCE, MIN_TCP_HEIGHT


def _size_class_of(obstacle):
    half = max(obstacle.size[:-1]) if obstacle.kind == "box" else obstacle.size[0]
    for size_class in (SMALL, MEDIUM, LARGE):
        low, high = size_class.half_footprint
        if low <= half <= high and size_class.height[0] <= obstacle.height <= size_class.height[1] + 1e-9:
            return size_class.name
    return None


def test_seed_k_selects_benchmark_episode_k_mod_100_layout_k_div_5_pose_k_mod_5():
    assert benchmark_episode(0) == (0, 0)
    assert benchmark_episode(7) == (1, 2)
    assert benchmark_episode(99) == (19, 4)
    assert benchmark_episode(1000) == (0, 0)  # lerobot-eval's default start seed
    assert sorted(benchmark_episode(k) for k in range(100)) == [(l, p) for l in range(20) for p in range(5)]


def test_task_strings_name_a_scene_and_a_regime():
    assert parse_task("medium_wrist") == ("medium", "wrist")
    with pytest.raises(ValueError, match="task"):
        parse_task("medium_depth")


@pytest.mark.parametrize("scene", SCENE_NAMES)
def test_layout_generation_is_deterministic_and_round_trips_through_json(scene):
    first, second = generate_layout(scene, 1), generate_layout(scene, 1)
    assert first == second
    assert Layout.from_json(first.to_json()) == first
    assert generate_layout(scene, 2) != first


def test_scenes_have_the_papers_obstacle_counts_and_size_classes():
    counts = {scene: sorted(_size_class_of(o) or "concept" for o in get_layout(scene, 0).obstacles) for scene in SCENE_NAMES}
    assert counts["concept"] == ["concept"]
    assert counts["easy"] == ["small"] * 25
    assert counts["medium"] == ["medium"] * 2 + ["small"] * 15
    assert counts["hard"] == ["large"] * 2 + ["small"] * 25
    kinds = {o.kind for scene in ("easy", "medium", "hard") for o in get_layout(scene, 0).obstacles}
    assert kinds == {"box", "cylinder"}


@pytest.mark.parametrize("scene", SCENE_NAMES)
def test_layout_is_valid_obstacles_clear_of_start_goal_robot_and_each_other(scene):
    layout = get_layout(scene, 0)
    goal = np.asarray(layout.goal_pose)
    starts = np.array([p.tcp_pose for p in layout.initial_poses])
    assert len(starts) == 5
    assert np.all(np.linalg.norm(starts[:, :3] - goal[:3], axis=1) >= MIN_START_GOAL_DISTANCE)
    assert np.all((starts[:, 2] >= MIN_TCP_HEIGHT) & (starts[:, 2] <= MAX_TCP_HEIGHT))
    for i, o in enumerate(layout.obstacles):
        assert o.position[2] == pytest.approx(o.size[-1])  # stands on the table
        xy = np.asarray(o.position[:2])
        assert np.linalg.norm(xy) - o.footprint_radius >= BASE_KEEP_OUT
        assert np.linalg.norm(xy - goal[:2]) - o.footprint_radius >= TARGET_KEEP_OUT
        assert np.all(o.distance(starts[:, :3]) >= START_KEEP_OUT)
        assert o.distance(goal[None, :3])[0] >= GOAL_KEEP_OUT  # the guarded sphere at the goal is free
        for other in layout.obstacles[i + 1 :]:
            gap = np.linalg.norm(xy - np.asarray(other.position[:2])) - o.footprint_radius - other.footprint_radius
            assert gap > 0
    model = build_model(layout)
    checker, monitor = PandaKinematics(model), ContactMonitor(model)
    for q in [p.qpos for p in layout.initial_poses] + [layout.goal_qpos]:
        assert checker.is_valid(np.asarray(q))
        checker.fk(np.asarray(q))
        assert monitor.clearance(checker.data) >= MIN_ROBOT_CLEARANCE
    assert np.allclose(checker.fk(np.asarray(layout.goal_qpos)), goal, atol=1e-3)


@pytest.mark.parametrize("scene", ["concept", "hard"])
def test_every_episode_of_a_layout_has_a_collision_free_path(scene):
    layout = get_layout(scene, 0)
    checker = PandaKinematics(build_model(layout))
    # A different planner and seed than generation used: the path exists, not just the one found.
    planner = JointSpacePlanner(checker.is_valid, planner="RRTConnect", max_validity_checks=50_000)
    for k, pose in enumerate(layout.initial_poses):
        path = planner.plan(np.asarray(pose.qpos), np.asarray(layout.goal_qpos), seed=12345 + k)
        assert path is not None


def test_concept_wall_stands_on_every_straight_start_goal_path():
    for index in range(3):
        layout = get_layout("concept", index)
        (wall,) = layout.obstacles
        for pose in layout.initial_poses:
            assert _straight_path_crosses(wall, np.asarray(pose.tcp_pose[:3]), np.asarray(layout.goal_pose[:3]))


def test_layout_prints_as_a_readable_summary():
    text = get_layout("easy", 0).describe()
    assert "scene easy layout 0" in text and text.count("\n") == 2 + 5 + 25 - 1


def test_the_validation_split_draws_other_layouts_of_the_same_scenes(monkeypatch):
    evaluation = get_layout("easy", 0)
    monkeypatch.setenv("CAPE_LAYOUT_SPLIT", "validation")
    validation = get_layout("easy", 0)
    assert validation == generate_layout("easy", 0, "validation")
    assert validation.seed != evaluation.seed and validation.obstacles != evaluation.obstacles
    assert len(validation.obstacles) == len(evaluation.obstacles)
    monkeypatch.setenv("CAPE_LAYOUT_SPLIT", "test")
    with pytest.raises(ValueError, match="CAPE_LAYOUT_SPLIT"):
        get_layout("easy", 0)
