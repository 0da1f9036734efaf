"""Franka Emika Panda (7-DoF arm + hand) on a table, generated as an MJCF string from the DH table.

Written for this project from Franka's public modified-DH parameters (Craig convention); no model
file is copied. Every link frame is the DH frame of its joint, so a body's `pos`/`quat` is
RotX(alpha_{i-1}) TransX(a_{i-1}) TransZ(d_i) and its hinge turns about the local z axis.

API
---
``panda_scene_xml(extra_worldbody="", extra_assets="") -> str``
    The whole scene (robot + table + light + `overview` camera). `extra_worldbody` is pasted into
    `<worldbody>` (obstacles, cameras, target markers), `extra_assets` into `<asset>`.
``load_panda_scene(extra_worldbody="", extra_assets="") -> mujoco.MjModel``
``arm_qpos_indices(model)`` / ``arm_dof_indices(model)``: (7,) addresses of the arm joints.
``robot_geom_ids(model)`` (arm + hand + fingers), ``hand_geom_ids(model)`` (hand + fingers),
``table_geom_ids(model)``, ``obstacle_geom_ids(model)``: int arrays of *collision* geom ids.

Naming scheme (what the helpers match on)
-----------------------------------------
- bodies `robot_link0` .. `robot_link7`, `hand`, `hand_left_finger`, `hand_right_finger`;
  joints/actuators `robot_joint1` .. `robot_joint7`.
- collision geoms: `robot_link<i>_c<k>` (arm), `hand_c<k>`, `hand_left_finger_c0`,
  `hand_right_finger_c0`; visual copies `vis_<same>` (no contacts).
- table: geom `table`. Obstacles the env adds must be named `obstacle_*` (any body/geom layout).
- site `tcp`: tool centre point, 0.1034 m beyond the flange, hand frame (z along the fingers).
- camera `wrist_camera`: on the hand, looking along the gripper (+z of the hand), fovy 70 deg;
  camera `overview`: a fixed view of the table.

Geom groups (for `MjvOption.geomgroup`, e.g. obstacle-only depth images)
-----------------------------------------------------------------------
TABLE_GROUP = 0, OBSTACLE_GROUP = 1 (a convention for the env's obstacles),
ROBOT_VISUAL_GROUP = 2, ROBOT_COLLISION_GROUP = 3 (hidden by MuJoCo's default render options).

Control: position actuators on the 7 arm joints (ctrl = joint target in rad), gravity
compensation on every robot body. The fingers are fixed fully open (4 cm each side): the benchmark
only reaches to the target object, so finger joints would only add state without use.
"""

from __future__ import annotations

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

# Collision primitives per link, in the link's DH frame, fitted by hand to the real link hulls
# (a few capsules per link rather than one fat capsule, so clearances are not overly pessimistic).
# Capsule: ("capsule", (x1, y1, z1, x2, y2, z2), radius); box: ("box", (x, y, z), (hx, hy, hz)).
LINK_SHAPES: dict[str, list[tuple]] = {
    "robot_link0": [
        ("capsule", (0.0, 0.0, 0.06, 0.0, 0.0, 0.09), 0.06),
        ("capsule", (-0.08, 0.0, 0.06, -0.02, 0.0, 0.06), 0.06),
    ],
    "robot_link1": [
        ("capsule", (0.0, 0.0, -0.17, 0.0, 0.0, -0.08), 0.06),
        ("capsule", (0.0, -0.075, 0.0, 0.0, -0.005, 0.0), 0.06),
    ],
    "robot_link2": [
        ("capsule", (0.0, 0.0, 0.0, 0.0, 0.0, 0.07), 0.06),
        ("capsule", (0.0, -0.05, 0.0, 0.0, -0.16, 0.0), 0.06),
    ],
    "robot_link3": [
        ("capsule", (0.0, 0.0, -0.15, 0.0, 0.0, -0.03), 0.06),
        ("capsule", (0.0825, 0.02, 0.0, 0.0825, 0.08, 0.0), 0.055),
    ],
    "robot_link4": [
        ("capsule", (0.0, 0.0, 0.0, 0.0, 0.0, 0.07), 0.055),
        ("capsule", (-0.03, 0.02, 0.0, -0.0825, 0.09, 0.0), 0.055),
    ],
    "robot_link5": [
        ("capsule", (0.0, 0.0, -0.27, 0.0, 0.0, -0.19), 0.06),
        ("capsule", (0.0, 0.06, -0.18, 0.0, 0.085, -0.08), 0.035),
        ("capsule", (0.0, 0.09, -0.03, 0.0, 0.1, 0.0), 0.04),
    ],
    "robot_link6": [
        ("capsule", (0.0, 0.0, -0.03, 0.0, 0.0, 0.04), 0.05),
        ("capsule", (0.02, 0.02, 0.0, 0.085, 0.03, 0.0), 0.05),
    ],
    "robot_link7": [
        ("capsule", (0.0, 0.0, -0.02, 0.0, 0.0, 0.085), 0.045),
        ("capsule", (0.0, 0.0, 0.06, 0.04, 0.04, 0.085), 0.03),
    ],
    "hand": [
        ("capsule", (0.0, -0.075, 0.03, 0.0, 0.075, 0.03), 0.03),
        ("box", (0.0, 0.0, 0.033), (0.03, 0.075, 0.025)),
    ],
    # Finger bodies sit at the inner face of each finger; +y of the left finger points outwards.
    "hand_left_finger": [("box", (0.0, 0.01, 0.027), (0.011, 0.01, 0.027))],
    "hand_right_finger": [("box", (0.0, -0.01, 0.027), (0.011, 0.01, 0.027))],
}

# Approximate link masses (kg) from Franka's published dynamic parameters; gravity is compensated,
# so these only shape the transient response of the position servos.
LINK_MASSES = {
    "robot_link1": 4.97, "robot_link2": 0.646, "robot_link3": 3.228, "robot_link4": 3.587,
    "robot_link5": 1.226, "robot_link6": 1.666, "robot_link7": 0.735, "hand": 0.73,
}
# Position-servo gains per joint: stiff enough to track a 0.1 s control period within millimetres.
# No force limits: clipping an actuator whose damping the implicit integrator treats as linear
# produced spurious equilibria away from the target (seen on joint 7).
KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
KV = (450.0, 450.0, 350.0, 350.0, 200.0, 200.0, 200.0)
# Pairs whose capsules overlap at the joint between them although MuJoCo's parent filter does not
# cover them (link0 is welded to the world, which the parent filter exempts).
EXCLUDED_PAIRS = (("robot_link0", "robot_link1"),)

ROBOT_PREFIX, HAND_PREFIX, TABLE_NAME, OBSTACLE_PREFIX = "robot_", "hand_", "table", "obstacle_"


def _fmt(values) -> str:
    return " ".join(f"{v:.17g}" for v in values)


def _dh_pos_quat(i: int) -> tuple[np.ndarray, np.ndarray]:
    alpha, a, d = DH_ALPHA[i], DH_A[i], DH_D[i]
    pos = np.array([a, -d * np.sin(alpha), d * np.cos(alpha)])
    quat = np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])
    return pos, quat


def _shape_geoms(body: str) -> str:
    lines = []
    for k, shape in enumerate(LINK_SHAPES[body]):
        if shape[0] == "capsule":
            geometry = f'type="capsule" fromto="{_fmt(shape[1])}" size="{shape[2]}"'
        else:
            geometry = f'type="box" pos="{_fmt(shape[1])}" size="{_fmt(shape[2])}"'
        lines.append(f'<geom name="{body}_c{k}" class="collision" {geometry}/>')
        lines.append(f'<geom name="vis_{body}_c{k}" class="visual" {geometry}/>')
    return "\n".join(lines)


def _inertial(body: str) -> str:
    centres = [
        (np.array(s[1][:3]) + np.array(s[1][3:])) / 2 if s[0] == "capsule" else np.array(s[1])
        for s in LINK_SHAPES[body]
    ]
    mass = LINK_MASSES[body]
    # A solid 5 cm sphere of the link's mass: a plausible, always-valid inertia.
    inertia = 0.4 * mass * 0.05**2
    return f'<inertial pos="{_fmt(np.mean(centres, axis=0))}" mass="{mass}" diaginertia="{_fmt([inertia] * 3)}"/>'


def _hand_xml() -> str:
    hand_quat = (np.cos(HAND_YAW / 2), 0.0, 0.0, np.sin(HAND_YAW / 2))
    return f"""
<body name="hand" pos="0 0 {FLANGE_D}" quat="{_fmt(hand_quat)}" gravcomp="1">
  {_inertial("hand")}
  {_shape_geoms("hand")}
  <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 1" group="{ROBOT_VISUAL_GROUP}"/>
  <camera name="wrist_camera" pos="0.05 0 0.04" xyaxes="0 1 0 1 0 0" fovy="70"/>
  <body name="hand_left_finger" pos="0 {FINGER_OPENING} 0.0584" gravcomp="1">
    <inertial pos="0 0.01 0.027" mass="0.015" diaginertia="1e-5 1e-5 1e-5"/>
    {_shape_geoms("hand_left_finger")}
  </body>
  <body name="hand_right_finger" pos="0 {-FINGER_OPENING} 0.0584" gravcomp="1">
    <inertial pos="0 -0.01 0.027" mass="0.015" diaginertia="1e-5 1e-5 1e-5"/>
    {_shape_geoms("hand_right_finger")}
  </body>
</body>"""


def _arm_xml() -> str:
    inner = _hand_xml()
    for i in reversed(range(7)):
        pos, quat = _dh_pos_quat(i)
        body = f"robot_link{i + 1}"
        inner = f"""
<body name="{body}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">
  {_inertial(body)}
  <joint name="robot_joint{i + 1}" range="{JOINT_LOWER[i]} {JOINT_UPPER[i]}"/>
  {_shape_geoms(body)}
  {inner}
</body>"""
    return f'<body name="robot_link0">\n{_shape_geoms("robot_link0")}\n{inner}\n</body>'


def _actuators_xml() -> str:
    return "\n".join(
        f'<position name="robot_joint{i + 1}" joint="robot_joint{i + 1}" kp="{KP[i]}" kv="{KV[i]}" '
        f'ctrlrange="{JOINT_LOWER[i]} {JOINT_UPPER[i]}"/>'
        for i in range(7)
    )


def panda_scene_xml(extra_worldbody: str = "", extra_assets: str = "") -> str:
    """MJCF of the Panda on the table; `extra_worldbody`/`extra_assets` are pasted in verbatim."""
    table_half = (
        (TABLE_X_RANGE[1] - TABLE_X_RANGE[0]) / 2,
        (TABLE_Y_RANGE[1] - TABLE_Y_RANGE[0]) / 2,
        TABLE_THICKNESS / 2,
    )
    table_centre = (sum(TABLE_X_RANGE) / 2, sum(TABLE_Y_RANGE) / 2, -TABLE_THICKNESS / 2)
    excludes = "\n".join(f'<exclude body1="{a}" body2="{b}"/>' for a, b in EXCLUDED_PAIRS)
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
    {extra_assets}
  </asset>
  <worldbody>
    <light name="top_light" pos="0.5 0 2.0" dir="0 0 -1" directional="true"/>
    <camera name="overview" pos="1.6 -1.2 1.0" xyaxes="0.6 0.8 0 -0.3 0.22 0.93" fovy="50"/>
    <geom name="{TABLE_NAME}" type="box" pos="{_fmt(table_centre)}" size="{_fmt(table_half)}"
          material="table_mat" group="{TABLE_GROUP}" contype="1" conaffinity="1"/>
    {_arm_xml()}
    {extra_worldbody}
  </worldbody>
  <contact>
    {excludes}
  </contact>
  <actuator>
    {_actuators_xml()}
  </actuator>
  <keyframe>
    <key name="home" qpos="{_fmt(HOME_QPOS)}" ctrl="{_fmt(HOME_QPOS)}"/>
  </keyframe>
</mujoco>
"""


def load_panda_scene(extra_worldbody: str = "", extra_assets: str = "") -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(panda_scene_xml(extra_worldbody, extra_assets))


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
