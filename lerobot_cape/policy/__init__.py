"""The `cape` policy: configuration, model and processors in LeRobot's per-policy layout."""

from lerobot_cape.policy.configuration_cape import CapeConfig

__all__ = ["CapeConfig"]
