"""CAPE for LeRobot: the `cape` policy type and the `panda_clutter` benchmark environment type.

Importing this package registers both with LeRobot's config registries (LeRobot's plugin discovery
imports it through the top-level module `lerobot_policy_cape`).
"""

from lerobot_cape.policy.configuration_cape import CapeConfig  # noqa: F401
from lerobot_cape.envs.configs import PandaClutterEnvConfig  # noqa: F401
