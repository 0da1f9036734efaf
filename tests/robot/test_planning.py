import numpy as np
import pytest

from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.planning import JointSpacePlanner, densify
from lerobot_cape.robot.tasks import sample_task


@pytest.fixture(scope="module")
def kinematics():
    return PandaKinematics()


@pytest.fixture(scope="module")
def task(kinematics):
    return sample_task(np.random.default_rng(7), kinematics)


@pytest.mark.parametrize("planner", ["RRT", "RRTConnect"])
def test_planned_path_joins_start_to_goal_and_is_valid_on_a_dense_recheck(kinematics, task, planner):
    path = JointSpacePlanner(kinematics.is_valid, planner=planner).plan(task.start_q, task.goal_q, seed=0)
    assert path is not None
    np.testing.assert_allclose(path[0], task.start_q)
    np.testing.assert_allclose(path[-1], task.goal_q)
    finer = densify(path, 0.001)
    assert all(kinematics.is_valid(q) for q in finer)


def test_planned_path_has_no_joint_step_above_max_step(kinematics, task):
    path = JointSpacePlanner(kinematics.is_valid, max_step=0.005).plan(task.start_q, task.goal_q, seed=0)
    assert np.max(np.abs(np.diff(path, axis=0))) <= 0.005 + 1e-12


def test_the_same_seed_gives_the_same_path(kinematics, task):
    planner = JointSpacePlanner(kinematics.is_valid, simplify=False)
    first = planner.plan(task.start_q, task.goal_q, seed=11)
    planner.plan(task.start_q, task.goal_q, seed=12)
    np.testing.assert_array_equal(first, planner.plan(task.start_q, task.goal_q, seed=11))


def test_planning_into_an_invalid_goal_returns_none(kinematics, task):
    goal = task.goal_q.copy()
    goal[3] = 0.0
    assert JointSpacePlanner(kinematics.is_valid).plan(task.start_q, goal, seed=0) is None


def test_a_checking_resolution_coarser_than_0_001_is_refused(kinematics):
    with pytest.raises(ValueError, match="resolution"):
        JointSpacePlanner(kinematics.is_valid, resolution=0.005)
