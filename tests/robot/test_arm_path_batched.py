"""The arm predictor over a batch of plans (the candidates of a rung, in one walk) gives the numbers it gives
one plan at a time, bit for bit: the policy's plans do not depend on how its cost batches the predictions."""

import numpy as np
import pytest

from lerobot_cape.robot.arm_path import ArmPathPredictor
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.panda_model import HOME_QPOS


def _plans(seed: int, count: int, waypoints: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """`count` wiggly plans from random joint angles; the last one stays put (every row within tolerance)."""
    rng, kinematics = np.random.default_rng(seed), PandaKinematics()
    joints, plans = [], []
    for _ in range(count):
        q0 = HOME_QPOS + rng.uniform(-0.4, 0.4, 7)
        poses = np.repeat(kinematics.fk(q0)[None], waypoints, axis=0)
        poses[1:, :3] += np.cumsum(rng.normal(0.0, 0.03, (waypoints - 1, 3)), axis=0)
        poses[1:, 3:] += rng.normal(0.0, 0.05, (waypoints - 1, 6))
        joints.append(q0)
        plans.append(poses)
    plans[-1][:] = plans[-1][0]
    return np.stack(joints), np.stack(plans)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_batch_of_plans_is_predicted_exactly_as_one_plan_at_a_time(seed):
    joints, plans = _plans(seed, count=4)
    predictor = ArmPathPredictor()
    batch = predictor.predict(joints, plans)
    assert batch.centres.shape == (4, 12, len(predictor.radii), 3)
    for b in range(4):
        one = predictor.predict(joints[b], plans[b])
        assert np.array_equal(batch.centres[b], one.centres)
        assert np.array_equal(batch.position_maps[b], one.position_maps)
        assert np.array_equal(batch.joints[b], one.joints)
    assert np.array_equal(batch.joints[-1], np.repeat(joints[-1:], 12, axis=0))  # within tolerance: no step


def test_plans_that_do_not_match_the_joint_angles_are_refused_naming_the_field():
    joints, plans = _plans(0, count=2)
    with pytest.raises(ValueError, match=r"poses: expected \(2, N, 9\) world poses"):
        ArmPathPredictor().predict(joints, plans[:1])
