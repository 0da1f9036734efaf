"""Shared helpers of the environment tests: real MuJoCo scenes, real OMPL plans."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from lerobot_cape.envs.layouts import inflated
from lerobot_cape.envs.mjcf import build_model
from lerobot_cape.envs.scenes import Layout
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.planning import JointSpacePlanner


def _planned_tcp_waypoints(layout: Layout, pose_index: int, spacing: float = 0.02, seed: int = 1) -> np.ndarray:
    """TCP poses every `spacing` metres along an OMPL joint path that keeps the planning margin."""
    checker = PandaKinematics(build_model(inflated(layout)))
    planner = JointSpacePlanner(checker.is_valid, planner="RRTConnect", max_validity_checks=20_000)
    path = planner.plan(np.asarray(layout.initial_poses[pose_index].qpos), np.asarray(layout.goal_qpos), seed=seed)
    assert path is not None, "no collision-free joint path"
    poses = np.array([checker.fk(q) for q in path])
    waypoints, travelled = [], 0.0
    for previous, pose in zip(poses[:-1], poses[1:], strict=False):
        travelled += np.linalg.norm(pose[:3] - previous[:3])
        if travelled >= spacing:
            waypoints.append(pose)
            travelled = 0.0
    waypoints.append(poses[-1])
    return np.array(waypoints)


@pytest.fixture
def planned_tcp_waypoints():
    """`planned_tcp_waypoints(layout, pose_index)`: a collision-free TCP path as env actions."""
    return _planned_tcp_waypoints


@pytest.fixture
def assert_same_layout():
    """Compares a regenerated layout with the shipped one: same structure and integers, floats equal to 1e-9
    (the inverse kinematics' last bits differ between CPUs' maths libraries: 1e-12 rad seen on an AMD EPYC)."""
    return _assert_same_layout


def _assert_same_layout(actual: Layout, expected: Layout) -> None:
    def compare(a, b, where):
        assert type(a) is type(b) or {type(a), type(b)} <= {int, float}, where
        if isinstance(a, dict):
            assert a.keys() == b.keys(), where
            for key in a:
                compare(a[key], b[key], f"{where}.{key}")
        elif isinstance(a, list | tuple):
            assert len(a) == len(b), where
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                compare(x, y, f"{where}[{i}]")
        elif isinstance(a, float):
            assert a == pytest.approx(b, abs=1e-9), where
        else:
            assert a == b, where

    compare(actual.to_json(), expected.to_json(), f"{expected.scene} {expected.index}")
