"""The Franka Panda clutter benchmark (paper, Sec. IV): a MuJoCo Gymnasium environment.

Importing this package registers the Gymnasium ids
`lerobot_cape/PandaClutter-{Concept,Easy,Medium,Hard}-{Full,Wrist}-v0`; the LeRobot env type
`panda_clutter` lives in `lerobot_cape.envs.configs`.
"""

import gymnasium as gym

from lerobot_cape.envs.scenes import (
    EVAL_SEED_BASE,
    MOVING_SCENE_NAMES,
    N_EPISODES,
    REGIMES,
    SCENE_NAMES,
    benchmark_episode,
    parse_task,
)

ENTRY_POINT = "lerobot_cape.envs.panda_clutter_env:PandaClutterEnv"


def gym_id(scene: str, regime: str) -> str:
    """'medium', 'wrist' -> 'lerobot_cape/PandaClutter-Medium-Wrist-v0'."""
    return f"lerobot_cape/PandaClutter-{scene.capitalize()}-{regime.capitalize()}-v0"


def _register() -> None:
    for scene in SCENE_NAMES + MOVING_SCENE_NAMES:
        for regime in REGIMES:
            if gym_id(scene, regime) not in gym.registry:
                # No max_episode_steps here: the env truncates itself (its `max_episode_steps`
                # argument) so that its truncating step reports the outcome "not_completed".
                gym.register(gym_id(scene, regime), entry_point=ENTRY_POINT, kwargs={"scene": scene, "regime": regime})


_register()

__all__ = ["EVAL_SEED_BASE", "N_EPISODES", "ENTRY_POINT", "benchmark_episode", "gym_id", "parse_task"]
