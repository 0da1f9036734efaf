"""Benchmark scenes: the paper's obstacle counts, Env1's pyramid, shipped and regenerable, valid, solvable."""

import json
import subprocess
import sys
from dataclasses import dataclass

import draccus
import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env_config

import lerobot_cape  # noqa: F401  (registers `panda_clutter`)
from lerobot_cape.envs.contacts import ContactMonitor
from lerobot_cape.envs.layout_generation import (
    BASE_KEEP_OUT,
    GOAL_KEEP_OUT,
    MIN_ROBOT_CLEARANCE,
    START_KEEP_OUT,
    TARGET_KEEP_OUT,
    _straight_path_crosses,
    generate_layout,
    straight_path_hits,
    write_layouts,
)
from lerobot_cape.envs.layouts import get_layout, layout_file, load_layouts
from lerobot_cape.envs.mjcf import build_model
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.envs.scenes import (
    LARGE,
    LAYOUT_SPLITS,
    MEDIUM,
    N_LAYOUTS,
    SCENE_NAMES,
    SMALL,
    Layout,
    benchmark_episode,
    parse_task,
)
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.planning import JointSpacePlanner
from lerobot_cape.robot.workspace import MAX_TCP_HEIGHT, MIN_START_GOAL_DISTANCE, MIN_TCP_HEIGHT

SPLITS = sorted(LAYOUT_SPLITS)
HAND_WIDTH = 0.2  # m, the Panda hand across its open fingers
GUARDED_RADIUS = 0.08 + 0.06  # m, the policy's TCP sphere r plus its margin epsilon


def _size_class_of(obstacle):
    half = max(obstacle.size[:-1]) if obstacle.kind == "box" else obstacle.size[0]
    for size_class in (SMALL, MEDIUM, LARGE):
        low, high = size_class.half_footprint
        if low <= half <= high and size_class.height[0] <= obstacle.height <= size_class.height[1] + 1e-9:
            return size_class.name
    return None


def _pyramid_frame(layout: Layout):
    """Apex position, unit axis towards row 3's middle obstacle, unit normal."""
    apex, middle = np.asarray(layout.obstacles[0].position[:2]), np.asarray(layout.obstacles[4].position[:2])
    axis = (middle - apex) / np.linalg.norm(middle - apex)
    return apex, axis, np.array([-axis[1], axis[0]])


def test_seed_k_selects_benchmark_episode_k_mod_100_layout_k_div_5_pose_k_mod_5():
    assert benchmark_episode(0) == (0, 0)
    assert benchmark_episode(7) == (1, 2)
    assert benchmark_episode(99) == (19, 4)
    assert benchmark_episode(1000) == (0, 0)  # lerobot-eval's default start seed
    assert sorted(benchmark_episode(k) for k in range(100)) == [(i, p) for i in range(20) for p in range(5)]


def test_task_strings_name_a_scene_and_a_regime():
    assert parse_task("medium_wrist") == ("medium", "wrist")
    assert parse_task("wall_full") == ("wall", "full")
    with pytest.raises(ValueError, match="task"):
        parse_task("medium_depth")


@pytest.mark.parametrize("split", SPLITS)
@pytest.mark.parametrize("scene", SCENE_NAMES)
def test_shipped_layouts_equal_what_the_generator_regenerates(scene, split, assert_same_layout):
    # One layout per scene and split (a different index for each scene), to keep CI time small;
    # `cape-make-layouts` rewrites them all.
    index = SCENE_NAMES.index(scene) * 3 % N_LAYOUTS
    assert_same_layout(generate_layout(scene, index, split), get_layout(scene, index, split))


def test_layout_files_are_what_the_writer_writes_one_layout_per_line(tmp_path):
    for scene in SCENE_NAMES:
        for split in SPLITS:
            written = write_layouts(scene, split, list(load_layouts(scene, split)), root=tmp_path).read_text()
            shipped = layout_file(scene, split).read_text()
            # The first line also records the library versions of this machine, which may differ.
            assert written.splitlines()[1:] == shipped.splitlines()[1:]
            assert len(shipped.splitlines()) == 1 + N_LAYOUTS + 1
            header = {k: v for k, v in json.loads(shipped).items() if k not in ("layouts", "generated_with")}
            assert header == {"format": 1, "scene": scene, "split": split}


def test_a_fresh_process_loads_every_layout_and_plays_an_episode_without_importing_ompl():
    script = (
        "import sys\nimport numpy as np\n"
        "from lerobot_cape.envs.layouts import load_layouts\n"
        "from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv\n"
        f"for scene in {list(SCENE_NAMES)}:\n"
        f"    for split in {SPLITS}:\n"
        f"        assert len(load_layouts(scene, split)) == {N_LAYOUTS}\n"
        "env = PandaClutterEnv('concept', 'full')\n"
        "env.reset(seed=0)\n"
        "env.step(np.asarray(env.layout.goal_pose))\n"
        "assert not any(name.split('.')[0] == 'ompl' for name in sys.modules), 'ompl imported'\n"
    )
    subprocess.run([sys.executable, "-c", script], check=True, timeout=300)


def test_concept_generation_is_deterministic_same_seed_same_layout():
    # Layout 18: found in the fewest draws (2.5 s to generate here, under load).
    first, second = generate_layout("concept", 18), generate_layout("concept", 18)
    assert first == second
    assert Layout.from_json(json.loads(first.dumps())) == first
    assert first.obstacles != get_layout("concept", 17).obstacles


def test_concept_is_d3ils_pyramid_of_six_in_rows_of_1_2_3_where_the_hand_fits_between_a_rows_obstacles():
    for split in SPLITS:
        for layout in load_layouts("concept", split):
            assert [o.kind for o in layout.obstacles] == ["cylinder"] * 6
            apex, axis, normal = _pyramid_frame(layout)
            xy = np.array([o.position[:2] for o in layout.obstacles]) - apex
            along, lateral = xy @ axis, xy @ normal
            rows = [[0], [1, 2], [3, 4, 5]]
            for row, members in enumerate(rows):
                assert np.allclose(along[members], 0.18 * row, atol=1e-9)  # D3IL's row spacing
            for members in rows[1:]:
                ordered = sorted(members, key=lambda i: lateral[i])
                for a, b in zip(ordered[:-1], ordered[1:], strict=True):
                    gap = (
                        abs(lateral[b] - lateral[a])
                        - layout.obstacles[a].size[0]
                        - layout.obstacles[b].size[0]
                    )
                    assert gap >= 2 * GUARDED_RADIUS - 1e-9 and gap > HAND_WIDTH
            goal = np.asarray(layout.goal_pose[:3])
            for pose in layout.initial_poses:
                start = np.asarray(pose.tcp_pose[:3])
                # Every start lies before row 1, and its obstacle-free straight path runs into the pyramid.
                assert (start[:2] - apex) @ axis <= -0.17 + 1e-9
                assert (goal[:2] - apex) @ axis >= 0.36
                assert straight_path_hits(layout.obstacles, start, goal)


@pytest.mark.parametrize("split", SPLITS)
def test_concept_is_solvable_from_every_start(split):
    layout = get_layout("concept", 0, split)
    checker = PandaKinematics(build_model(layout))
    # A different seed than generation used: the path exists, not just the one found.
    planner = JointSpacePlanner(checker.is_valid, planner="RRTConnect", max_validity_checks=50_000)
    for k, pose in enumerate(layout.initial_poses):
        assert planner.plan(np.asarray(pose.qpos), np.asarray(layout.goal_qpos), seed=12345 + k) is not None


def test_scenes_have_the_papers_obstacle_counts_and_size_classes():
    counts = {
        scene: sorted(_size_class_of(o) or "other" for o in get_layout(scene, 0).obstacles)
        for scene in SCENE_NAMES
    }
    assert counts["concept"] == ["other"] * 6
    assert counts["wall"] == ["other"]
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
            gap = (
                np.linalg.norm(xy - np.asarray(other.position[:2]))
                - o.footprint_radius
                - other.footprint_radius
            )
            assert gap > 0
    model = build_model(layout)
    checker, monitor = PandaKinematics(model), ContactMonitor(model)
    for q in [p.qpos for p in layout.initial_poses] + [layout.goal_qpos]:
        assert checker.is_valid(np.asarray(q))
        checker.fk(np.asarray(q))
        assert monitor.clearance(checker.data) >= MIN_ROBOT_CLEARANCE
    assert np.allclose(checker.fk(np.asarray(layout.goal_qpos)), goal, atol=1e-3)


def test_every_episode_of_a_hard_layout_has_a_collision_free_path():
    layout = get_layout("hard", 0)
    checker = PandaKinematics(build_model(layout))
    planner = JointSpacePlanner(checker.is_valid, planner="RRTConnect", max_validity_checks=50_000)
    for k, pose in enumerate(layout.initial_poses):
        path = planner.plan(np.asarray(pose.qpos), np.asarray(layout.goal_qpos), seed=12345 + k)
        assert path is not None


def test_wall_stands_on_every_straight_start_goal_path():
    for index in range(3):
        layout = get_layout("wall", index)
        (wall,) = layout.obstacles
        for pose in layout.initial_poses:
            assert _straight_path_crosses(
                wall, np.asarray(pose.tcp_pose[:3]), np.asarray(layout.goal_pose[:3])
            )


def test_layout_prints_as_a_readable_summary():
    text = get_layout("easy", 0).describe()
    assert "scene easy layout 0" in text and text.count("\n") == 2 + 5 + 25 - 1


def test_the_validation_split_holds_other_layouts_of_the_same_scenes(monkeypatch):
    evaluation = get_layout("easy", 0)
    validation = get_layout("easy", 0, "validation")
    assert validation.seed != evaluation.seed and validation.obstacles != evaluation.obstacles
    assert len(validation.obstacles) == len(evaluation.obstacles)
    monkeypatch.setenv("CAPE_LAYOUT_SPLIT", "validation")
    assert get_layout("easy", 0) == validation
    assert get_layout("easy", 0, "eval") == evaluation  # an explicit split wins over the variable
    monkeypatch.setenv("CAPE_LAYOUT_SPLIT", "test")
    with pytest.raises(
        ValueError, match=r"CAPE_LAYOUT_SPLIT: expected one of \['eval', 'validation'\], got 'test'"
    ):
        get_layout("easy", 0)
    with pytest.raises(
        ValueError, match=r"layout_split: expected one of \['eval', 'validation'\], got 'tset'"
    ):
        get_layout("easy", 0, "tset")


def test_env_config_layout_split_reaches_the_env_and_wins_over_the_variable(monkeypatch):
    monkeypatch.setenv("CAPE_LAYOUT_SPLIT", "eval")
    cfg = make_env_config(
        "panda_clutter", task="concept_full", layout_split="validation", max_episode_steps=2
    )
    envs = cfg.create_envs(n_envs=1)
    env = envs["panda_clutter"][0]
    env.reset(seed=[3])
    assert env.call("layout")[0] == get_layout("concept", 0, "validation")
    env.close()
    monkeypatch.setenv("CAPE_LAYOUT_SPLIT", "validation")
    assert make_env_config("panda_clutter", task="concept_full").layout_split == "validation"
    with pytest.raises(
        ValueError, match=r"layout_split: expected one of \['eval', 'validation'\], got 'test'"
    ):
        make_env_config("panda_clutter", task="concept_full", layout_split="test")


def test_layout_split_is_a_command_line_field_of_the_env_config():
    @dataclass
    class Cli:
        env: EnvConfig

    cli = draccus.parse(
        Cli, args=["--env.type=panda_clutter", "--env.task=wall_full", "--env.layout_split=validation"]
    )
    assert cli.env.layout_split == "validation" and cli.env.scene == "wall"


def test_the_env_refuses_an_unknown_layout_split():
    with pytest.raises(
        ValueError, match=r"layout_split: expected one of \['eval', 'validation'\], got 'evaluation'"
    ):
        PandaClutterEnv("concept", "full", layout_split="evaluation")
