"""Entry point LeRobot's plugin discovery imports (it matches the distribution name verbatim)."""

import lerobot_cape  # noqa: F401  (registers policy types `cape`, `cape_dp_guidance` and env type `panda_clutter`)
