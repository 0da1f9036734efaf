"""Inverse kinematics of the Panda's TCP with mink (differential IK as a small QP per iteration).

API
---
``IKResult``: ``q`` (7,) joint angles (rad), ``position_error`` (m), ``rotation_error`` (rad),
``reached`` (both errors within the tolerances).
``TcpTargetTracker(model=None, iterations=10, control_period=0.1, ..., nominal_q=HOME_QPOS)``: per control step,
``track(q_current, target_pose) -> IKResult`` gives the joint position target for one absolute
9-D TCP target; a few IK iterations from the current configuration, the joint step clipped to the
Panda's velocity limits over one control period. Never raises on an unreachable target: it
returns the best effort with `reached=False` and the residuals.
``solve_ik(target_pose, seed_q, model=None, ...) -> IKResult``: IK to convergence from a seed
(used to turn sampled start/goal poses into joint configurations). Collisions are not considered:
check the result with `PandaKinematics.is_valid`.

mink over a hand-written damped least-squares step: it keeps every iterate inside the joint limits.
Both use the bare robot model by default (obstacles do not matter to IK), the fingers fixed.
"""

from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from lerobot_cape.robot.panda_model import HOME_QPOS, JOINT_LOWER, JOINT_UPPER, arm_qpos_indices, load_panda_scene
from lerobot_cape.rotations import matrix_to_rot6d, rot6d_to_matrix, rotation_angle_between

# Franka's joint velocity limits (rad/s).
MAX_JOINT_VELOCITY = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
POSITION_TOLERANCE = 1e-3
ROTATION_TOLERANCE = np.deg2rad(0.5)


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray
    position_error: float
    rotation_error: float
    reached: bool


def _check_pose(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (9,):
        raise ValueError(f"target_pose: expected a 9-D pose (position + 6-D rotation), got shape {pose.shape}")
    return pose


class _MinkIK:
    """mink configuration + FrameTask on the `tcp` site + PostureTask, over the robot model."""

    def __init__(self, model, position_cost, orientation_cost, posture_cost, damping):
        self.model = model if model is not None else load_panda_scene()
        if self.model.nq != 7:
            raise ValueError(f"model: expected the bare robot model with 7 joints, got nq={self.model.nq}")
        self.qpos_indices = arm_qpos_indices(self.model)
        self.configuration = mink.Configuration(self.model)
        self.frame_task = mink.FrameTask(
            "tcp", "site", position_cost=position_cost, orientation_cost=orientation_cost, lm_damping=damping
        )
        self.posture_task = mink.PostureTask(self.model, cost=posture_cost)
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.damping = damping
        self._site_id = self.model.site("tcp").id

    def _set_target(self, pose: np.ndarray) -> None:
        rotation = mink.SO3.from_matrix(rot6d_to_matrix(pose[3:]))
        self.frame_task.set_target(mink.SE3.from_rotation_and_translation(rotation, pose[:3]))

    def _errors(self, pose: np.ndarray) -> tuple[float, float]:
        data = self.configuration.data
        position = data.site_xpos[self._site_id]
        rot6d = matrix_to_rot6d(data.site_xmat[self._site_id].reshape(3, 3))
        return float(np.linalg.norm(position - pose[:3])), float(rotation_angle_between(rot6d, pose[3:]))

    def _iterate(self, pose, seed, posture, iterations, position_tolerance, rotation_tolerance) -> IKResult:
        q = np.zeros(self.model.nq)
        q[self.qpos_indices] = np.clip(seed, JOINT_LOWER, JOINT_UPPER)
        self.configuration.update(q)
        self._set_target(pose)
        target_posture = np.zeros(self.model.nq)
        target_posture[self.qpos_indices] = posture
        self.posture_task.set_target(target_posture)
        errors = self._errors(pose)
        for _ in range(iterations):
            if errors[0] <= position_tolerance and errors[1] <= rotation_tolerance:
                break
            velocity = mink.solve_ik(
                self.configuration, [self.frame_task, self.posture_task], 1.0, "daqp",
                damping=self.damping, limits=self.limits,
            )
            self.configuration.integrate_inplace(velocity, 1.0)
            errors = self._errors(pose)
        q = self.configuration.q[self.qpos_indices].copy()
        reached = errors[0] <= position_tolerance and errors[1] <= rotation_tolerance
        return IKResult(q, errors[0], errors[1], bool(reached))


class TcpTargetTracker:
    """Joint position targets that track absolute TCP targets, one call per control step."""

    def __init__(
        self,
        model: mujoco.MjModel | None = None,
        iterations: int = 10,
        control_period: float = 0.1,
        position_cost: float = 1.0,
        orientation_cost: float = 0.5,
        posture_cost: float = 1e-4,
        damping: float = 1e-3,
        nominal_q: np.ndarray = HOME_QPOS,
    ):
        self._ik = _MinkIK(model, position_cost, orientation_cost, posture_cost, damping)
        self.iterations = iterations
        # A weak pull towards a nominal posture keeps the redundant elbow from drifting over long
        # rollouts; its cost is small enough that the TCP bias stays well below a millimetre.
        self.nominal_q = np.asarray(nominal_q, dtype=np.float64)
        self.max_joint_step = MAX_JOINT_VELOCITY * control_period

    def track(self, q_current: np.ndarray, target_pose: np.ndarray) -> IKResult:
        target_pose = _check_pose(target_pose)
        q_current = np.asarray(q_current, dtype=np.float64)
        result = self._ik._iterate(
            target_pose, q_current, self.nominal_q, self.iterations, POSITION_TOLERANCE, ROTATION_TOLERANCE
        )
        q = q_current + np.clip(result.q - q_current, -self.max_joint_step, self.max_joint_step)
        if np.array_equal(q, result.q):
            return result
        # The clipped step no longer reaches the IK solution: report the error of what is commanded.
        self._ik.configuration.update(q)
        position_error, rotation_error = self._ik._errors(target_pose)
        return IKResult(q, position_error, rotation_error, False)


_SOLVERS: dict[int, _MinkIK] = {}


def solve_ik(
    target_pose: np.ndarray,
    seed_q: np.ndarray,
    model: mujoco.MjModel | None = None,
    max_iterations: int = 200,
    position_tolerance: float = 1e-4,
    rotation_tolerance: float = 1e-3,
) -> IKResult:
    """Joint configuration whose TCP reaches `target_pose`, starting from (and staying near) `seed_q`."""
    target_pose = _check_pose(target_pose)
    key = id(model)
    if key not in _SOLVERS:
        # Building the model and QP once per process: sampling calls this thousands of times.
        _SOLVERS[key] = _MinkIK(model, 1.0, 1.0, 1e-6, 1e-4)
    seed_q = np.asarray(seed_q, dtype=np.float64)
    return _SOLVERS[key]._iterate(
        target_pose, seed_q, seed_q, max_iterations, position_tolerance, rotation_tolerance
    )
