"""CAPE for LeRobot: the `cape` policy type and the `panda_clutter` benchmark environment type.

Importing this package registers both with LeRobot's config registries (LeRobot's plugin discovery
imports it through the top-level module `lerobot_policy_cape`).
"""
