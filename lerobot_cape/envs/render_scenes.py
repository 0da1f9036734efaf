"""Renders one picture per benchmark scene: `python -m lerobot_cape.envs.render_scenes [--out docs/images]`.

Each picture is benchmark episode 0 of the scene (layout 0, initial pose 0), from the env's scene
camera, the robot in its initial configuration and the red target object among the obstacles.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from PIL import Image

from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.envs.scenes import SCENE_NAMES


def render_scene(scene: str, seed: int = 0, height: int = 480, width: int = 640):
    env = PandaClutterEnv(scene, "full", render_mode="rgb_array", render_height=height, render_width=width)
    try:
        env.reset(seed=seed)
        return env.render()
    finally:
        env.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("docs/images"), help="folder for scene_<name>.png")
    parser.add_argument("--seed", type=int, default=0, help="benchmark episode to show (seed % 100)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for scene in SCENE_NAMES:
        path = args.out / f"scene_{scene}.png"
        Image.fromarray(render_scene(scene, args.seed)).save(path)
        print(path)


if __name__ == "__main__":
    main()
