"""How long the clutter environment takes: one control step (full and wrist regime), one RGB frame,
and generating a scene's 20 layouts (sampling + solvability checks, no cache).

    python -m lerobot_cape.benchmarks.env_speed [--scene hard] [--steps 200] [--layout-scenes concept easy medium hard]

Step costs are medians over `--steps` control steps of small motions around the initial pose (so
episodes do not end early), one thread, on whatever machine runs it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from lerobot_cape.envs.layout_generation import generate_layout
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.envs.scenes import N_LAYOUTS, SCENE_NAMES


def _step_times(scene: str, regime: str, steps: int, render: bool = False) -> np.ndarray:
    env = PandaClutterEnv(scene, regime, render_mode="rgb_array")
    times = []
    seed = 0
    observation, _ = env.reset(seed=seed)
    start = observation["agent_pos"].astype(np.float64)
    for k in range(steps):
        action = start.copy()
        action[:3] += 0.03 * np.array([np.sin(0.3 * k), np.cos(0.3 * k) - 1.0, 0.5 * np.sin(0.2 * k)])
        began = time.perf_counter()
        if render:
            env.render()
        else:
            _, _, terminated, truncated, _ = env.step(action)
        times.append(time.perf_counter() - began)
        if not render and (terminated or truncated):
            seed += 1
            observation, _ = env.reset(seed=seed)
            start = observation["agent_pos"].astype(np.float64)
    env.close()
    return np.asarray(times)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="hard", choices=SCENE_NAMES)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--layout-scenes", nargs="*", default=list(SCENE_NAMES), choices=SCENE_NAMES)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    for regime in ("full", "wrist"):
        times = _step_times(args.scene, regime, args.steps)
        print(f"control step, {args.scene} {regime}: median {1e3 * np.median(times):.2f} ms, "
              f"p90 {1e3 * np.percentile(times, 90):.2f} ms over {len(times)} steps")
    frames = _step_times(args.scene, "full", max(10, args.steps // 10), render=True)
    print(f"RGB frame 480x640: median {1e3 * np.median(frames[1:]):.1f} ms (first, with GL setup, {1e3 * frames[0]:.0f} ms)")
    for scene in args.layout_scenes:
        began = time.perf_counter()
        for index in range(N_LAYOUTS):
            generate_layout(scene, index)
        print(f"{N_LAYOUTS} layouts of {scene}, generated and checked: {time.perf_counter() - began:.1f} s")


if __name__ == "__main__":
    main()
