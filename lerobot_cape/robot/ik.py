"""Inverse kinematics of the Panda's TCP with mink (differential IK as a small QP per iteration).

API
---
``IKResult``: ``q`` (7,) joint angles (rad), ``position_error`` (m), ``rotation_error`` (rad),
``reached`` (both errors within the tolerances).
``TcpTargetTracker(model=None, iterations=10, control_period=0.1, timestep=0.002, ..., nominal_q=HOME_QPOS)``:
per control step, ``track(q_current, target_pose, joint_velocity=None) -> TrackedStep`` turns one
absolute 9-D TCP target into servo targets, one per physics step: a few IK iterations from the
current configuration give the setpoint, and `JointRateLimiter` ramps the servo targets towards it
within Franka's velocity and acceleration limits (`panda_model.VELOCITY_LIMIT`, `ACCELERATION_LIMIT`).
``reset(q)`` starts the ramp at rest (each episode). Never raises on an unreachable target:
the IK's best effort has `reached=False` and the residuals.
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

from lerobot_cape.robot.arm_model import (
    DAMPING,
    ORIENTATION_COST,
    POSITION_COST,
    POSITION_TOLERANCE,
    POSTURE_COST,
    ROTATION_TOLERANCE,
)
from lerobot_cape.robot.panda_model import (
    ACCELERATION_LIMIT,
    HOME_QPOS,
    JOINT_LOWER,
    JOINT_UPPER,
    SERVO_TIME_CONSTANT,
    VELOCITY_LIMIT,
    arm_qpos_indices,
    load_panda_scene,
)
from lerobot_cape.rotations import matrix_to_rot6d, rot6d_to_matrix, rotation_angle_between

# Targets are pulled to within this distance of the base (the world origin) before the QP: the Panda
# reaches 0.855 m, and daqp finds no solution for a target 1e30 m away (measured; 1e6 m still solves).
MAX_TARGET_DISTANCE = 2.0  # m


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


@dataclass(frozen=True)
class TrackedStep:
    """One control period of tracking: the IK solution and the servo targets that move towards it.

    `ik.reached` says only whether IK reaches the target. Whether the servo targets get to the IK
    solution within the period is separate: `velocity_limited` / `acceleration_limited` are set when
    Franka's velocity or acceleration limit made `JointRateLimiter` shorten the period's motion.
    """

    ik: IKResult
    controls: np.ndarray  # (n, 7) joint servo target for each physics step of the period, rad
    velocity_limited: bool
    acceleration_limited: bool


def _scale_into(vector: np.ndarray, limits: np.ndarray) -> float:
    """Largest factor in (0, 1] that brings every |vector_i| within limits_i."""
    peak = float(np.max(np.abs(vector) / limits))
    return 1.0 if peak <= 1.0 else 1.0 / peak


class JointRateLimiter:
    """Servo targets that ramp towards each setpoint within Franka's velocity and acceleration limits.

    Each control period the servo target moves at a constant rate towards the setpoint, arriving at
    the period's end. The position servos (kv/kp = SERVO_TIME_CONSTANT) follow a ramp like a
    first-order lag, so the joint accelerates by (rate - joint velocity) / SERVO_TIME_CONSTANT: the
    rate is scaled down, all joints by one factor so the TCP keeps its path, until it is within the
    velocity limits and this acceleration within the acceleration limits. A held step target
    instead (what the arm got before) asked for unbounded acceleration at every step.
    Jerk is not limited: a rate change is smoothed by the servo and the link inertias only.
    """

    def __init__(self, control_period: float, timestep: float):
        self.substeps = int(round(control_period / timestep))
        self.control_period = self.substeps * timestep
        self._fractions = np.arange(1, self.substeps + 1)[:, None] / self.substeps
        self.control = self.rate = None

    def reset(self, q: np.ndarray) -> None:
        self.control = np.asarray(q, dtype=np.float64).copy()
        self.rate = np.zeros(7)

    def advance(self, setpoint: np.ndarray, joint_velocity: np.ndarray | None = None, substeps: int | None = None):
        """(servo targets (n, 7), velocity limit shortened the motion, acceleration limit did).

        `substeps` < n: the ramp arrives at the setpoint after that many physics steps instead (what is left
        of a control period whose target changed part-way through it).
        """
        velocity = self.rate if joint_velocity is None else np.asarray(joint_velocity, dtype=np.float64)
        period, fractions = self.control_period, self._fractions
        if substeps is not None:
            period = self.control_period * substeps / self.substeps
            fractions = np.arange(1, substeps + 1)[:, None] / substeps
        wanted = (np.asarray(setpoint, dtype=np.float64) - self.control) / period
        velocity_scale = _scale_into(wanted, VELOCITY_LIMIT)
        rate = wanted * velocity_scale
        acceleration_scale = _scale_into(rate - velocity, ACCELERATION_LIMIT * SERVO_TIME_CONSTANT)
        rate = velocity + (rate - velocity) * acceleration_scale
        rate = rate * _scale_into(rate, VELOCITY_LIMIT)
        ramp = self.control + fractions * (rate * period)
        controls = np.clip(ramp, JOINT_LOWER, JOINT_UPPER)
        self.control, self.rate = controls[-1].copy(), rate
        return controls, velocity_scale < 1.0, acceleration_scale < 1.0


class TcpTargetTracker:
    """Servo targets that track absolute TCP targets within Franka's limits, one call per control step."""

    def __init__(
        self,
        model: mujoco.MjModel | None = None,
        iterations: int = 10,
        control_period: float = 0.1,
        timestep: float = 0.002,
        position_cost: float = POSITION_COST,
        orientation_cost: float = ORIENTATION_COST,
        posture_cost: float = POSTURE_COST,
        damping: float = DAMPING,
        nominal_q: np.ndarray = HOME_QPOS,
    ):
        self._ik = _MinkIK(model, position_cost, orientation_cost, posture_cost, damping)
        self.iterations = iterations
        # A weak pull towards a nominal posture keeps the redundant elbow from drifting over long
        # rollouts; its cost is small enough that the TCP bias stays well below a millimetre.
        self.nominal_q = np.asarray(nominal_q, dtype=np.float64)
        self.limiter = JointRateLimiter(control_period, timestep)

    def reset(self, q: np.ndarray) -> None:
        """Start the joint reference at rest at `q` (a new episode, or the arm moved by other means)."""
        self.limiter.reset(q)

    def track(
        self, q_current: np.ndarray, target_pose: np.ndarray, joint_velocity: np.ndarray | None = None,
        substeps: int | None = None,
    ) -> TrackedStep:
        """Servo targets for the next control period; `joint_velocity` (rad/s) is the arm's now, if known;
        `substeps`: only that many physics steps are left of the period (`JointRateLimiter.advance`)."""
        target_pose = _check_pose(target_pose).copy()
        distance = np.linalg.norm(target_pose[:3])
        if distance > MAX_TARGET_DISTANCE:
            target_pose[:3] *= MAX_TARGET_DISTANCE / distance
        q_current = np.asarray(q_current, dtype=np.float64)
        if self.limiter.control is None:
            self.reset(q_current)
        result = self._ik._iterate(
            target_pose, q_current, self.nominal_q, self.iterations, POSITION_TOLERANCE, ROTATION_TOLERANCE
        )
        controls, velocity_limited, acceleration_limited = self.limiter.advance(result.q, joint_velocity, substeps)
        return TrackedStep(result, controls, velocity_limited, acceleration_limited)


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
