"""CAPE for LeRobot: the `cape` and `cape_dp_guidance` policy types and the `panda_clutter` benchmark environment type.

Importing this package registers them with LeRobot's config registries (LeRobot's plugin discovery
imports it through the top-level module `lerobot_policy_cape`).
"""

from lerobot_cape.dp_guidance.configuration_cape_dp_guidance import CapeDPGuidanceConfig  # noqa: F401
from lerobot_cape.envs.configs import PandaClutterEnvConfig  # noqa: F401
from lerobot_cape.policy.configuration_cape import CapeConfig  # noqa: F401
