"""Plays benchmark episodes with an OMPL-planned path as the policy and reports SR / CR / NCR.

A sanity check of the benchmark itself: every episode has a collision-free joint path (the layout
generator checked it), so a planned path tracked through the env's IK and joint servos should
succeed unless tracking error eats the path's clearance margin (layouts.PLANNING_MARGIN).

    python examples/oracle_rollouts.py --task easy_full --episodes 100 --metrics /tmp/oracle.jsonl
"""

from __future__ import annotations

import argparse

import numpy as np

from lerobot_cape.envs.metrics import RecordEpisodeMetrics, outcome_rates, read_metrics
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.envs.scenes import parse_task
from lerobot_cape.evaluation.classical import true_geometry_waypoints


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="easy_full")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--metrics", required=True, help="JSON-lines file the env appends to")
    args = parser.parse_args(argv)
    scene, regime = parse_task(args.task)
    env = RecordEpisodeMetrics(PandaClutterEnv(scene, regime), args.metrics)
    for seed in range(args.episodes):
        _, info = env.reset(seed=seed)
        q_start = env.layout.initial_poses[info["initial_pose"]].qpos
        # The planner of the "OMPL (true geometry)" row of Table I, among obstacles inflated as the
        # solvability check plans: the path keeps a margin for tracking error.
        waypoints = true_geometry_waypoints(env.layout, q_start, seed)
        if waypoints is None:
            waypoints = np.asarray([env.layout.goal_pose])
        actions = list(waypoints) + [waypoints[-1]] * (env._max_episode_steps - len(waypoints))
        for action in actions:
            *_, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    env.close()
    records = [r for r in read_metrics(args.metrics) if r["scene"] == scene and r["regime"] == regime]
    print(f"{args.task}: {len(records)} episodes", {k: round(v, 3) for k, v in outcome_rates(records).items()})


if __name__ == "__main__":
    main()
