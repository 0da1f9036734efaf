import numpy as np

from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.tasks import GOAL_HEIGHT_RANGE, sample_task
from lerobot_cape.robot.workspace import MIN_START_GOAL_DISTANCE, in_task_region
from lerobot_cape.rotations import rot6d_to_matrix, rotation_angle_between


def test_tasks_are_deterministic_for_a_generator_seed():
    a, b = sample_task(np.random.default_rng(5)), sample_task(np.random.default_rng(5))
    for field in ("start_pose", "goal_pose", "start_q", "goal_q"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))


def test_tasks_are_far_apart_reachable_pointing_down_and_inside_the_workspace():
    kinematics = PandaKinematics()
    rng = np.random.default_rng(0)
    for _ in range(10):
        task = sample_task(rng, kinematics)
        assert np.linalg.norm(task.goal_pose[:3] - task.start_pose[:3]) >= MIN_START_GOAL_DISTANCE
        assert in_task_region(task.start_pose[:3]) and in_task_region(task.goal_pose[:3])
        assert GOAL_HEIGHT_RANGE[0] <= task.goal_pose[2] <= GOAL_HEIGHT_RANGE[1]
        for pose, q in ((task.start_pose, task.start_q), (task.goal_pose, task.goal_q)):
            assert kinematics.is_valid(q)
            reached = kinematics.fk(q)
            assert np.linalg.norm(reached[:3] - pose[:3]) < 1e-3
            assert rotation_angle_between(reached[3:], pose[3:]) < 1e-2
            np.testing.assert_allclose(rot6d_to_matrix(pose[3:])[:, 2], [0, 0, -1], atol=1e-9)
