"""Renders one picture per benchmark scene: `python -m lerobot_cape.envs.render_scenes [--out docs/images]`.

Each picture is benchmark episode 0 of the scene (layout 0, initial pose 0), from the env's scene
camera, the robot in its initial configuration and the red target object among the obstacles; a moving
scene (green: its moving obstacles) at 0, 1 and 2 s side by side.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.envs.scenes import MOVING_SCENE_NAMES, SCENE_NAMES

# A moving scene is shown at these times (s), side by side, the robot held at its start.
MOVING_FRAME_TIMES = (0.0, 1.0, 2.0)


def render_scene(scene: str, seed: int = 0, height: int = 480, width: int = 640):
    env = PandaClutterEnv(scene, "full", render_mode="rgb_array", render_height=height, render_width=width)
    try:
        env.reset(seed=seed)
        return env.render()
    finally:
        env.close()


def render_moving_scene(scene: str, seed: int = 0, height: int = 480, width: int = 640):
    """Frames at MOVING_FRAME_TIMES side by side: where the moving obstacles go."""
    env = PandaClutterEnv(scene, "full", render_mode="rgb_array", render_height=height, render_width=width)
    try:
        env.reset(seed=seed)
        hold = np.asarray(env.layout.initial_poses[seed % 5].tcp_pose)
        frames = []
        for t in MOVING_FRAME_TIMES:
            while env.data.time < t - 1e-9:
                env.step(hold)
            frames.append(env.render())
        return np.concatenate(frames, axis=1)
    finally:
        env.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("docs/images"), help="folder for scene_<name>.png")
    parser.add_argument("--seed", type=int, default=0, help="benchmark episode to show (seed % 100)")
    parser.add_argument("--scenes", nargs="+", default=list(SCENE_NAMES + MOVING_SCENE_NAMES),
                        choices=SCENE_NAMES + MOVING_SCENE_NAMES)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for scene in args.scenes:
        path = args.out / f"scene_{scene}.png"
        render = render_moving_scene if scene in MOVING_SCENE_NAMES else render_scene
        Image.fromarray(render(scene, args.seed)).save(path)
        print(path)


if __name__ == "__main__":
    main()
