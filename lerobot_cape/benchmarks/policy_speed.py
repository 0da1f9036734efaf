"""Planning speed of the `cape` policy on this machine: prints figures, asserts nothing.

Batch 1, a synthetic 2048-point slab across the straight line from start to goal, fixed seeds, a randomly
initialised network of the default size (its plans run through the slab, so the prior-quality check fires
on most refinements: the escalation path's worst case). Reports, for the rows of Table I ("CAPE (paper)",
"CAPE", "MPD+Refine" with their inference settings from `evaluation.methods`): the median and mean
refinement (CAPE (paper): delta network passes; CAPE: the same plus the prior-quality check and, where it
fires, its escalations; MPD+Refine: K plans from noise, T passes), the first plan, and the CAPE /
MPD+Refine ratio of mean refinement times. Wall time is measured around `select_action` calls that
(re)plan, as read from `policy.first_plan_wall_times` / `policy.refinement_wall_times`.

With `--checkpoint <pretrained_model dir>` it also runs the three rows on real benchmark episodes of
`--task` (default hard_full; `--task-episodes` of them, validation layouts, the env's own clouds, the
trained network and the main job's shared `inference`), where the check fires as often as it does in the
main job, and reports the same figures from their records. (A synthetic observation means nothing to a
trained network: it bypasses the checkpoint's normalisation.)

The escalation path: the check alone, and each rung of the ladder (K candidates in one batched call,
beside K separate calls for comparison), timed directly on the same observation, since how often the
check fires depends on the scene and the network.

`--profile` prints, for CAPE (Table I's row with the main job's shared inference settings, `inference` of
the bundled reproduce_full config), where the time of each refinement, first plan and batched draw of
plans from noise (a fresh escalation rung, or the first plan's best-of-K draw) goes: the network (U-Net
evaluations), the collision cost's gradient (sphere centres, penetration and autograd), the nearest-point
search, the arm predictor (`ArmPathPredictor.predict`), the prior-quality check (firing and the
candidates' ranking), and the remainder (Python and tensor overhead of the loop). Sections are
exclusive: a nearest-point search or an arm prediction inside the cost or the check counts as itself.
It profiles the synthetic slab and, with `--checkpoint`, real validation episodes of `--task`.
`--checkpoint random` saves a freshly initialised policy of the default size with the main job's
checkpoint settings (`reproduce.checkpoint_inference`) to a temporary folder and uses it: the network's
time does not depend on its weights, but how often the check fires and escalates does (an untrained
network's plans collide more), so figures from it say so.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import tempfile
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path
from unittest import mock

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_cape.constants import (
    ACTION,
    OBS_GOAL,
    OBS_JOINTS,
    OBS_POINT_CLOUD,
    OBS_POINT_CLOUD_MASK,
    OBS_STATE,
    POSE_DIM,
)
from lerobot_cape.evaluation.methods import METHODS
from lerobot_cape.policy import diffusion, planning, work
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.modeling_cape import CapeModel, CapePolicy
from lerobot_cape.policy.nearest import NearestPointIndex
from lerobot_cape.policy.planning import PriorQualityCheck, RecedingHorizonPlanner, batched_candidates
from lerobot_cape.robot.arm_path import ArmPathPredictor
from lerobot_cape.robot.ik import solve_ik
from lerobot_cape.robot.panda_model import HOME_QPOS

# A workspace like the benchmark's (metres): the action statistics a random network is given.
_WORKSPACE_LOW = [0.2, -0.4, 0.0] + [-1.0] * 6
_WORKSPACE_HIGH = [0.8, 0.4, 0.3] + [1.0] * 6


def _random_policy(settings: dict) -> CapePolicy:
    config = CapeConfig(device="cpu", push_to_hub=False, **settings)
    pose = PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,))
    config.input_features = {OBS_STATE: pose, OBS_GOAL: pose}
    config.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(POSE_DIM,))}
    stats = {ACTION: {"min": torch.tensor(_WORKSPACE_LOW), "max": torch.tensor(_WORKSPACE_HIGH)}}
    torch.manual_seed(0)
    return CapePolicy(config, dataset_stats=stats).eval()


def _observation(points: int) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    # Normalised start and goal (both inside the workspace); a slab of obstacles between them, metres.
    # (The slab spans the straight line from start to goal: a random network's plans run through it.)
    # The gripper pointing down (rotation columns (1, 0, 0), (0, -1, 0); the rotation's normalised range
    # is [-1, 1], so they read the same normalised).
    down = torch.tensor([[1.0, 0.0, 0.0, 0.0, -1.0, 0.0]])
    state = torch.cat([torch.full((1, 3), -0.5), down], dim=1)
    goal = torch.cat([torch.full((1, 3), 0.5), down], dim=1)
    cloud = torch.rand(1, points, 3, generator=generator) * torch.tensor([0.1, 0.4, 0.3])
    cloud += torch.tensor([0.45, -0.2, 0.0])
    # The arm's joint angles at the start (for `arm_links`): IK of the start's world pose from home.
    low, high = torch.tensor(_WORKSPACE_LOW), torch.tensor(_WORKSPACE_HIGH)
    start_world = ((state[0] + 1.0) / 2.0 * (high - low) + low).double().numpy()
    joints = torch.tensor(solve_ik(start_world, HOME_QPOS).q, dtype=torch.float32).unsqueeze(0)
    return {
        OBS_STATE: state,
        OBS_GOAL: goal,
        OBS_POINT_CLOUD: cloud,
        OBS_POINT_CLOUD_MASK: torch.ones(1, points),
        OBS_JOINTS: joints,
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


def _timed_ms(function, repeats: int) -> float:
    """Median wall time (ms) of `function()` over `repeats` calls, after one warm-up call."""
    function()
    times = []
    for _ in range(repeats):
        begin = time.perf_counter()
        function()
        times.append(time.perf_counter() - begin)
    return statistics.median(times) * 1000


def measure_escalation(policy: CapePolicy, observation: dict, repeats: int) -> list[tuple[str, float]]:
    """(label, median ms) for the check and each rung of the ladder, batched and as separate calls."""
    ladder = policy.model.escalation_ladder()
    if ladder is None:
        return []
    torch.manual_seed(0)
    with torch.inference_mode():
        context, cloud = policy._observe(observation, history=None)
        denoiser, horizon = policy.model.denoiser(), policy.config.horizon
        prior = batched_candidates(denoiser, context, cloud, 1, policy.config.num_diffusion_steps, horizon)[:, 0]
        figures = [("prior-quality check", _timed_ms(lambda: ladder.check.fires(prior, cloud), repeats))]
        k = ladder.candidates
        for level in ladder.levels:
            if level < policy.config.num_diffusion_steps and policy.config.planner != "cape":
                continue  # re-noised rungs are CAPE's (the ladder skips them for plans from noise)
            kind = "fresh plans from noise" if level == policy.config.num_diffusion_steps else f"re-noised to {level}"
            rung = lambda n, level=level: batched_candidates(  # noqa: E731
                denoiser, context, cloud, n, level, horizon, prior, policy.config.m, policy.config.prior_resampling
            )
            figures.append((f"rung {kind}, {k} candidates in one call", _timed_ms(lambda rung=rung: rung(k), repeats)))
            figures.append((f"rung {kind}, {k} separate calls", k * _timed_ms(lambda rung=rung: rung(1), repeats)))
    return figures


def measure_task(checkpoint: str, method: str, task: str, episodes: int,
                 inference: dict) -> tuple[list[float], list[float]]:
    """(first plans, refinements) wall times of Table I's row `method` over real episodes of `task` on
    validation layouts, run as the main job runs them (`evaluation.runner.run_job`, with the main job's shared
    `inference`: without it the row would plan with another guidance and escalate more or less often)."""
    import tempfile
    from pathlib import Path

    from lerobot_cape.evaluation.methods import Job, method_settings
    from lerobot_cape.evaluation.reproduce import spread_episodes
    from lerobot_cape.evaluation.runner import run_job

    job = Job(method, task, spread_episodes(episodes), method_settings(method, task), "benchmark",
              inference=dict(inference))
    with tempfile.TemporaryDirectory() as out:
        records = run_job(checkpoint, job, Path(out), {"layout_split": "validation"}, show_progress=False)
    first = [t for r in records for t in r.first_plan_s or []]
    return first, [t for r in records for t in r.refinement_s or []]


def main_job_config() -> dict:
    """The bundled config of the main job (reproduce_full): its shared `inference` and its checkpoint's."""
    from lerobot_cape.evaluation.reproduce import resolve_config

    return json.loads(resolve_config("reproduce_full").read_text())


def fresh_checkpoint(directory: Path) -> Path:
    """A freshly initialised `cape` checkpoint of the default size in `directory`, with the main job's
    checkpoint settings (`reproduce.checkpoint_inference`) and workspace-sized action statistics."""
    from lerobot_cape.evaluation.reproduce import checkpoint_inference
    from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors

    config = CapeConfig(device="cpu", push_to_hub=False, **checkpoint_inference(main_job_config()))
    pose = PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,))
    config.input_features = {OBS_STATE: pose, OBS_GOAL: pose}
    config.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(POSE_DIM,))}
    stats = {ACTION: {"min": torch.tensor(_WORKSPACE_LOW), "max": torch.tensor(_WORKSPACE_HIGH)}}
    torch.manual_seed(0)
    CapePolicy(config, dataset_stats=stats).save_pretrained(directory)
    for pipeline in make_cape_pre_post_processors(config, dataset_stats=stats):
        pipeline.save_pretrained(directory)
    return directory


# --- The profile (`--profile`) ---

# The timed functions of a planning call, by section; every other function's time is its caller's.
_SECTIONS: tuple[tuple[object, str, str], ...] = (
    (CapeModel, "eps", "network"),
    (CapeModel, "condition", "network"),  # the context's encoding, once per denoising call
    (diffusion, "guidance_gradient", "collision cost"),
    (NearestPointIndex, "query", "nearest-point search"),
    (ArmPathPredictor, "predict", "arm predictor"),
    (PriorQualityCheck, "select", "prior check"),
)
SECTIONS = ("network", "collision cost", "nearest-point search", "arm predictor", "prior check", "remainder")


def _draw_phase(denoiser, context, point_cloud, k, level, *args, **kwargs) -> str:
    if level == denoiser.schedule.num_diffusion_steps:
        return f"{k} plans from noise in one call (a fresh rung; the first plan's draw)"
    return f"rung re-noised to {level}, {k} candidates in one call"


# The calls profiled as a whole, with the section of their own time (a phase inside another counts in
# both). A refinement whose check passes is its denoising and one check: what a trained network's
# median refinement is (an untrained one's plans collide, and its refinements escalate).
_PHASES: tuple[tuple[object, str, str, object], ...] = (
    (RecedingHorizonPlanner, "_first_plan", "remainder", lambda *args, **kwargs: "first plan"),
    (RecedingHorizonPlanner, "_replan", "remainder", lambda *args, **kwargs: "refinement"),
    (planning, "prior_seeded_refinement", "remainder",
     lambda denoiser, tau_0, m, delta, *args, **kwargs: f"prior-seeded denoising from level {delta}, "
                                                          f"{len(tau_0)} trajectories (a refinement before its check)"),
    (PriorQualityCheck, "fires", "prior check", lambda *args, **kwargs: "prior check, one call"),
    (planning, "batched_candidates", "remainder", _draw_phase),
)


def _synchronise() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


class PlanningProfile:
    """Exclusive wall time (time.perf_counter) per section of every phase called while `installed()`.

    A section's time excludes the timed sections it calls; a phase's own time, and that of everything
    untimed it calls (the denoising loop, the posterior mean, resampling), is its remainder.
    """

    def __init__(self):
        self.calls: dict[str, list[dict[str, float]]] = {}
        self._children: list[float] = []  # time spent in timed callees, one entry per open timed call
        self._open: list[dict] = []  # the records of the open phases

    def _timed(self, function, section: str, phase=None):
        @functools.wraps(function)
        def timed(*args, **kwargs):
            if phase is not None:
                self._open.append({"phase": phase(*args, **kwargs), "work": work.snapshot(),
                                   **dict.fromkeys(SECTIONS, 0.0)})
            self._children.append(0.0)
            _synchronise()
            begin = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                _synchronise()
                elapsed = time.perf_counter() - begin
                own = elapsed - self._children.pop()
                if self._children:
                    self._children[-1] += elapsed
                for record in self._open:
                    record[section] += own
                if phase is not None:
                    record = self._open.pop()
                    record.update(total=elapsed, work=work.since(record["work"]))
                    self.calls.setdefault(record.pop("phase"), []).append(record)

        return timed

    @contextmanager
    def installed(self):
        with ExitStack() as stack:
            for owner, name, section in _SECTIONS:
                stack.enter_context(mock.patch.object(owner, name, self._timed(getattr(owner, name), section)))
            for owner, name, section, phase in _PHASES:
                stack.enter_context(mock.patch.object(owner, name, self._timed(getattr(owner, name), section, phase)))
            yield self

    def report(self, indent: str = "  ") -> None:
        order = ("refinement", "prior-seeded denoising from level", "prior check", "first plan", "rung")
        rank = {phase: next((i for i, p in enumerate(order) if phase.startswith(p)), len(order)) for phase in self.calls}
        for phase in sorted(self.calls, key=lambda p: (rank[p], p)):
            records = self.calls[phase]
            totals = [r["total"] * 1000 for r in records]
            mean = statistics.mean(totals)
            print(f"{indent}{phase}: {len(records)} calls, median {statistics.median(totals):8.2f} ms, "
                  f"mean {mean:8.2f} ms; where the mean goes:")
            parts = [f"{s} {1000 * statistics.mean(r[s] for r in records):.2f} ms "
                     f"({100000 * statistics.mean(r[s] for r in records) / mean:.0f}%)" for s in SECTIONS]
            print(f"{indent}  " + ", ".join(parts))
            counts = {item: statistics.mean(r["work"][item] for r in records) for item in work.WORK_ITEMS}
            print(f"{indent}  per call: {counts['network_calls']:.1f} network evaluations "
                  f"({counts['network_rows']:.1f} trajectories), {counts['cost_gradients']:.1f} cost gradients, "
                  f"{counts['nearest_queries']:.1f} nearest-point searches ({counts['nearest_points']:.0f} "
                  f"points), {counts['arm_predictions']:.1f} arm-predicted waypoints")


def profile_synthetic(settings: dict, observation: dict, episodes: int, steps: int) -> PlanningProfile:
    """The profile of `episodes` episodes of `steps` calls on the synthetic observation (after a warm-up
    episode), and of `episodes` batched draws of plans from noise there."""
    policy = _random_policy(settings)
    measure(policy, observation, 1, steps)
    profile = PlanningProfile()
    with profile.installed():
        measure(policy, observation, episodes, steps)  # its reset binds the timed network
        torch.manual_seed(0)
        with torch.inference_mode():
            context, cloud = policy._observe(observation, history=None)
            denoiser, c = policy.model.denoiser(), policy.config
            for _ in range(episodes):
                planning.batched_candidates(denoiser, context, cloud, c.escalation_candidates,
                                            c.num_diffusion_steps, c.horizon)
    return profile


def profile_task(checkpoint: str, task: str, episodes: int, inference: dict) -> tuple[PlanningProfile, list]:
    """The profile of CAPE's (Table I's row, the main job's `inference`) real validation episodes of
    `task`, after one warm-up episode; and their records."""
    from lerobot_cape.evaluation.methods import Job, method_settings
    from lerobot_cape.evaluation.reproduce import spread_episodes
    from lerobot_cape.evaluation.runner import run_job

    def run(seeds: tuple[int, ...], tag: str) -> list:
        job = Job("CAPE", task, seeds, method_settings("CAPE", task), "benchmark", inference=inference, tag=tag)
        with tempfile.TemporaryDirectory() as out:
            return run_job(checkpoint, job, Path(out), {"layout_split": "validation"}, show_progress=False)

    run(spread_episodes(1), "warmup")
    profile = PlanningProfile()
    with profile.installed():
        records = run(spread_episodes(episodes), "profile")
    return profile, records


def print_profiles(args, observation: dict, checkpoint: str | None, checkpoint_label: str) -> None:
    inference = main_job_config().get("inference", {})
    settings = {**METHODS["CAPE"], **inference}
    print(f"profile: CAPE with the main job's inference {json.dumps(inference)}, one torch thread "
          f"({torch.get_num_threads()}), 1-min load average {os.getloadavg()[0]:.2f}")
    print(f"synthetic slab, random network of the default size ({args.episodes} episodes of {args.steps} calls):")
    profile_synthetic(settings, observation, args.episodes, args.steps).report()
    if checkpoint:
        profile, records = profile_task(checkpoint, args.task, args.task_episodes, inference)
        outcomes = ", ".join(f"seed {r.seed} {r.outcome} in {r.steps} steps" for r in records)
        print(f"checkpoint {checkpoint_label}, {args.task_episodes} validation episodes of {args.task} "
              f"(after a warm-up episode; {outcomes}):")
        profile.report()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None,
                        help="a pretrained_model directory: also time real episodes of --task with it ('random': "
                             "a freshly initialised one of the default size, saved to a temporary folder)")
    parser.add_argument("--profile", action="store_true",
                        help="only print where CAPE's planning time goes (synthetic slab; with --checkpoint, "
                             "real episodes of --task too)")
    parser.add_argument("--points", type=int, default=2048, help="obstacle points in the cloud")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per planner (one first plan each)")
    parser.add_argument("--steps", type=int, default=21, help="select_action calls per episode")
    parser.add_argument("--task", default="hard_full", help="with --checkpoint: the env task of those episodes")
    parser.add_argument("--task-episodes", type=int, default=10, help="episodes of --task per row")
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch intra-op threads (default 1: batch-1 planning is latency-bound, more threads mostly wait)",
    )
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    torch.set_num_threads(args.threads)

    observation = _observation(args.points)
    with tempfile.TemporaryDirectory() as directory:
        checkpoint_label = args.checkpoint
        if args.checkpoint == "random":
            args.checkpoint = str(fresh_checkpoint(Path(directory)))
            checkpoint_label = f"random (freshly initialised, default size, untrained; saved in {args.checkpoint})"
        if args.profile:
            print_profiles(args, observation, args.checkpoint, checkpoint_label)
        else:
            _benchmark(args, observation, checkpoint_label)


def _benchmark(args, observation: dict, checkpoint_label: str) -> None:
    print(f"torch threads: {torch.get_num_threads()}, 1-min load average {os.getloadavg()[0]:.2f}, batch 1, "
          f"{args.points} points, network: random, default size")
    means = {}
    for method in ("CAPE (paper)", "CAPE", "MPD+Refine"):
        policy = _random_policy(METHODS[method])
        first, refinements = measure(policy, observation, args.episodes, args.steps)
        c = policy.config
        median_ms, means[method] = statistics.median(refinements) * 1000, statistics.mean(refinements) * 1000
        fired = sum(r > 0 for r in policy.refinement_rungs)
        check = f", check fired on {fired}/{len(policy.refinement_rungs)}" if c.prior_check else ""
        print(f"{method:13s} T = {c.num_diffusion_steps}, delta = {c.delta}, m = {c.m}, chi = {c.chi}, "
              f"geometry {c.collision_geometry}, best of {c.plan_candidates} plans from noise{check}")
        print(f"  refinement: median {median_ms:8.2f} ms ({1000 / median_ms:7.1f} Hz, target >= 100 Hz for CAPE), "
              f"mean {means[method]:8.2f} ms, of {len(refinements)}")
        print(f"  first plan: median {statistics.median(first) * 1000:8.2f} ms, of {len(first)}")
        for label, ms in measure_escalation(policy, observation, repeats=args.episodes):
            print(f"  escalation path, {label:55s} {ms:8.2f} ms")
    for method in ("CAPE (paper)", "CAPE"):
        print(f"mean refinement {method} / MPD+Refine: {means[method] / means['MPD+Refine']:5.3f} (target <= 0.25)")
    if args.checkpoint:
        inference = main_job_config().get("inference", {})
        print(f"checkpoint {checkpoint_label}, real episodes of {args.task}, the main job's inference "
              f"{json.dumps(inference)}:")
        task_means = {}
        for method in ("CAPE (paper)", "CAPE", "MPD+Refine"):
            first, refinements = measure_task(args.checkpoint, method, args.task, args.task_episodes, inference)
            median_ms, task_means[method] = statistics.median(refinements) * 1000, statistics.mean(refinements) * 1000
            print(f"{method:13s} on {args.task} ({args.task_episodes} validation episodes): refinement median "
                  f"{median_ms:8.2f} ms ({1000 / median_ms:7.1f} Hz), mean {task_means[method]:8.2f} ms, of "
                  f"{len(refinements)}; first plan median {statistics.median(first) * 1000:8.2f} ms")
        for method in ("CAPE (paper)", "CAPE"):
            print(f"mean refinement on {args.task} {method} / MPD+Refine: "
                  f"{task_means[method] / task_means['MPD+Refine']:5.3f} (target <= 0.25)")


if __name__ == "__main__":
    main()
