"""Full-body guidance on validation layouts: a Table I row with and without the arm's links, and which
robot bodies touched an obstacle in each collision.

    python examples/validate_arm_links.py --policy-path <pretrained_model dir> [--task concept_full]
        [--episodes 100] [--method CAPE] [--arm-margins 0.015]

Runs `--method` on the first `--episodes` benchmark episodes of `--task` (validation layouts; seeds 0 ..
episodes - 1, layout seed // 5, initial pose seed % 5) without the links and with them at each
`--arm-margins` value, and prints SR / collisions / not completed per variant and the bodies of every
collision (the env's contact monitor, read after each physics step).
"""

from __future__ import annotations

import argparse
import tempfile
from collections import Counter
from pathlib import Path

import mujoco
import numpy as np

from lerobot_cape.envs import contacts
from lerobot_cape.evaluation.methods import FULL_REGIME_ONLY, Job, method_settings
from lerobot_cape.evaluation.runner import run_job


class ContactBodies:
    """Records the robot bodies of every robot-obstacle contact the env's monitor reports."""

    def __init__(self):
        self.bodies: set[str] = set()
        self._query = contacts.ContactMonitor.robot_obstacle_contact
        recorder = self

        def query(monitor, data):
            distance, hand = recorder._query(monitor, data)
            if np.isfinite(distance) and distance < 0:
                for contact in data.contact[: data.ncon]:
                    for geom in (contact.geom1, contact.geom2):
                        if monitor._is_robot[geom]:
                            body = monitor.model.geom_bodyid[geom]
                            recorder.bodies.add(mujoco.mj_id2name(monitor.model, mujoco.mjtObj.mjOBJ_BODY, body))
            return distance, hand

        contacts.ContactMonitor.robot_obstacle_contact = query

    def take(self) -> list[str]:
        bodies, self.bodies = sorted(self.bodies), set()
        return bodies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--method", default="CAPE", choices=["CAPE", "MPD+Refine", "MPD"])
    parser.add_argument("--task", default="concept_full")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--arm-margins", type=float, nargs="*", default=[0.015])
    args = parser.parse_args()
    base = {k: v for k, v in method_settings(args.method, args.task).items() if k not in FULL_REGIME_ONLY}
    variants = {"no links": base} | {f"links, arm_margin {m}": {**base, "arm_links": True, "arm_margin": m}
                                     for m in args.arm_margins}
    inference = {"guidance_space": "metric", "guidance_scale": 0.05}  # the main job's shared settings
    recorder = ContactBodies()
    with tempfile.TemporaryDirectory() as out:
        for label, settings in variants.items():
            bodies = {}
            job = Job(args.method, args.task, tuple(range(args.episodes)), settings, "validate", inference=inference)
            records = run_job(args.policy_path, job, Path(out), {"layout_split": "validation"}, show_progress=False,
                              on_episode=lambda r, bodies=bodies: bodies.__setitem__(r.seed, recorder.take()))
            outcomes = Counter(r.outcome for r in records)
            refinements = [t for r in records for t in r.refinement_s]
            print(f"{args.method} on {args.task}, {label}: SR {outcomes['success'] / len(records):.2f}, collisions "
                  f"{outcomes['collision']}, not completed {outcomes['not_completed']}; refinement median "
                  f"{1000 * np.median(refinements):.1f} ms, mean {1000 * np.mean(refinements):.1f} ms")
            for record in records:
                if record.outcome == "collision":
                    where = "hand" if record.hand_collision else "links only"
                    print(f"  seed {record.seed}: collision ({where}) {', '.join(bodies[record.seed])}")


if __name__ == "__main__":
    main()
