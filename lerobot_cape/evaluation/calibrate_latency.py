"""cape-calibrate-latency: what a unit of planning work costs on this machine, for the `modelled` latency.

    cape-calibrate-latency --policy-path results/train/checkpoints/last/pretrained_model \\
        --out latency_calibration.json

Runs real-time episodes (`evaluation.realtime`, each planner call's latency its wall time) of the given
rows on one task, one torch thread as the evaluation jobs run, and records every call's work
(`policy.work`: network passes, cost gradients, nearest-obstacle searches, ...) with its wall time. The
seconds per unit of work are fitted by non-negative least squares on the relative error, and the
command prints how closely the fitted model reproduces the measured times: on the calls it was fitted
on, and on every other call fitted without them. The file it writes is what `"latency": {"mode":
"modelled", "calibration": "<file>"}` in cape-reproduce's config reads; the results record its content.
The process's first call (lazy set-up) is left out, as LeRobot's latency tracker leaves out warm-up.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import nnls

from lerobot_cape.evaluation.realtime import (
    CALIBRATION_VERSION,
    UNIT_COSTS,
    LatencyModel,
    LatencySettings,
    PlannerCall,
    RealTimeExecutor,
)
from lerobot_cape.policy import work

DEFAULT_METHODS = ("CAPE", "MPD+Refine", "CAPE (paper)")


def measure_calls(policy_path: str | Path, methods, task: str, episodes: int,
                  env_kwargs: dict | None = None) -> list[tuple[str, PlannerCall]]:
    """(row, call) for every planner call of `episodes` real-time episodes of each row, latency = wall time."""
    from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors

    from lerobot_cape.evaluation.methods import METHODS, method_settings
    from lerobot_cape.evaluation.reproduce import spread_episodes
    from lerobot_cape.evaluation.runner import ENV_TYPE, load_policy

    torch.set_num_threads(1)  # as the evaluation jobs run
    executor = RealTimeExecutor(LatencySettings.from_config({"mode": "measured"}))
    env_cfg = make_env_config(ENV_TYPE, task=task, **(env_kwargs or {}))
    env = make_env(env_cfg, n_envs=1)[ENV_TYPE][0]
    calls = []
    for method in methods:
        if method not in METHODS:
            raise ValueError(f"methods: expected rows of {list(METHODS)}, got {method!r}")
        policy, preprocessor, postprocessor = load_policy(policy_path, env_cfg, method_settings(method, task))
        env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
        for seed in spread_episodes(episodes):
            torch.manual_seed(seed)
            episode = executor.run_episode(env, policy, env_preprocessor, env_postprocessor, preprocessor,
                                           postprocessor, seed)
            calls += [(method, call) for call in episode.calls]
    env.close()
    return calls[1:]


def _features(calls: list[PlannerCall]) -> np.ndarray:
    return np.array([[1.0, *(call.work[item] for item in work.WORK_ITEMS)] for call in calls])


def fit_unit_costs(calls: list[PlannerCall]) -> dict[str, float]:
    """Seconds per unit (`realtime.UNIT_COSTS`) minimising the calls' squared relative error, all >= 0."""
    if not calls:
        raise ValueError("calls: expected at least one measured planner call, got none")
    features, wall = _features(calls), np.array([call.latency_s for call in calls])
    costs, _ = nnls(features / wall[:, None], np.ones(len(calls)))
    return dict(zip(UNIT_COSTS, (float(c) for c in costs), strict=True))


def agreement(model: LatencyModel, calls: list[PlannerCall]) -> dict[str, float]:
    """How closely `model` reproduces the calls' wall times: |modelled / measured - 1| quantiles, the totals' ratio."""
    modelled = np.array([model.seconds(call.work) for call in calls])
    measured = np.array([call.latency_s for call in calls])
    relative = np.abs(modelled / measured - 1.0)
    return {"calls": len(calls), "median_relative_error": float(np.median(relative)),
            "p90_relative_error": float(np.quantile(relative, 0.9)), "max_relative_error": float(relative.max()),
            "total_ratio": float(modelled.sum() / measured.sum())}


def calibrate(calls: list[tuple[str, PlannerCall]]) -> dict:
    """The calibration file's content: unit costs from every call, and the fit's agreement on them and, for
    calls held out (every other call, predicted by a fit on the rest), on unseen calls."""
    planner_calls = [call for _, call in calls]
    unit_costs = fit_unit_costs(planner_calls)
    model = LatencyModel(unit_costs)
    held_out = LatencyModel(fit_unit_costs(planner_calls[0::2]))
    per_row = {}
    for method in dict.fromkeys(method for method, _ in calls):
        row = [call for m, call in calls if m == method]
        per_row[method] = {"calls": len(row),
                           "measured_mean_s": float(np.mean([c.latency_s for c in row])),
                           "modelled_mean_s": float(np.mean([model.seconds(c.work) for c in row]))}
    return {
        "version": CALIBRATION_VERSION,
        "unit_costs": unit_costs,
        "fit": {"in_sample": agreement(model, planner_calls),
                "held_out": agreement(held_out, planner_calls[1::2]) if len(planner_calls) > 1 else None,
                "rows": per_row},
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.platform()}",
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }


def report(calibration: dict) -> str:
    fit = calibration["fit"]
    lines = ["unit costs (seconds per unit):"]
    lines += [f"  {item:16s} {cost:.3e}" for item, cost in calibration["unit_costs"].items()]
    for name in ("in_sample", "held_out"):
        a = fit[name]
        if a is not None:
            lines.append(f"{name}: {a['calls']} calls, |modelled/measured - 1| median {a['median_relative_error']:.3f}"
                         f", 90th percentile {a['p90_relative_error']:.3f}, max {a['max_relative_error']:.3f}; "
                         f"total modelled/measured {a['total_ratio']:.3f}")
    lines += [f"  {method}: {row['calls']} calls, mean measured {1e3 * row['measured_mean_s']:.1f} ms, "
              f"modelled {1e3 * row['modelled_mean_s']:.1f} ms" for method, row in fit["rows"].items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", type=Path, required=True, help="a cape checkpoint")
    parser.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                        help=f"comma-separated rows to time (default: {','.join(DEFAULT_METHODS)})")
    parser.add_argument("--task", default="medium_full")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per row")
    parser.add_argument("--max-episode-steps", type=int, default=None)
    parser.add_argument("--point-cloud-size", type=int, default=None)
    parser.add_argument("--out", type=Path, default=Path("latency_calibration.json"))
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    env_kwargs = {name: value for name, value in (("max_episode_steps", args.max_episode_steps),
                                                  ("point_cloud_size", args.point_cloud_size)) if value is not None}
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    calls = measure_calls(args.policy_path, methods, args.task, args.episodes, env_kwargs)
    calibration = {**calibrate(calls), "policy_path": str(args.policy_path), "task": args.task,
                   "methods": methods, "episodes": args.episodes}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(calibration, indent=2))
    print(report(calibration))
    print(f"[cape-calibrate-latency] wrote {args.out}")


if __name__ == "__main__":
    main()
