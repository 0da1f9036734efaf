"""Plays benchmark episodes with an OMPL-planned path as the policy and reports SR / CR / NCR.

A sanity check of the benchmark itself: every episode has a collision-free joint path (the layout
generator checked it), so a planned path tracked through the env's IK and joint servos should
succeed unless tracking error eats the path's clearance margin (layouts.PLANNING_MARGIN).

    python examples/oracle_rollouts.py --task easy_full --episodes 100 --metrics /tmp/oracle.jsonl
"""

from __future__ import annotations

import argparse

import numpy as np

from lerobot_cape.envs.layouts import inflated
from lerobot_cape.envs.mjcf import build_model
from lerobot_cape.envs.metrics import outcome_rates, read_metrics
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.envs.scenes import parse_task
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.planning import JointSpacePlanner

WAYPOINT_SPACING = 0.025  # m, the demonstrations' spacing


def planned_waypoints(env: PandaClutterEnv, seed: int) -> np.ndarray:
    # Among inflated obstacles, as the solvability check plans: the path keeps a margin for tracking error.
    checker = PandaKinematics(build_model(inflated(env.layout)))
    planner = JointSpacePlanner(checker.is_valid, planner="RRTConnect", max_validity_checks=50_000)
    q_start = env.data.qpos[:7].copy()
    path = planner.plan(q_start, np.asarray(env.layout.goal_qpos), seed=seed)
    if path is None:
        return np.asarray([env.layout.goal_pose])
    poses = np.array([checker.fk(q) for q in path])
    keep, travelled = [], 0.0
    for previous, pose in zip(poses[:-1], poses[1:]):
        travelled += np.linalg.norm(pose[:3] - previous[:3])
        if travelled >= WAYPOINT_SPACING:
            keep.append(pose)
            travelled = 0.0
    keep.append(poses[-1])
    return np.asarray(keep)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="easy_full")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--metrics", required=True, help="JSON-lines file the env appends to")
    args = parser.parse_args(argv)
    scene, regime = parse_task(args.task)
    env = PandaClutterEnv(scene, regime, metrics_path=args.metrics)
    for seed in range(args.episodes):
        env.reset(seed=seed)
        waypoints = planned_waypoints(env, seed)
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
