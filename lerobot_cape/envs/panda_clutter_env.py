"""The Franka Panda clutter benchmark as a Gymnasium environment.

One step = one absolute 9-D TCP target (position + 6-D rotation, world frame). Inverse kinematics
(mink, `robot/ik.py`) turns it into joint position targets, and the joint position servos track
them over the 0.1 s control period (50 physics steps of 2 ms), so the TCP moves as a real arm's
would, tracking error included. Contacts are checked after every physics step.

Outcomes (info["outcome"], also the per-episode record of `metrics.RecordEpisodeMetrics`):
- "success": the TCP is within `goal_position_tolerance` (default 0.03 m) of the goal position and
  within `goal_orientation_tolerance` (default 20 deg, geodesic angle) of the goal orientation,
  with no collision so far. The episode terminates.
- "collision": any contact between a robot geom (arm, hand, fingers) and an obstacle geom at any
  physics step. The episode terminates. `hand_collision` says whether the hand or fingers touched,
  `collision_obstacles` which obstacles the first contact touched (layout indices, a moving scene's moving
  obstacles after its static ones) and `moving_collision` whether one of them moves.
- "not_completed": truncated at `max_episode_steps` without either.
- "running": the episode is still going.
Reward: 1.0 on the step that succeeds, else 0.0. Success is checked at the end of each control step.
info["min_clearance"]: the smallest signed robot-obstacle distance of the episode so far (m; the
distance at every control step, the contact depth of any physics step; capped at 0.5 m).

Observations: `agent_pos` (9) TCP pose, `goal` (9) goal TCP pose, `point_cloud` (P, 3) world-frame
metres and `point_cloud_mask` (P,), 1 = real point, 0 = padding (zero rows after the real ones),
`joint_positions` (7) the arm's joint angles (rad; what full-body guidance places the links from).
- full regime: P points uniform over the exposed surfaces (all but the bottom face on the table) of
  every obstacle, drawn at reset from `np_random` (the obstacles do not move).
- wrist regime: every control step, the wrist camera's depth image (obstacle geom group only, so
  the robot, the table and the target never appear) is back-projected with the camera's fovy and
  added to the episode's cloud, one point per `voxel_size` voxel; above P points a random subset.
The target object is the goal, not an obstacle: it has no contacts and is in neither cloud.

Targets IK cannot reach (outside the workspace) are tracked best-effort, never refused:
info["ik_unreachable"] flags the step when the IK solution leaves the TCP more than
`IK_UNREACHABLE_POSITION` (1 cm) or `IK_UNREACHABLE_ROTATION` (0.1 rad) from the target, and the
episode's record counts such steps. Separately, info["torque_limited"] / ["velocity_limited"] /
["acceleration_limited"] flag a step that Franka's joint limits slowed (panda_model.TORQUE_LIMIT,
...): a servo force at its clamp, a joint held at its velocity limit, or servo targets the tracker
shortened to respect the velocity or acceleration limit; the episode's record counts each.

Per-episode records (and the metrics file) are bookkeeping, not simulation: `metrics.RecordEpisodeMetrics`
wraps this env for them, and the `panda_clutter` env config applies it.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from lerobot_cape.constants import (
    ENV_GOAL,
    ENV_JOINTS,
    ENV_POINT_CLOUD,
    ENV_POINT_CLOUD_MASK,
    ENV_POINT_CLOUD_VELOCITY,
    ENV_STATE,
    POSE_DIM,
    TASK_DESCRIPTION,
)
from lerobot_cape.envs import scenes
from lerobot_cape.envs.cameras import WRIST_CAMERA, SceneCamera, SceneDepthCamera, WristDepthCamera
from lerobot_cape.envs.contacts import ContactMonitor
from lerobot_cape.envs.layouts import get_layout
from lerobot_cape.envs.mjcf import SCENE_CAMERA, TARGET_NAME, build_model
from lerobot_cape.envs.moving_obstacles import MOVING_VOXEL_MAX_AGE, MovingObstacleDriver, MovingSurfaceCloud
from lerobot_cape.envs.point_cloud import VoxelCloud, sample_obstacle_surfaces
from lerobot_cape.envs.scenes import (
    MOVING_SCENE_NAMES,
    N_EPISODES,
    REGIMES,
    SCENES,
    Layout,
    benchmark_episode,
)
from lerobot_cape.perception import DepthPointCloud, KeepOutBox, RobotBodyFilter, TablePlane, TimedVoxelCloud
from lerobot_cape.perception.voxels import fixed_size_cloud_and_velocities
from lerobot_cape.robot.ik import IKResult, TcpTargetTracker, TrackedStep
from lerobot_cape.robot.panda_model import (
    JOINT_LOWER,
    JOINT_UPPER,
    TORQUE_LIMIT,
    VELOCITY_LIMIT,
    arm_dof_indices,
    arm_qpos_indices,
)
from lerobot_cape.rotations import degenerate_rot6d, pose_from_position_matrix, rotation_angle_between

CONTROL_PERIOD = 0.1  # s, one env step
LIMITS = ("torque", "velocity", "acceleration")  # info["<limit>_limited"], records' "<limit>_limited_steps"
IK_UNREACHABLE_POSITION = 0.01  # m
IK_UNREACHABLE_ROTATION = 0.1  # rad
# The depth-rendered robot hulls and table back-project to within 0.01 mm of the hulls / the plane (see
# SceneDepthCamera), so 1 mm removes them and keeps every obstacle point farther than 1 mm from both.
DEPTH_SEGMENTATION_MARGIN = 0.001  # m
# Generous bounds on anything in the scene (the table spans x in [-0.2, 1.2], y in [-0.8, 0.8]).
_POSITION_LOW, _POSITION_HIGH = np.array([-2.0, -2.0, -1.0]), np.array([2.0, 2.0, 2.0])
# Where an action may point without being off the table; targets outside are still accepted.
_ACTION_LOW = np.concatenate([[-0.2, -0.8, 0.0], -np.ones(6)]).astype(np.float32)
_ACTION_HIGH = np.concatenate([[1.2, 0.8, 1.0], np.ones(6)]).astype(np.float32)


def _is_positive_int(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | np.integer) and value >= 1


def require_positive_int(name: str, value) -> None:
    """An int >= 1 (a bool, a float such as 2.5 or a string is refused rather than truncated)."""
    if not _is_positive_int(value):
        raise ValueError(f"{name}: expected a positive int, got {value!r}")


def require_positive_number(name: str, value) -> None:
    """A finite real number > 0; NaN, inf, a bool or a string is refused (0 would make the cloud empty or
    success impossible)."""
    valid = isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)
    if not (valid and np.isfinite(value) and value > 0):
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")


def _pose_space(low_position: np.ndarray, high_position: np.ndarray) -> spaces.Box:
    low = np.concatenate([low_position, -np.ones(6)]).astype(np.float32)
    high = np.concatenate([high_position, np.ones(6)]).astype(np.float32)
    return spaces.Box(low, high, dtype=np.float32)


class PandaClutterEnv(gym.Env):
    """Reach the target object through clutter without touching any obstacle.

    Args:
        scene: "concept" (Env1), "easy" (Env2), "medium" (Env3), "hard" (Env4), "wall", or a moving scene,
            "crossing" or "late" (Env3 plus moving obstacles, moving_obstacles.py).
        regime: "full" (points on every obstacle surface) or "wrist" (what the wrist depth camera
            has seen so far in the episode).
        max_episode_steps: horizon in control steps (0.1 s each).
        point_cloud_size: P, rows of `point_cloud` / `point_cloud_mask`.
        render_mode: None or "rgb_array" (`render()` -> (render_height, render_width, 3) uint8).
        goal_position_tolerance / goal_orientation_tolerance: success thresholds (m / rad).
        wrist_camera_size: (height, width) of the wrist depth image; wrist_max_depth: its range (m).
        voxel_size: the accumulated wrist cloud keeps one point per voxel of this size (m).
        layout_split: "eval" or "validation" layouts; None: $CAPE_LAYOUT_SPLIT, else "eval".
        wrist_segmentation: "robot_model" (default) renders everything a real camera sees and removes the
            table plane, the target object's box and the robot's body with `lerobot_cape.perception`, as for
            a real camera; "render" draws the obstacles alone (perfect segmentation, the earlier behaviour).
        front_camera: the wrist regime also adds the fixed front camera's depth (`front_camera_size`, the
            scene camera's view) every step, like the paper's real front + wrist setup; "robot_model" only.
        voxel_max_age: wrist regime: the accumulated cloud drops voxels no frame has seen for this long (s,
            `lerobot_cape.perception.TimedVoxelCloud`); None: MOVING_VOXEL_MAX_AGE in the moving scenes
            (crossing, late), no limit in the static ones.
        point_cloud_velocity: also observe `point_cloud_velocity` (P, 3), the velocity of each cloud row as the
            wrist camera's successive frames show it (`lerobot_cape.perception.part_motion`), zero where none
            is seen; the cloud itself is unchanged. Wrist regime with a `voxel_max_age` and "robot_model" only
            (the full regime's rows are tracked points, from which a policy reads velocities itself).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / CONTROL_PERIOD))}

    def __init__(
        self,
        scene: str = "easy",
        regime: str = "full",
        max_episode_steps: int = 200,
        point_cloud_size: int = 2048,
        render_mode: str | None = None,
        render_height: int = 480,
        render_width: int = 640,
        goal_position_tolerance: float = 0.03,
        goal_orientation_tolerance: float = float(np.deg2rad(20.0)),
        wrist_camera_size: tuple[int, int] = (96, 96),
        wrist_max_depth: float = 1.5,
        voxel_size: float = 0.01,
        layout_split: str | None = None,
        wrist_segmentation: str = "robot_model",
        front_camera: bool = False,
        front_camera_size: tuple[int, int] = (240, 320),
        voxel_max_age: float | None = None,
        point_cloud_velocity: bool = False,
    ):
        if scene not in SCENES:
            raise ValueError(f"scene: expected one of {list(SCENES)}, got {scene!r}")
        if regime not in REGIMES:
            raise ValueError(f"regime: expected one of {list(REGIMES)}, got {regime!r}")
        if render_mode not in (None, "rgb_array"):
            raise gym.error.UnsupportedMode(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        for name, value in (("max_episode_steps", max_episode_steps), ("point_cloud_size", point_cloud_size),
                            ("render_height", render_height), ("render_width", render_width)):
            require_positive_int(name, value)
        for name, size in (("wrist_camera_size", wrist_camera_size), ("front_camera_size", front_camera_size)):
            sides = tuple(size) if isinstance(size, tuple | list) else ()
            if len(sides) != 2 or not all(_is_positive_int(side) for side in sides):
                raise ValueError(f"{name}: expected (height, width), two positive ints, got {size!r}")
        for name, value in (("wrist_max_depth", wrist_max_depth), ("voxel_size", voxel_size),
                            ("goal_position_tolerance", goal_position_tolerance),
                            ("goal_orientation_tolerance", goal_orientation_tolerance)):
            require_positive_number(name, value)
        self.scene, self.regime = scene, regime
        self.layout_split = scenes.layout_split(layout_split)
        self.task = f"{scene}_{regime}"
        self.task_description = TASK_DESCRIPTION
        self._max_episode_steps = int(max_episode_steps)
        self.point_cloud_size = int(point_cloud_size)
        self.render_mode = render_mode
        self.render_size = (int(render_height), int(render_width))
        self.goal_position_tolerance = float(goal_position_tolerance)
        self.goal_orientation_tolerance = float(goal_orientation_tolerance)
        self.wrist_camera_size = tuple(int(v) for v in wrist_camera_size)
        self.wrist_max_depth = float(wrist_max_depth)
        self.voxel_size = float(voxel_size)
        # Wrist regime: seconds a voxel no frame sees again is kept (TimedVoxelCloud); None: for ever in
        # the static scenes, MOVING_VOXEL_MAX_AGE in the moving ones.
        if voxel_max_age is None and scene in MOVING_SCENE_NAMES:
            voxel_max_age = MOVING_VOXEL_MAX_AGE
        if voxel_max_age is not None:
            require_positive_number("voxel_max_age", voxel_max_age)
        self.voxel_max_age = None if voxel_max_age is None else float(voxel_max_age)
        if wrist_segmentation not in ("robot_model", "render"):
            raise ValueError(f"wrist_segmentation: expected 'robot_model' or 'render', got {wrist_segmentation!r}")
        if front_camera and (regime != "wrist" or wrist_segmentation != "robot_model"):
            raise ValueError(
                f"front_camera: expected the wrist regime with wrist_segmentation='robot_model', got regime "
                f"{regime!r}, wrist_segmentation {wrist_segmentation!r}"
            )
        if not isinstance(point_cloud_velocity, bool):
            raise ValueError(f"point_cloud_velocity: expected true or false, got {point_cloud_velocity!r}")
        if point_cloud_velocity and (regime != "wrist" or self.voxel_max_age is None
                                     or wrist_segmentation != "robot_model"):
            raise ValueError(
                "point_cloud_velocity: expected the wrist regime with a voxel_max_age (a moving scene's, or given) "
                f"and wrist_segmentation='robot_model', got regime {regime!r}, voxel_max_age {self.voxel_max_age!r}, "
                f"wrist_segmentation {wrist_segmentation!r}"
            )
        self.point_cloud_velocity = point_cloud_velocity
        self.wrist_segmentation, self.front_camera = wrist_segmentation, bool(front_camera)
        self.front_camera_size = tuple(int(v) for v in front_camera_size)

        p = self.point_cloud_size
        self.observation_space = spaces.Dict(
            {
                ENV_STATE: _pose_space(_POSITION_LOW, _POSITION_HIGH),
                ENV_GOAL: _pose_space(_POSITION_LOW, _POSITION_HIGH),
                ENV_POINT_CLOUD: spaces.Box(
                    np.tile(_POSITION_LOW, (p, 1)).astype(np.float32),
                    np.tile(_POSITION_HIGH, (p, 1)).astype(np.float32),
                    dtype=np.float32,
                ),
                ENV_POINT_CLOUD_MASK: spaces.Box(0.0, 1.0, shape=(p,), dtype=np.float32),
                ENV_JOINTS: spaces.Box(JOINT_LOWER.astype(np.float32), JOINT_UPPER.astype(np.float32),
                                       dtype=np.float32),
                **({ENV_POINT_CLOUD_VELOCITY: spaces.Box(-np.inf, np.inf, shape=(p, 3), dtype=np.float32)}
                   if point_cloud_velocity else {}),
            }
        )
        self.action_space = spaces.Box(_ACTION_LOW, _ACTION_HIGH, dtype=np.float32)

        self._tracker = TcpTargetTracker(control_period=CONTROL_PERIOD)
        self.layout: Layout | None = None
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._wrist_camera: WristDepthCamera | None = None
        self._depth_cameras: dict[str, SceneDepthCamera] = {}
        self._scene_camera: SceneCamera | None = None
        self._episode: dict | None = None
        self._takeover: tuple[int, np.ndarray | None] | None = None  # set by take_over_at, for one step

    # --- simulation -------------------------------------------------------------------------

    def _load_layout(self, layout: Layout) -> None:
        """Builds the layout's model (a few ms) and the cameras that belong to it."""
        self._close_cameras()
        self.layout = layout
        # The offscreen buffer holds the largest frame rendered: videos' or the front depth camera's.
        buffer = tuple(max(pair) for pair in zip(self.render_size, self.front_camera_size, strict=True))
        self.model = build_model(layout, buffer, visual_meshes=self.render_mode is not None)
        self.data = mujoco.MjData(self.model)
        self._qpos_indices = arm_qpos_indices(self.model)
        self._dof_indices = arm_dof_indices(self.model)
        self._tcp_site = self.model.site("tcp").id
        self._contacts = ContactMonitor(self.model)
        self._substeps = int(round(CONTROL_PERIOD / self.model.opt.timestep))
        self._movers = MovingObstacleDriver(self.model, layout) if layout.moving else None

    def _tcp_pose(self) -> np.ndarray:
        return pose_from_position_matrix(
            self.data.site_xpos[self._tcp_site], self.data.site_xmat[self._tcp_site].reshape(3, 3)
        )

    def _physics(self, tracked: TrackedStep) -> tuple[float, bool, bool, bool]:
        """One control period along the tracker's joint trajectory: (deepest robot-obstacle contact
        distance, +inf if none; whether the hand was in contact; whether a servo hit its torque limit;
        whether a joint's velocity had to be held at its limit) over every physics step of it."""
        deepest, hand, torque_hit, velocity_hit = np.inf, False, False, False
        for control in tracked.controls:
            self.data.ctrl[:] = control
            if self._movers is not None:
                self._movers.apply(self.data)  # where the moving obstacles are at this step's time
            mujoco.mj_step(self.model, self.data)
            torque_hit |= bool(np.any(np.abs(self.data.actuator_force) >= TORQUE_LIMIT - 1e-9))
            # MuJoCo has no joint velocity limit: the joint speed is held at Franka's, as the real
            # controller's limits would, when a contact or the servo would push it beyond.
            velocity = self.data.qvel[self._dof_indices]
            if np.any(np.abs(velocity) > VELOCITY_LIMIT):
                self.data.qvel[self._dof_indices] = np.clip(velocity, -VELOCITY_LIMIT, VELOCITY_LIMIT)
                velocity_hit = True
            # mj_step's contacts belong to the state it started from; the final state is checked below.
            distance, hand_hit = self._contacts.robot_obstacle_contact(self.data)
            self._note_first_contact(distance)
            deepest, hand = min(deepest, distance), hand or hand_hit
        if self._movers is not None:
            self._movers.apply(self.data)
        mujoco.mj_forward(self.model, self.data)
        distance, hand_hit = self._contacts.robot_obstacle_contact(self.data)
        self._note_first_contact(distance)
        return min(deepest, distance), hand or hand_hit, torque_hit, velocity_hit

    def _note_first_contact(self, distance: float) -> None:
        """Which obstacles the episode's first robot-obstacle contact touched (the collision's)."""
        if distance < np.inf and not self._episode["collision_obstacles"]:
            self._episode["collision_obstacles"] = list(self._contacts.touched_obstacles(self.data))

    # --- observation ------------------------------------------------------------------------

    def _wrist_cloud(self) -> VoxelCloud | DepthPointCloud:
        """An empty cloud for the wrist regime's episode, fed by `_wrist_view`."""
        if self.wrist_segmentation == "render":
            if self.voxel_max_age is not None:
                return TimedVoxelCloud(self.voxel_size, self.voxel_max_age)
            return VoxelCloud(self.voxel_size)
        if self._depth_cameras:
            self._depth_cloud.reset()
            return self._depth_cloud
        self._depth_cameras[WRIST_CAMERA] = SceneDepthCamera(
            self.model, WRIST_CAMERA, *self.wrist_camera_size, max_depth=self.wrist_max_depth
        )
        if self.front_camera:
            # The scene camera is about 2.3 m from the table's far corner.
            self._depth_cameras[SCENE_CAMERA] = SceneDepthCamera(
                self.model, SCENE_CAMERA, *self.front_camera_size, max_depth=2.5
            )
        target = self.model.geom(TARGET_NAME).id
        joints = [f"robot_joint{i + 1}" for i in range(len(self._qpos_indices))]
        # Built once per layout (the robot filter's convex hulls): the cameras are closed with the layout.
        self._depth_cloud = DepthPointCloud(
            [camera.spec for camera in self._depth_cameras.values()],
            voxel_size=self.voxel_size,
            table_plane=TablePlane(margin=DEPTH_SEGMENTATION_MARGIN),
            keep_out=(
                KeepOutBox(
                    tuple(self.model.geom_pos[target]),
                    tuple(self.model.geom_size[target]),
                    margin=DEPTH_SEGMENTATION_MARGIN,
                ),
            ),
            robot=RobotBodyFilter(self.model, joints, margin=DEPTH_SEGMENTATION_MARGIN),
            max_age=self.voxel_max_age,
            point_motion=self.point_cloud_velocity,
        )
        return self._depth_cloud

    def _wrist_view(self) -> None:
        if self.wrist_segmentation == "render":
            if self._wrist_camera is None:
                self._wrist_camera = WristDepthCamera(
                    self.model, *self.wrist_camera_size, max_depth=self.wrist_max_depth
                )
            self._seen.add(self._wrist_camera.world_points(self.data), time=self.data.time)
            return
        joints = self.data.qpos[self._qpos_indices]
        for name, camera in self._depth_cameras.items():
            self._seen.add_frame(name, camera.render(self.data), joints, camera.pose(self.data), time=self.data.time)

    def _observation(self) -> dict[str, np.ndarray]:
        points = self._full_cloud if self.regime == "full" else self._seen.points
        if self.regime == "full" and self._moving_cloud is not None:
            points = self._moving_cloud.points(self.data.time)
        velocities = self._seen.velocities if self.point_cloud_velocity else None
        # The same rows as without velocities, for the same generator state.
        cloud, mask, velocities = fixed_size_cloud_and_velocities(points, velocities, self.point_cloud_size,
                                                                  self.np_random)
        return {
            ENV_STATE: self._tcp_pose().astype(np.float32),
            ENV_GOAL: np.asarray(self.layout.goal_pose, dtype=np.float32),
            ENV_POINT_CLOUD: cloud,
            ENV_POINT_CLOUD_MASK: mask,
            ENV_JOINTS: self.data.qpos[self._qpos_indices].astype(np.float32),
            **({ENV_POINT_CLOUD_VELOCITY: velocities} if self.point_cloud_velocity else {}),
        }

    def _info(self, ik_unreachable: bool = False, limited: dict[str, bool] | None = None) -> dict:
        episode = self._episode
        limited = limited or {}
        return {
            "is_success": episode["outcome"] == "success",
            "collision": episode["collision"],
            "hand_collision": episode["hand_collision"],
            # The first contact's obstacles (layout indices, moving ones after the static ones) and whether one moves.
            "collision_obstacles": list(episode["collision_obstacles"]),
            "moving_collision": any(i >= len(self.layout.obstacles) for i in episode["collision_obstacles"]),
            "outcome": episode["outcome"],
            "min_clearance": episode["min_clearance"],
            "ik_unreachable": bool(ik_unreachable),
            **{f"{limit}_limited": bool(limited.get(limit, False)) for limit in LIMITS},
            "layout": self.layout.index,
            "initial_pose": episode["initial_pose"],
        }

    # --- Gymnasium API ----------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """`seed=k` plays benchmark episode k % 100 (layout (k // 5) % 20, initial pose k % 5).

        Without a seed, the episode is drawn from `np_random`.
        """
        super().reset(seed=seed)
        episode = int(seed) % N_EPISODES if seed is not None else int(self.np_random.integers(N_EPISODES))
        layout_index, pose_index = benchmark_episode(episode)
        layout = get_layout(self.scene, layout_index, self.layout_split)
        if layout is not self.layout:
            self._load_layout(layout)
        initial = layout.initial_poses[pose_index]
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qpos_indices] = initial.qpos
        self.data.ctrl[:] = initial.qpos
        if self._movers is not None:
            self._movers.apply(self.data)
        mujoco.mj_forward(self.model, self.data)
        self._tracker.reset(initial.qpos)
        self._takeover = None

        # With moving obstacles the full cloud is drawn over static and moving surfaces together.
        self._moving_cloud = (
            MovingSurfaceCloud(layout, self.point_cloud_size, self.np_random)
            if self.regime == "full" and layout.moving
            else None
        )
        self._full_cloud = (
            sample_obstacle_surfaces(layout.obstacles, self.point_cloud_size, self.np_random)
            if self.regime == "full" and not layout.moving
            else None
        )
        self._seen = self._wrist_cloud() if self.regime == "wrist" else VoxelCloud(self.voxel_size)
        if self.regime == "wrist":
            self._wrist_view()
        self._episode = {
            "initial_pose": pose_index,
            "steps": 0,
            "outcome": "running",
            "collision": False,
            "hand_collision": False,
            "collision_obstacles": [],
            "min_clearance": self._contacts.clearance(self.data),
        }
        return self._observation(), self._info()

    def step(self, action):
        if self._episode is None:
            raise gym.error.ResetNeeded("step: expected a reset() first, got step() before any reset()")
        target = self._check_action(action)
        episode = self._episode
        takeover, self._takeover = self._takeover, None
        if takeover is None:
            q_current = self.data.qpos[self._qpos_indices].copy()
            tracked = self._tracker.track(q_current, target, self.data.qvel[self._dof_indices])
            ik = tracked.ik
            unreachable = ik.position_error > IK_UNREACHABLE_POSITION or ik.rotation_error > IK_UNREACHABLE_ROTATION

            contact_distance, hand, torque_hit, velocity_hit = self._physics(tracked)
            limited = {
                "torque": torque_hit,
                "velocity": tracked.velocity_limited or velocity_hit,
                "acceleration": tracked.acceleration_limited,
            }
        else:
            contact_distance, hand, unreachable, limited, held = self._period_with_takeover(target, *takeover)

        episode["steps"] += 1
        episode["collision"] = episode["collision"] or contact_distance < np.inf
        episode["hand_collision"] = episode["hand_collision"] or hand
        # A contact between control steps counts even when the arm is clear again at the step's end.
        clearance = min(self._contacts.clearance(self.data), contact_distance)
        episode["min_clearance"] = min(episode["min_clearance"], clearance)
        if self.regime == "wrist":
            self._wrist_view()

        reward = 0.0
        if episode["collision"]:
            episode["outcome"] = "collision"
        elif self._at_goal():
            episode["outcome"] = "success"
            reward = 1.0
        terminated = episode["outcome"] in ("success", "collision")
        truncated = not terminated and episode["steps"] >= self._max_episode_steps
        if truncated:
            episode["outcome"] = "not_completed"
        observation, info = self._observation(), self._info(unreachable, limited)
        if takeover is not None:
            info["held_s"] = held
        return observation, reward, terminated, truncated, info

    def take_over_at(self, physics_step: int, before=None) -> None:
        """Makes the next `step(action)` a control period in which `action` takes over part-way through.

        `before` (a 9-D TCP target, like an action; None: the arm holds still, its servo targets kept where
        they are, slowed within Franka's limits if it was moving) is tracked for the period's first
        `physics_step` physics steps (2 ms each), `action` for the rest, aiming, as every target does, at
        the period's end from where the arm is when it takes over. `physics_step` = the period's physics
        steps (50): `action` does not act in this period. That step's info adds "held_s", the seconds
        of it the arm held. For an executor that charges planning time (`evaluation.realtime`); without
        this call, `step` is unchanged.
        """
        if self._episode is None:
            raise gym.error.ResetNeeded("take_over_at: expected a reset() first, got take_over_at() before any reset()")
        substeps = self._substeps
        if isinstance(physics_step, bool) or not isinstance(physics_step, int | np.integer) or not (
            0 <= physics_step <= substeps
        ):
            raise ValueError(f"physics_step: expected an int in [0, {substeps}], got {physics_step!r}")
        self._takeover = (int(physics_step), None if before is None else self._check_action(before))

    def _period_with_takeover(self, target: np.ndarray, at: int, before: np.ndarray | None):
        """One control period: `before` (None: hold) for its first `at` physics steps, `target` for the rest.
        (deepest contact distance, hand contact, IK unreachable, limited flags, seconds held)."""
        deepest, hand, unreachable, held = np.inf, False, False, 0.0
        limited = dict.fromkeys(LIMITS, False)
        limiter = self._tracker.limiter
        for start, end, goal in ((0, at, before), (at, self._substeps, target)):
            if end == start:
                continue
            # The target is reached at the period's end, over the physics steps left of it.
            remaining = self._substeps - start
            q_current = self.data.qpos[self._qpos_indices].copy()
            velocity = self.data.qvel[self._dof_indices]
            if goal is None:
                controls, velocity_limited, acceleration_limited = limiter.advance(limiter.control, velocity, remaining)
                tracked = TrackedStep(IKResult(limiter.control.copy(), 0.0, 0.0, True), controls,
                                      velocity_limited, acceleration_limited)
                held += (end - start) * float(self.model.opt.timestep)
            else:
                tracked = self._tracker.track(q_current, goal, velocity, remaining)
                ik = tracked.ik
                unreachable |= ik.position_error > IK_UNREACHABLE_POSITION or ik.rotation_error > IK_UNREACHABLE_ROTATION
            # Only the segment's share of the ramp runs: the next segment ramps on from where it stopped.
            tracked = dataclasses.replace(tracked, controls=tracked.controls[: end - start])
            limiter.control = tracked.controls[-1].copy()
            distance, hand_hit, torque_hit, velocity_hit = self._physics(tracked)
            deepest, hand = min(deepest, distance), hand or hand_hit
            limited["torque"] |= torque_hit
            limited["velocity"] |= tracked.velocity_limited or velocity_hit
            limited["acceleration"] |= tracked.acceleration_limited
        return deepest, hand, unreachable, limited, held

    def render(self):
        if self.render_mode != "rgb_array":
            raise gym.error.UnsupportedMode(
                f"render_mode: expected 'rgb_array' for render(), got {self.render_mode!r} (the env's)"
            )
        if self.data is None:
            raise gym.error.ResetNeeded("render: expected a reset() first, got render() before any reset()")
        if self._scene_camera is None:
            self._scene_camera = SceneCamera(self.model, *self.render_size)
        return self._scene_camera.render(self.data)

    def close(self):
        self._close_cameras()

    # --- helpers ----------------------------------------------------------------------------

    def _check_action(self, action) -> np.ndarray:
        target = np.asarray(action, dtype=np.float64)
        if target.shape != (POSE_DIM,):
            raise ValueError(
                f"action: expected a 9-D TCP pose (position + 6-D rotation) of shape (9,), got shape {target.shape}"
            )
        if not np.all(np.isfinite(target)):
            raise ValueError(f"action: expected finite values, got {target.tolist()}")
        if degenerate_rot6d(target[3:]):
            raise ValueError(
                f"action: the 6-D rotation needs two non-zero, non-parallel columns, got {target[3:].tolist()}"
            )
        return target

    def _at_goal(self) -> bool:
        pose = self._tcp_pose()
        goal = np.asarray(self.layout.goal_pose)
        position_error = np.linalg.norm(pose[:3] - goal[:3])
        rotation_error = float(rotation_angle_between(pose[3:], goal[3:]))
        return position_error <= self.goal_position_tolerance and rotation_error <= self.goal_orientation_tolerance

    def _close_cameras(self) -> None:
        for camera in (self._wrist_camera, self._scene_camera, *self._depth_cameras.values()):
            if camera is not None:
                camera.close()
        self._wrist_camera = self._scene_camera = None
        self._depth_cameras = {}
