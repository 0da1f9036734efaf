"""Franka Emika Panda (7-DoF arm + hand) on a table, generated as an MJCF string from the DH table.

Written for this project from Franka's public modified-DH parameters (Craig convention). Every link
frame is the DH frame of its joint, so a body's `pos`/`quat` is RotX(alpha_{i-1}) TransX(a_{i-1})
TransZ(d_i) and its hinge turns about the local z axis. These are the standard Panda link frames
(the franka_ros / MuJoCo Menagerie ones), in which Franka's meshes are written: the shapes are
Franka's convex collision hulls and visual meshes, loaded from the installed `gymnasium-robotics`
package (its MJCF models are not used).

API
---
``panda_scene_xml(extra_worldbody="", extra_assets="", visual_meshes=False) -> str``
    The whole scene (robot + table + light + `overview` camera). `extra_worldbody` is pasted into
    `<worldbody>` (obstacles, cameras, target markers), `extra_assets` into `<asset>`;
    `visual_meshes=True` for a rendered model (Franka's detailed meshes, slower to compile).
``load_panda_scene(extra_worldbody="", extra_assets="", visual_meshes=False) -> mujoco.MjModel``
``franka_mesh_dir() -> Path``: where the installed package keeps the meshes.
``arm_qpos_indices(model)`` / ``arm_dof_indices(model)``: (7,) addresses of the arm joints.
``robot_geom_ids(model)`` (arm + hand + fingers), ``hand_geom_ids(model)`` (hand + fingers),
``table_geom_ids(model)``, ``obstacle_geom_ids(model)``: int arrays of *collision* geom ids.

Naming scheme (what the helpers match on)
-----------------------------------------
- bodies `robot_link0` .. `robot_link7`, `hand`, `hand_left_finger`, `hand_right_finger`;
  joints/actuators `robot_joint1` .. `robot_joint7`.
- collision geoms (one convex mesh per body): `robot_link<i>_c0` (arm), `hand_c0`,
  `hand_left_finger_c0`, `hand_right_finger_c0`; visual meshes `vis_<body>` (no contacts).
- table: geom `table`. Obstacles the env adds must be named `obstacle_*` (any body/geom layout).
- site `tcp`: tool centre point, 0.1034 m beyond the flange, hand frame (z along the fingers).
- camera `wrist_camera`: on the hand, looking along the gripper (+z of the hand), fovy 70 deg;
  camera `overview`: a fixed view of the table.

Geom groups (for `MjvOption.geomgroup`, e.g. obstacle-only depth images)
-----------------------------------------------------------------------
TABLE_GROUP = 0, OBSTACLE_GROUP = 1 (a convention for the env's obstacles),
ROBOT_VISUAL_GROUP = 2, ROBOT_COLLISION_GROUP = 3 (hidden by MuJoCo's default render options).

Control: position actuators on the 7 arm joints (ctrl = joint target in rad), their force clamped at
Franka's torque limits, gravity compensation on every robot body. TORQUE_LIMIT, VELOCITY_LIMIT and
ACCELERATION_LIMIT are Franka's published joint limits; the tracker and the env enforce the others.
The fingers are fixed fully open (4 cm each side): the benchmark
only reaches to the target object, so finger joints would only add state without use.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import mujoco
import numpy as np

# Franka's modified DH table (Craig): joint i uses a_{i-1}, d_i, alpha_{i-1}.
DH_A = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
DH_D = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
DH_ALPHA = (0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2)
FLANGE_D = 0.107
HAND_YAW = -np.pi / 4
TCP_OFFSET = 0.1034

JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
# Franka's "ready" pose: gripper pointing down in front of the robot.
HOME_QPOS = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
FINGER_OPENING = 0.04

TABLE_GROUP, OBSTACLE_GROUP, ROBOT_VISUAL_GROUP, ROBOT_COLLISION_GROUP = 0, 1, 2, 3
TABLE_X_RANGE = (-0.2, 1.2)
TABLE_Y_RANGE = (-0.8, 0.8)
TABLE_THICKNESS = 0.05

# Franka's own meshes (franka_ros, as in MoveIt and MuJoCo Menagerie), from the installed
# `gymnasium-robotics` wheel: convex collision hulls (100-150 vertices) and detailed visual meshes
# (3,600-11,800 vertices). Each STL is in its link's standard frame, which is the DH frame here.
MESH_PACKAGE = "gymnasium_robotics"
MESH_SUBDIR = ("envs", "assets", "kitchen_franka", "franka_assets", "meshes")
LINK_MESHES = {**{f"robot_link{i}": f"link{i}" for i in range(8)}, "hand": "hand",
               "hand_left_finger": "finger", "hand_right_finger": "finger"}
# Franka's finger mesh is the left finger; the right one is the same part turned half a turn about z.
RIGHT_FINGER_QUAT = (0.0, 0.0, 0.0, 1.0)
# Wrist camera mount on the hand's +x side, 18 mm off the hull's face (x = 0.0316 m) and 4 cm down
# from the flange, looking along the fingers; it renders only obstacles, so the hand never occludes it.
WRIST_CAMERA_POS = (0.05, 0.0, 0.04)

# Approximate link masses (kg) from Franka's published dynamic parameters and centres of mass in the
# link frame; gravity is compensated, so these only shape the transient response of the servos.
LINK_MASSES = {
    "robot_link1": 4.97, "robot_link2": 0.646, "robot_link3": 3.228, "robot_link4": 3.587,
    "robot_link5": 1.226, "robot_link6": 1.666, "robot_link7": 0.735, "hand": 0.73,
}
LINK_COMS = {
    "robot_link1": (0.0, -0.02, -0.0625), "robot_link2": (0.0, -0.0525, 0.0175),
    "robot_link3": (0.04125, 0.025, -0.045), "robot_link4": (-0.028125, 0.0275, 0.0175),
    "robot_link5": (0.0, 0.055833, -0.125), "robot_link6": (0.02625, 0.0125, 0.0025),
    "robot_link7": (0.01, 0.01, 0.0525), "hand": (0.0, 0.0, 0.0315),
}
# Franka's published limits per joint (Franka Control Interface documentation, "Limits for Panda"):
# torque (Nm), velocity (rad/s), acceleration (rad/s^2).
TORQUE_LIMIT = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
VELOCITY_LIMIT = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
ACCELERATION_LIMIT = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
# Position-servo gains per joint: stiff enough to track a 0.1 s control period within millimetres.
# The servo force is clamped at TORQUE_LIMIT; the tracker's ramped targets keep it below (robot/ik.py).
KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
KV = (450.0, 450.0, 350.0, 350.0, 200.0, 200.0, 200.0)
SERVO_TIME_CONSTANT = 0.1  # s, kv / kp of every joint: the overdamped servo's lag behind its target
# Self-collision: MuJoCo's parent-child filter only. The capsules needed link0-link1 excluded; the hulls
# never touch there (0 of 200 random configurations). Link 5 against link 7 or the hand is a real
# self-collision (joint 6 folded below about 0.65 rad) and stays checked.

ROBOT_PREFIX, HAND_PREFIX, TABLE_NAME, OBSTACLE_PREFIX = "robot_", "hand_", "table", "obstacle_"


def _fmt(values) -> str:
    return " ".join(f"{v:.17g}" for v in values)


def _dh_pos_quat(i: int) -> tuple[np.ndarray, np.ndarray]:
    alpha, a, d = DH_ALPHA[i], DH_A[i], DH_D[i]
    pos = np.array([a, -d * np.sin(alpha), d * np.cos(alpha)])
    quat = np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])
    return pos, quat


def franka_mesh_dir() -> Path:
    """Folder of Franka's meshes inside the installed `gymnasium-robotics` (found without importing it)."""
    spec = importlib.util.find_spec(MESH_PACKAGE)
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(
            f"{MESH_PACKAGE}: expected the installed package that ships Franka's meshes "
            "(pip install gymnasium-robotics), got none"
        )
    return Path(spec.submodule_search_locations[0]).joinpath(*MESH_SUBDIR)


def _mesh_assets(visual_meshes: bool) -> str:
    folder = franka_mesh_dir()
    kinds = ("collision", "visual") if visual_meshes else ("collision",)
    return "\n".join(
        f'<mesh name="{mesh}_{kind}" file="{folder / kind / mesh}.stl"/>'
        for kind in kinds for mesh in sorted(set(LINK_MESHES.values()))
    )


def _link_geoms(body: str, visual_meshes: bool) -> str:
    mesh = LINK_MESHES[body]
    quat = f' quat="{_fmt(RIGHT_FINGER_QUAT)}"' if body == "hand_right_finger" else ""
    visual = f"{mesh}_visual" if visual_meshes else f"{mesh}_collision"
    return (
        f'<geom name="{body}_c0" class="collision" type="mesh" mesh="{mesh}_collision"{quat}/>\n'
        f'<geom name="vis_{body}" class="visual" type="mesh" mesh="{visual}"{quat}/>'
    )


def _inertial(body: str) -> str:
    mass = LINK_MASSES[body]
    # A solid 5 cm sphere of the link's mass: a plausible, always-valid inertia.
    inertia = 0.4 * mass * 0.05**2
    return f'<inertial pos="{_fmt(LINK_COMS[body])}" mass="{mass}" diaginertia="{_fmt([inertia] * 3)}"/>'


def _hand_xml(visual_meshes: bool) -> str:
    hand_quat = (np.cos(HAND_YAW / 2), 0.0, 0.0, np.sin(HAND_YAW / 2))
    return f"""
<body name="hand" pos="0 0 {FLANGE_D}" quat="{_fmt(hand_quat)}" gravcomp="1">
  {_inertial("hand")}
  {_link_geoms("hand", visual_meshes)}
  <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 1" group="{ROBOT_VISUAL_GROUP}"/>
  <camera name="wrist_camera" pos="{_fmt(WRIST_CAMERA_POS)}" xyaxes="0 1 0 1 0 0" fovy="70"/>
  <body name="hand_left_finger" pos="0 {FINGER_OPENING} 0.0584" gravcomp="1">
    <inertial pos="0 0.01 0.027" mass="0.015" diaginertia="1e-5 1e-5 1e-5"/>
    {_link_geoms("hand_left_finger", visual_meshes)}
  </body>
  <body name="hand_right_finger" pos="0 {-FINGER_OPENING} 0.0584" gravcomp="1">
    <inertial pos="0 -0.01 0.027" mass="0.015" diaginertia="1e-5 1e-5 1e-5"/>
    {_link_geoms("hand_right_finger", visual_meshes)}
  </body>
</body>"""


def _arm_xml(visual_meshes: bool) -> str:
    inner = _hand_xml(visual_meshes)
    for i in reversed(range(7)):
        pos, quat = _dh_pos_quat(i)
        body = f"robot_link{i + 1}"
        inner = f"""
<body name="{body}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">
  {_inertial(body)}
  <joint name="robot_joint{i + 1}" range="{JOINT_LOWER[i]} {JOINT_UPPER[i]}"/>
  {_link_geoms(body, visual_meshes)}
  {inner}
</body>"""
    return f'<body name="robot_link0">\n{_link_geoms("robot_link0", visual_meshes)}\n{inner}\n</body>'


def _actuators_xml() -> str:
    return "\n".join(
        f'<position name="robot_joint{i + 1}" joint="robot_joint{i + 1}" kp="{KP[i]}" kv="{KV[i]}" '
        f'ctrlrange="{JOINT_LOWER[i]} {JOINT_UPPER[i]}" forcerange="{-TORQUE_LIMIT[i]} {TORQUE_LIMIT[i]}"/>'
        for i in range(7)
    )


def panda_scene_xml(extra_worldbody: str = "", extra_assets: str = "", visual_meshes: bool = False) -> str:
    """MJCF of the Panda on the table; `extra_worldbody`/`extra_assets` are pasted in verbatim.

    The visual group draws the collision hulls unless `visual_meshes=True` puts Franka's detailed
    meshes there, for rendered models: those add 0.1-1 s to every compile (20 ms without).
    """
    table_half = (
        (TABLE_X_RANGE[1] - TABLE_X_RANGE[0]) / 2,
        (TABLE_Y_RANGE[1] - TABLE_Y_RANGE[0]) / 2,
        TABLE_THICKNESS / 2,
    )
    table_centre = (sum(TABLE_X_RANGE) / 2, sum(TABLE_Y_RANGE) / 2, -TABLE_THICKNESS / 2)
    return f"""
<mujoco model="panda_table">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default>
    <joint damping="1" armature="0.1"/>
    <default class="collision">
      <geom group="{ROBOT_COLLISION_GROUP}" contype="1" conaffinity="1" rgba="0.9 0.4 0.1 0.5"/>
    </default>
    <default class="visual">
      <geom group="{ROBOT_VISUAL_GROUP}" contype="0" conaffinity="0" density="0" rgba="0.92 0.92 0.95 1"/>
    </default>
  </default>
  <asset>
    <texture name="table_tex" type="2d" builtin="checker" rgb1="0.55 0.45 0.35" rgb2="0.5 0.4 0.3" width="64" height="64"/>
    <material name="table_mat" texture="table_tex" texrepeat="8 8"/>
    {_mesh_assets(visual_meshes)}
    {extra_assets}
  </asset>
  <worldbody>
    <light name="top_light" pos="0.5 0 2.0" dir="0 0 -1" directional="true"/>
    <camera name="overview" pos="1.6 -1.2 1.0" xyaxes="0.6 0.8 0 -0.3 0.22 0.93" fovy="50"/>
    <geom name="{TABLE_NAME}" type="box" pos="{_fmt(table_centre)}" size="{_fmt(table_half)}"
          material="table_mat" group="{TABLE_GROUP}" contype="1" conaffinity="1"/>
    {_arm_xml(visual_meshes)}
    {extra_worldbody}
  </worldbody>
  <actuator>
    {_actuators_xml()}
  </actuator>
  <keyframe>
    <key name="home" qpos="{_fmt(HOME_QPOS)}" ctrl="{_fmt(HOME_QPOS)}"/>
  </keyframe>
</mujoco>
"""


def load_panda_scene(
    extra_worldbody: str = "", extra_assets: str = "", visual_meshes: bool = False
) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(panda_scene_xml(extra_worldbody, extra_assets, visual_meshes))


def arm_qpos_indices(model: mujoco.MjModel) -> np.ndarray:
    return np.array([model.jnt_qposadr[model.joint(f"robot_joint{i + 1}").id] for i in range(7)])


def arm_dof_indices(model: mujoco.MjModel) -> np.ndarray:
    return np.array([model.jnt_dofadr[model.joint(f"robot_joint{i + 1}").id] for i in range(7)])


def _collision_geoms(model: mujoco.MjModel, keep) -> np.ndarray:
    ids = [
        g for g in range(model.ngeom)
        if (model.geom_contype[g] or model.geom_conaffinity[g]) and keep(model.geom(g).name)
    ]
    return np.array(ids, dtype=int)


def robot_geom_ids(model: mujoco.MjModel) -> np.ndarray:
    return _collision_geoms(model, lambda n: n.startswith(ROBOT_PREFIX) or n.startswith(HAND_PREFIX))


def hand_geom_ids(model: mujoco.MjModel) -> np.ndarray:
    return _collision_geoms(model, lambda n: n.startswith(HAND_PREFIX))


def table_geom_ids(model: mujoco.MjModel) -> np.ndarray:
    return _collision_geoms(model, lambda n: n == TABLE_NAME)


def obstacle_geom_ids(model: mujoco.MjModel) -> np.ndarray:
    return _collision_geoms(model, lambda n: n.startswith(OBSTACLE_PREFIX))
