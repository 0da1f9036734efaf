"""What the policy knows of the arm, without a simulator: the tracker's objective and the arm-path interface.

The policy plans the TCP only; the env's tracker (`ik.TcpTargetTracker`, with mink) moves the joints. With
`CapeConfig.arm_links` the collision cost also needs where the arm's links go along a plan. It asks an
`ArmModel` for that, and this module holds everything that interface needs, importing neither MuJoCo nor
mink, so that loading or configuring the policy (on a real arm, say) needs no simulator:

- the tracker's objective (`POSITION_COST`, `ORIENTATION_COST`, `POSTURE_COST`, `DAMPING`, the
  tolerances): one definition that the tracker and its prediction (`arm_path.ArmPathPredictor`) both use;
- `LINK_SPHERE_COUNTS`: which links get spheres, and how many;
- `ArmPath`, `ArmModel`: what a prediction returns and what the cost calls;
- `panda_arm_model()`: the Panda's model (`arm_path.ArmPathPredictor`), imported and built on first use.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

# The tracker's objective, as mink weighs it: squared costs of the TCP position and orientation residuals
# and of the posture residual; damping, and the frame task's Levenberg-Marquardt damping times its squared
# weighted residual, on the diagonal.
POSITION_COST, ORIENTATION_COST, POSTURE_COST, DAMPING = 1.0, 0.5, 1e-4, 1e-3
# m: the tracker's IK stops within this of the target, tight enough that replayed demonstrations keep to
# their path (docs/configuration.md, "The arm model").
POSITION_TOLERANCE = 5e-4
ROTATION_TOLERANCE = np.deg2rad(0.5)

# Spheres per link over links 2-6 (link 7 and the hand are rigid with the TCP: `policy.collision_cost`
# covers them in the TCP frame); four keep the largest sphere close to a link's thickness
# (docs/configuration.md, "The arm model").
LINK_SPHERE_COUNTS: dict[str, int] = {f"robot_link{i}": 4 for i in range(2, 7)}


@dataclass(frozen=True)
class ArmPath:
    """The link spheres along a plan: (N, S, 3) centres (m, world), (N, S, 3, 3) d centre / d waypoint
    position, (N, 7) the predicted joint angles."""

    centres: np.ndarray
    position_maps: np.ndarray
    joints: np.ndarray


class ArmModel(Protocol):
    """The arm's link spheres along a TCP plan, as the tracker would move them."""

    radii: np.ndarray  # (S,) m, one per link sphere

    def predict(self, joints: np.ndarray, poses: np.ndarray) -> ArmPath:
        """`joints` (7,) rad now, `poses` (N, 9) the plan (world; waypoint 0 is where the TCP is now)."""
        ...


def panda_arm_model() -> ArmModel:
    """The bundled Panda's `ArmModel` (MuJoCo kinematics of `panda_model`); imports MuJoCo here, not before."""
    from lerobot_cape.robot.arm_path import ArmPathPredictor

    return ArmPathPredictor()
