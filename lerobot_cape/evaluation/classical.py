"""Classical anchors for Table I: OMPL RRTConnect in the Panda's joint space, run as policies.

Both emit absolute 9-D TCP targets, one waypoint per `select_action`, like the `cape` policy, so the
runner executes them through the same env, IK and joint servos:

- `OmplTrueGeometryPolicy` ("OMPL (true geometry)"): plans once, from the episode's true initial
  joint configuration to the layout's goal configuration, among the layout's real obstacles grown
  by the margin the layouts' solvability check keeps (`layouts.PLANNING_MARGIN`). It reads the
  layout from the env (`set_scene`, called by the runner with `env.call("layout")` and the reset
  info's `initial_pose`), which no learned method sees: an upper bound.
- `OmplObservedCloudPolicy` ("OMPL (observed cloud)"): sees only the observation. Its validity check
  (`CloudValidityChecker`) tests the robot's collision geoms against the points it has received so
  far; it estimates joints from the observed TCP pose by IK and re-plans whenever the rest of its path
  touches newly seen points (or, with `m` set, every m waypoints too), each plan under `plan_time_limit_s`.

Joint paths become TCP waypoints every `waypoint_spacing` of TCP travel (the demonstrations'
0.025 m), so the planners move at the pace the learned policies were trained on.

Under latency-charged execution (`evaluation.realtime`) the executor calls `observe`, `replan_due` and
`plan_chunk` instead of `select_action`: each plan starts where the committed prefix leaves the arm, and
its work is counted (`policy.work`: validity checks, point distances, IK solves) for the modelled latency.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from lerobot_cape.constants import POSE_DIM
from lerobot_cape.envs.layouts import PLANNING_MARGIN, inflated
from lerobot_cape.envs.mjcf import build_model
from lerobot_cape.envs.scenes import Layout
from lerobot_cape.policy import work
from lerobot_cape.policy.inputs import validate_observation
from lerobot_cape.robot.ik import solve_ik
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.panda_model import HOME_QPOS, load_panda_scene, robot_geom_ids
from lerobot_cape.robot.planning import JointSpacePlanner, path_is_valid

TRUE_GEOMETRY, OBSERVED_CLOUD = "ompl_true_geometry", "ompl_observed_cloud"
# The moving scenes' oracle (envs/moving_oracle.py): true geometry and every obstacle's motion.
ORACLE = "ompl_oracle"
CLASSICAL_PLANNERS = (TRUE_GEOMETRY, OBSERVED_CLOUD, ORACLE)
WAYPOINT_SPACING = 0.025  # m of TCP travel between emitted targets, the demonstrations' spacing
# A point-sized probe: mj_geomDistance measures geom-to-geom, so a point's distance to a robot geom is
# its distance to a sphere this small placed at the point.
_PROBE_NAME, _PROBE_RADIUS = "cloud_probe", 1e-4


@dataclass
class ClassicalPlannerConfig:
    """Settings of the classical planners (`planner` picks one of CLASSICAL_PLANNERS).

    m: also re-plan every m emitted waypoints (observed cloud only); None (default): only when newly seen
        points invalidate the rest of the path, as a sense-plan-act planner does. The Table I row uses 8,
        its validation sweep's best rule over Env1, Env3 wrist and the crossing scene (docs/sweeps.md; an
        earlier 10-episode check on static scenes alone had found no gain: docs/configuration.md).
    plan_time_limit_s: wall-clock limit of one plan (observed cloud only; the true-geometry plan is
        bounded by `max_validity_checks` alone, so it is reproducible on any machine).
    max_validity_checks: OMPL's budget per plan, counted in validity checks.
    clearance: distance (m) every robot collision geom keeps from every cloud point, the same margin
        the true-geometry planner inflates the obstacles by.
    fallback_clearance: used when the robot already stands closer than `clearance` to a point
        (tracking error, a wall seen late) so a plan can still start from there.
    voxel_size: the observed planner keeps the union of every cloud it received, one point per voxel.
    """

    planner: str = OBSERVED_CLOUD
    m: int | None = None
    plan_time_limit_s: float = 1.0
    max_validity_checks: int = 50_000
    clearance: float = PLANNING_MARGIN
    fallback_clearance: float = 0.005
    voxel_size: float = 0.01
    waypoint_spacing: float = WAYPOINT_SPACING

    def __post_init__(self):
        if self.planner not in CLASSICAL_PLANNERS:
            raise ValueError(f"planner: expected one of {list(CLASSICAL_PLANNERS)}, got {self.planner!r}")
        if self.m is not None and int(self.m) < 1:
            raise ValueError(f"m: expected a positive number of waypoints, got {self.m}")
        if not self.plan_time_limit_s > 0:
            raise ValueError(
                f"plan_time_limit_s: expected a positive number of seconds, got {self.plan_time_limit_s}")
        if not 0 <= self.fallback_clearance <= self.clearance:
            raise ValueError(f"fallback_clearance: expected a value in [0, clearance={self.clearance}], "
                             f"got {self.fallback_clearance}")


class CloudValidityChecker:
    """Joint limits, self- and table collisions, the TCP height band (`PandaKinematics.is_valid`), and
    no cloud point closer than `clearance` to any robot collision geom.

    The robot's geoms are whatever collision geoms the MuJoCo model has (`robot_geom_ids`: capsules or
    convex meshes alike); a k-d tree over the points finds those within a geom's bounding sphere and
    MuJoCo's own `mj_geomDistance` gives the exact distance to each. MuJoCo has no geom-to-point query
    and rebuilding a model per cloud would cost a compile per wrist-camera frame, hence the probe.
    """

    def __init__(self, clearance: float = PLANNING_MARGIN):
        probe = (f'<geom name="{_PROBE_NAME}" type="sphere" size="{_PROBE_RADIUS}" '
                 'contype="0" conaffinity="0" group="5"/>')
        self.kinematics = PandaKinematics(load_panda_scene(extra_worldbody=probe))
        self.model, self.data = self.kinematics.model, self.kinematics.data
        self._probe = self.model.geom(_PROBE_NAME).id
        self._robot_geoms = robot_geom_ids(self.model)
        self.clearance = float(clearance)
        self.points = np.zeros((0, 3))
        self._tree: cKDTree | None = None

    def set_cloud(self, points: np.ndarray) -> None:
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self._tree = cKDTree(self.points) if len(self.points) else None

    def cloud_clear(self) -> bool:
        """Whether the configuration last set in `self.data` keeps `clearance` from every point."""
        if self._tree is None:
            return True
        centres = self.data.geom_xpos[self._robot_geoms]
        reach = self.model.geom_rbound[self._robot_geoms] + self.clearance + _PROBE_RADIUS
        for geom, near in zip(self._robot_geoms, self._tree.query_ball_point(centres, reach), strict=True):
            work.count("point_distances", len(near))
            for index in near:
                self.data.geom_xpos[self._probe] = self.points[index]
                distance = mujoco.mj_geomDistance(self.model, self.data, int(geom), self._probe,
                                                  self.clearance + 1.0, None) + _PROBE_RADIUS
                if distance < self.clearance:
                    return False
        return True

    def is_valid(self, q: np.ndarray) -> bool:
        work.count("cloud_checks")
        return self.kinematics.is_valid(q) and self.cloud_clear()


def tcp_waypoints(kinematics: PandaKinematics, joint_path: np.ndarray,
                  spacing: float = WAYPOINT_SPACING) -> tuple[np.ndarray, np.ndarray]:
    """(TCP poses (K, 9), their indices into `joint_path`): one pose per `spacing` of TCP travel, the
    path's end always included."""
    poses = np.array([kinematics.fk(q) for q in joint_path])
    keep, travelled = [], 0.0
    for k in range(1, len(poses)):
        travelled += float(np.linalg.norm(poses[k, :3] - poses[k - 1, :3]))
        if travelled >= spacing:
            keep.append(k)
            travelled = 0.0
    if not keep or keep[-1] != len(poses) - 1:
        keep.append(len(poses) - 1)
    return poses[keep], np.asarray(keep)


def true_geometry_waypoints(layout: Layout, q_start: np.ndarray, seed: int,
                            config: ClassicalPlannerConfig | None = None) -> np.ndarray | None:
    """TCP waypoints of an RRTConnect path among the layout's obstacles grown by `config.clearance`,
    or None when no path was found within the budget."""
    config = config or ClassicalPlannerConfig(planner=TRUE_GEOMETRY)
    checker = PandaKinematics(build_model(inflated(layout, config.clearance)))

    def is_valid(q: np.ndarray) -> bool:
        work.count("geometry_checks")
        return checker.is_valid(q)

    planner = JointSpacePlanner(is_valid, planner="RRTConnect", max_validity_checks=config.max_validity_checks)
    path = planner.plan(np.asarray(q_start), np.asarray(layout.goal_qpos), seed=seed)
    return None if path is None else tcp_waypoints(checker, path, config.waypoint_spacing)[0]


def _plan_seed() -> int:
    # From torch's generator, which the runner seeds with the episode index: a rerun plans the same paths.
    return int(torch.randint(0, 2**31 - 1, ()).item())


class _WaypointPolicy(nn.Module):
    """What the runner needs of a policy: `reset`, `select_action`, `planned_trajectory` and the plan
    timings, over a list of TCP waypoints emitted one per step and then held. An `nn.Module` without
    parameters because LeRobot's `rollout`, which the runner calls, asserts one."""

    def __init__(self, config: ClassicalPlannerConfig):
        super().__init__()
        self.config = config
        self.first_plan_wall_times: list[float] = []
        self.refinement_wall_times: list[float] = []  # every re-plan after the first
        # What `plan_time_limit_s` is counted on; the latency-charged executor sets its modelled seconds.
        self.planning_clock: Callable[[], float] = time.perf_counter
        self.reset()

    def reset(self) -> None:
        self._waypoints: np.ndarray | None = None
        self._next = 0
        self._plans = 0
        # The latency-charged executor's chunk (`plan_chunk`): targets, one per control period from the
        # call's period, with their joint configurations.
        self._chunk: np.ndarray | None = None
        self._chunk_joints: np.ndarray | None = None

    # The latency-charged executor's interface (`evaluation.realtime`). Each control period it shows the
    # observation (`observe`), asks whether a plan is due given that the committed chunk's target `index`
    # is the one the arm tracks now (`replan_due`), and, when one is, calls `plan_chunk(batch, index,
    # delay)`: targets for this period on, the first `delay` of them what the arm executes until the plan
    # takes effect (the committed prefix), the rest a plan from where that prefix leaves the arm.
    def observe(self, batch: dict, index: int | None) -> None:
        pass

    def replan_due(self, index: int | None) -> bool:
        raise NotImplementedError

    def plan_chunk(self, batch: dict, index: int | None, delay: int) -> np.ndarray:
        raise NotImplementedError

    def _committed_prefix(self, index: int | None, delay: int) -> tuple[np.ndarray, np.ndarray]:
        """(targets (delay, 9), joints (delay, 7)) the arm executes before a plan made now takes effect; a
        chunk that runs out meanwhile holds its last target."""
        if self._chunk is None or index is None or delay == 0:
            return np.zeros((0, POSE_DIM)), np.zeros((0, 7))
        rows = np.minimum(index + np.arange(delay), len(self._chunk) - 1)
        return self._chunk[rows], self._chunk_joints[rows]

    def _record_plan_time(self, seconds: float) -> None:
        (self.refinement_wall_times if self._plans else self.first_plan_wall_times).append(seconds)
        self._plans += 1

    def _emit(self, hold: np.ndarray) -> torch.Tensor:
        if self._waypoints is None:
            target = hold
        else:
            target = self._waypoints[min(self._next, len(self._waypoints) - 1)]
            self._next += 1
        return torch.as_tensor(np.asarray(target, dtype=np.float32)[None])

    def planned_trajectory(self) -> torch.Tensor:
        """(1, K, 9) the waypoints of the current plan not yet emitted (the last one at least)."""
        if self._waypoints is None:
            return torch.zeros(1, 0, POSE_DIM)
        rest = self._waypoints[min(self._next, len(self._waypoints) - 1):]
        return torch.as_tensor(rest, dtype=torch.float32)[None]


class OmplTrueGeometryPolicy(_WaypointPolicy):
    """RRTConnect on the layout's inflated obstacles, planned once per episode from the true joints."""

    def reset(self) -> None:
        super().reset()
        self._scene: tuple[Layout, int] | None = None

    def set_scene(self, layout: Layout, initial_pose: int) -> None:
        """The env's layout and the episode's initial-pose index (the reset info's `initial_pose`)."""
        self._scene = (layout, int(initial_pose))

    def select_action(self, batch: dict) -> torch.Tensor:
        _, goal, _, _ = validate_observation(batch, POSE_DIM)
        if self._scene is None:
            raise RuntimeError("select_action: OMPL (true geometry) needs set_scene(layout, initial_pose) "
                               "after reset")
        if self._plans == 0:
            self._plan_once()
        # Without a path the goal is commanded directly: what a user would do with a failed query.
        return self._emit(goal[0].double().numpy())

    def _plan_once(self) -> None:
        layout, pose = self._scene
        started = time.perf_counter()
        q_start = layout.initial_poses[pose].qpos
        self._waypoints = true_geometry_waypoints(layout, q_start, _plan_seed(), self.config)
        self._record_plan_time(time.perf_counter() - started)

    def replan_due(self, index: int | None) -> bool:
        return self._plans == 0  # it plans once, before anything is committed

    def plan_chunk(self, batch: dict, index: int | None, delay: int) -> np.ndarray:
        """The one plan, from the initial configuration, where the arm holds until it arrives."""
        _, goal, _, _ = validate_observation(batch, POSE_DIM)
        if self._scene is None:
            raise RuntimeError("plan_chunk: OMPL (true geometry) needs set_scene(layout, initial_pose) after reset")
        if self._plans:
            raise RuntimeError("plan_chunk: OMPL (true geometry) plans once per episode, got a second call")
        self._plan_once()
        self._chunk = self._waypoints if self._waypoints is not None else goal.double().numpy()
        self._chunk_joints = np.zeros((len(self._chunk), 7))  # never re-planned from: not needed
        return self._chunk


class OmplOraclePolicy(OmplTrueGeometryPolicy):
    """"OMPL oracle": knows the layout and every obstacle's motion; plans once per episode, in space and time
    (`envs.moving_oracle.plan_space_time`: an RRTConnect path among the static obstacles, then when to move
    along it and when to wait so that no moving obstacle comes within its margin), with the seed the
    layout generator checked it with. Without a schedule it commands the goal, as OMPL (true geometry)
    does without a path. On a static scene it is OMPL (true geometry) with a fixed seed."""

    def select_action(self, batch: dict) -> torch.Tensor:
        from lerobot_cape.envs.moving_oracle import oracle_seed, plan_space_time

        _, goal, _, _ = validate_observation(batch, POSE_DIM)
        if self._scene is None:
            raise RuntimeError("select_action: the OMPL oracle needs set_scene(layout, initial_pose) after reset")
        if self._plans == 0:
            layout, pose = self._scene
            started = time.perf_counter()
            plan = plan_space_time(layout, layout.initial_poses[pose].qpos, oracle_seed(layout, pose),
                                   max_validity_checks=self.config.max_validity_checks,
                                   spacing=self.config.waypoint_spacing)
            self._waypoints = None if plan is None else plan.targets
            self._record_plan_time(time.perf_counter() - started)
        return self._emit(goal[0].double().numpy())

    def plan_chunk(self, batch: dict, index: int | None, delay: int) -> np.ndarray:
        # Its schedule is timed against the obstacles' motion from t = 0; charged a latency it would start late.
        raise ValueError("policy: expected a planner the latency-charged executor supports, got the OMPL oracle "
                         "(its space-time schedule starts at t = 0); run it without latency")


class OmplObservedCloudPolicy(_WaypointPolicy):
    """RRTConnect whose validity check sees only the received point clouds; re-plans whenever the rest of
    the current path comes closer than `clearance` to a newly seen point (and every m waypoints if m is set)."""

    def __init__(self, config: ClassicalPlannerConfig):
        self.checker = CloudValidityChecker(config.clearance)
        super().__init__(config)

    def reset(self) -> None:
        super().reset()
        self._voxels = np.zeros((0, 3), dtype=np.int64)
        self._joint_path: np.ndarray | None = None
        self._waypoint_joints = np.zeros(0, dtype=int)
        self._since_plan = 0
        self._q_goal: np.ndarray | None = None
        self._q_expected = HOME_QPOS.copy()  # the IK seed at the first step: the Panda's ready pose
        self.checker.set_cloud(np.zeros((0, 3)))
        self._map_changed = False
        self._chunk_dense, self._chunk_start = np.zeros(0, dtype=int), 0

    def _observe_cloud(self, cloud: np.ndarray) -> bool:
        """Adds the cloud to the episode's map; whether it brought new voxels."""
        keys = np.floor(cloud / self.config.voxel_size).astype(np.int64)
        merged = np.unique(np.concatenate([self._voxels, keys]), axis=0)
        if len(merged) == len(self._voxels):
            return False
        self._voxels = merged
        self.checker.set_cloud((merged + 0.5) * self.config.voxel_size)
        return True

    def _joints_of(self, pose: np.ndarray, seed: np.ndarray) -> np.ndarray:
        work.count("ik_solves")
        return solve_ik(pose, seed).q

    def _plan(self, q_start: np.ndarray) -> np.ndarray | None:
        planner = JointSpacePlanner(self.checker.is_valid, planner="RRTConnect",
                                    max_validity_checks=self.config.max_validity_checks,
                                    max_time_s=self.config.plan_time_limit_s, clock=self.planning_clock)
        for clearance in (self.config.clearance, self.config.fallback_clearance):
            self.checker.clearance = clearance
            if self.checker.is_valid(q_start) and self.checker.is_valid(self._q_goal):
                path = planner.plan(q_start, self._q_goal, seed=_plan_seed())
                self.checker.clearance = self.config.clearance
                return path
        self.checker.clearance = self.config.clearance
        return None

    def _rest_is_valid(self) -> bool:
        start = self._waypoint_joints[min(self._next, len(self._waypoint_joints) - 1)]
        return path_is_valid(self._joint_path[start:], self.checker.is_valid)

    def select_action(self, batch: dict) -> torch.Tensor:
        state, goal, cloud, mask = validate_observation(batch, POSE_DIM)
        state, goal = state[0].double().numpy(), goal[0].double().numpy()
        new_points = self._observe_cloud(cloud[0][mask[0]].double().numpy())
        q_now = self._joints_of(state, self._q_expected)
        if self._q_goal is None:
            self._q_goal = self._joints_of(goal, q_now)
        travelling = self._waypoints is not None and self._next < len(self._waypoints)
        periodic = self.config.m is not None and self._since_plan >= self.config.m
        due = (self._waypoints is None or (travelling and periodic)
               or (travelling and new_points and not self._rest_is_valid()))
        if due:
            started = time.perf_counter()
            path = self._plan(q_now)
            self._record_plan_time(time.perf_counter() - started)
            self._since_plan = 0
            if path is not None:
                self._joint_path = path
                self._waypoints, self._waypoint_joints = tcp_waypoints(self.checker.kinematics, path,
                                                                       self.config.waypoint_spacing)
                self._next = 0
            elif self._waypoints is not None and not self._rest_is_valid():
                self._waypoints = None  # the old path runs into what was seen: stop and re-plan next step
        if self._waypoints is None:
            self._q_expected = q_now
            return self._emit(state)
        self._q_expected = self._joint_path[self._waypoint_joints[min(self._next, len(self._waypoints) - 1)]]
        self._since_plan += 1
        return self._emit(state)

    # The latency-charged executor's interface (see `_WaypointPolicy`). Each period's cloud joins the map
    # as it arrives (a perception pipeline runs beside the planner, so it is not charged to a call); a plan
    # is due, as in `select_action`, when there is none, when newly seen points touch the rest of the
    # committed path, or every m targets of a plan if m is set.
    def observe(self, batch: dict, index: int | None) -> None:
        state, goal, cloud, mask = validate_observation(batch, POSE_DIM)
        self._state, self._goal = state[0].double().numpy(), goal[0].double().numpy()
        if self._observe_cloud(cloud[0][mask[0]].double().numpy()):
            self._map_changed = True
        if self._chunk is not None and index is not None:  # the IK seed: the target the arm was last sent to
            self._q_expected = self._chunk_joints[min(max(index - 1, 0), len(self._chunk) - 1)]

    def replan_due(self, index: int | None) -> bool:
        if self._chunk is None or self._waypoints is None:
            return True
        if index >= len(self._chunk):  # at the path's end: nothing left to replace
            return False
        if self.config.m is not None and index - self._chunk_start >= self.config.m:
            return True
        if self._map_changed:
            self._map_changed = False
            return not path_is_valid(self._joint_path[self._chunk_dense[index]:], self.checker.is_valid)
        return False

    def plan_chunk(self, batch: dict, index: int | None, delay: int) -> np.ndarray:
        """A plan from where the committed prefix leaves the arm (where it stands when nothing is committed
        or the plan takes effect within this period), behind that prefix. Without a path the committed
        chunk goes on if the rest of it stays clear, else the arm stops at the prefix's end."""
        prefix, prefix_joints = self._committed_prefix(index, delay)
        started = time.perf_counter()
        q_now = self._joints_of(self._state, self._q_expected) if not len(prefix) or self._q_goal is None else None
        if self._q_goal is None:
            self._q_goal = self._joints_of(self._goal, q_now)
        q_start = prefix_joints[-1] if len(prefix) else q_now
        path = self._plan(q_start)
        self._record_plan_time(time.perf_counter() - started)
        self._map_changed = False
        if path is not None:
            self._joint_path = path
            self._waypoints, self._waypoint_joints = tcp_waypoints(self.checker.kinematics, path,
                                                                   self.config.waypoint_spacing)
            self._set_chunk(np.concatenate([prefix, self._waypoints]),
                            np.concatenate([prefix_joints, path[self._waypoint_joints]]),
                            np.r_[np.zeros(len(prefix), dtype=int), self._waypoint_joints], start=len(prefix))
        elif (self._chunk is not None and index is not None and self._waypoints is not None
              and path_is_valid(self._joint_path[self._chunk_dense[min(index, len(self._chunk) - 1)]:],
                                self.checker.is_valid)):
            rest = slice(min(index, len(self._chunk) - 1), None)
            self._set_chunk(self._chunk[rest], self._chunk_joints[rest], self._chunk_dense[rest], start=0)
        else:
            self._waypoints = None  # stop where the prefix leaves the arm; a plan is due again
            hold = prefix[-1:] if len(prefix) else self._state[None]
            self._joint_path = q_start[None]
            self._set_chunk(np.concatenate([prefix, hold]), np.concatenate([prefix_joints, q_start[None]]),
                            np.zeros(len(prefix) + 1, dtype=int), start=len(prefix))
        return self._chunk

    def _set_chunk(self, targets: np.ndarray, joints: np.ndarray, dense: np.ndarray, start: int) -> None:
        """The chunk handed to the executor; `dense[j]`: target j's index into `_joint_path` (the rest of the
        path from there is what new points may invalidate); `start`: where this plan's own targets begin."""
        self._chunk, self._chunk_joints, self._chunk_dense, self._chunk_start = targets, joints, dense, start


def load_classical_policy(overrides: dict, ignored: set[str] = frozenset()):
    """(policy, preprocessor, postprocessor) for a classical planner. The processors are LeRobot's empty
    pipelines: the planners work in metres, so there is nothing to normalise. `ignored` names settings of
    the learned policies a run shares with every job (e.g. guidance), which do not apply here."""
    from lerobot.processor.factory import make_policy_processor_pipelines

    fields = {f.name for f in dataclasses.fields(ClassicalPlannerConfig)}
    unknown = set(overrides) - fields - set(ignored)
    if unknown:
        raise ValueError(
            f"overrides: expected fields of ClassicalPlannerConfig {sorted(fields)}, got {sorted(unknown)}")
    config = ClassicalPlannerConfig(**{k: v for k, v in overrides.items() if k in fields})
    policy_class = {TRUE_GEOMETRY: OmplTrueGeometryPolicy, ORACLE: OmplOraclePolicy}.get(
        config.planner, OmplObservedCloudPolicy)
    policy = policy_class(config)
    preprocessor, postprocessor = make_policy_processor_pipelines(input_steps=[], output_steps=[])
    return policy, preprocessor, postprocessor
