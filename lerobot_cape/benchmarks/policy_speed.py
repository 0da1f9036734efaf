"""Planning speed of the `cape` policy on this machine: prints figures, asserts nothing.

Batch 1, a 2048-point obstacle cloud, fixed seeds; a randomly initialised network of the default size, or
a checkpoint (`--checkpoint <pretrained_model dir>`). Reports one CAPE refinement (delta network passes),
the first plan (T passes), one MPD+Refine re-plan (T passes), and the CAPE / MPD+Refine frequency ratio
(bounded by T / delta). Wall time is measured around `select_action` calls that (re)plan, as read from
`policy.first_plan_wall_times` / `policy.refinement_wall_times`.
"""

from __future__ import annotations

import argparse
import os
import statistics

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_cape.constants import ACTION, OBS_GOAL, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_STATE, POSE_DIM
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.modeling_cape import CapePolicy

# A workspace like the benchmark's (metres): the action statistics a random network is given.
_WORKSPACE_LOW = [0.2, -0.4, 0.0] + [-1.0] * 6
_WORKSPACE_HIGH = [0.8, 0.4, 0.3] + [1.0] * 6


def _random_policy(planner: str) -> CapePolicy:
    config = CapeConfig(device="cpu", push_to_hub=False, planner=planner)
    pose = PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,))
    config.input_features = {OBS_STATE: pose, OBS_GOAL: pose}
    config.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(POSE_DIM,))}
    stats = {ACTION: {"min": torch.tensor(_WORKSPACE_LOW), "max": torch.tensor(_WORKSPACE_HIGH)}}
    torch.manual_seed(0)
    return CapePolicy(config, dataset_stats=stats).eval()


def _load_policy(checkpoint: str | None, planner: str) -> CapePolicy:
    if checkpoint is None:
        return _random_policy(planner)
    policy = CapePolicy.from_pretrained(checkpoint)
    policy.config.planner = planner
    policy.reset()
    return policy


def _observation(points: int) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    # Normalised start and goal (both inside the workspace); a slab of obstacles between them, metres.
    state = torch.full((1, POSE_DIM), -0.5)
    goal = torch.full((1, POSE_DIM), 0.5)
    cloud = torch.rand(1, points, 3, generator=generator) * torch.tensor([0.1, 0.4, 0.3])
    cloud += torch.tensor([0.45, -0.2, 0.0])
    return {
        OBS_STATE: state,
        OBS_GOAL: goal,
        OBS_POINT_CLOUD: cloud,
        OBS_POINT_CLOUD_MASK: torch.ones(1, points),
    }


def measure(policy: CapePolicy, observation: dict, episodes: int, steps: int) -> tuple[list[float], list[float]]:
    """Run `steps` select_action calls (after a warm-up episode); the wall times of their (re)plans."""
    torch.manual_seed(0)
    with torch.inference_mode():
        for _ in range(2 * policy.config.m + 1):
            policy.select_action(observation)
        policy.first_plan_wall_times.clear()
        policy.refinement_wall_times.clear()
        for _ in range(episodes):
            policy.reset()
            for _ in range(steps):
                policy.select_action(observation)
    return list(policy.first_plan_wall_times), list(policy.refinement_wall_times)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None, help="a pretrained_model directory (default: random)")
    parser.add_argument("--points", type=int, default=2048, help="obstacle points in the cloud")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per planner (one first plan each)")
    parser.add_argument("--steps", type=int, default=21, help="select_action calls per episode")
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch intra-op threads (default 1: batch-1 planning is latency-bound, more threads mostly wait)",
    )
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    torch.set_num_threads(args.threads)

    observation = _observation(args.points)
    cape_first, cape_refinements = measure(
        _load_policy(args.checkpoint, "cape"), observation, args.episodes, args.steps
    )
    _, mpd_refinements = measure(
        _load_policy(args.checkpoint, "mpd_refine"), observation, args.episodes, args.steps
    )
    config = _load_policy(args.checkpoint, "cape").config

    cape_ms = statistics.median(cape_refinements) * 1000
    mpd_ms = statistics.median(mpd_refinements) * 1000
    first_ms = statistics.median(cape_first) * 1000
    print(f"torch threads: {torch.get_num_threads()}, 1-min load average {os.getloadavg()[0]:.2f}, batch 1, "
          f"{args.points} points, network: {'checkpoint ' + args.checkpoint if args.checkpoint else 'random, default size'}")
    print(f"T = {config.num_diffusion_steps}, delta = {config.delta}, m = {config.m}, chi = {config.chi}")
    print(f"CAPE refinement:        {cape_ms:8.2f} ms  ({1000 / cape_ms:7.1f} Hz, target >= 100 Hz), "
          f"median of {len(cape_refinements)}")
    print(f"CAPE first plan:        {first_ms:8.2f} ms  (target <= 100 ms), median of {len(cape_first)}")
    print(f"MPD+Refine refinement:  {mpd_ms:8.2f} ms  ({1000 / mpd_ms:7.1f} Hz), median of {len(mpd_refinements)}")
    print(f"ratio CAPE / MPD+Refine frequency: {mpd_ms / cape_ms:5.2f} "
          f"(limit T / delta = {config.num_diffusion_steps / config.delta:.1f})")


if __name__ == "__main__":
    main()
