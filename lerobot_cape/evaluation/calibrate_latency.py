"""cape-calibrate-latency: what a unit of planning work costs on this machine, for the `modelled` latency.

    cape-calibrate-latency --policy-path results/train/checkpoints/last/pretrained_model \\
        --dp-policy-path results/dp_guidance_h16_a8 --dp-policy-path results/dp_guidance_h32_a16 \\
        --out latency_calibration.json

Runs real-time episodes (`evaluation.realtime`, each planner call's latency its wall time) of the given
rows on one task, one torch thread as the evaluation jobs run, and records every call's work
(`policy.work`: network passes, cost gradients, nearest-obstacle searches, OMPL validity checks, ...)
with its wall time. The seconds per unit of work are fitted by non-negative least squares on the
relative error, one call overhead per kind of planner (`realtime.CALL_OVERHEADS`), and the command
prints how closely the fitted model reproduces the measured times: on the calls it was fitted on, on
every other call fitted without them, and per row. The file holds the unit costs of the kinds of
planner it timed (`realtime.ROW_UNIT_COSTS`: the cape rows, the DP rows with `--dp-policy-path`, the
OMPL rows); a row of another kind is refused under it. Each DP row is timed on the checkpoint of its own
chunk (`methods.METHODS`: DP (16, 8), DP+Guidance (32, 16)); a pass is priced per call and per waypoint, so
one set of unit costs prices both horizons. It is what `"latency": {"mode": "modelled",
"calibration": "<file>"}` in cape-reproduce's config reads; the results record its content. Each
row first runs one untimed episode (a freshly loaded policy's lazy set-up and network traces), as LeRobot's
latency tracker leaves out warm-up.

    cape-calibrate-latency --policy-path ... --dp-policy-path results/dp_guidance_h16_a8 \\
        --dp-policy-path results/dp_guidance_h32_a16 --methods DP,DP+Guidance \\
        --extend latency_calibration.json --out latency_calibration.json

`--extend FILE` adds the unit costs of the kinds of planner FILE lacks (e.g. the DP rows', timed once their
checkpoint exists), fitted with FILE's own unit costs held fixed: every latency modelled under FILE stays what
it was, so episodes already run under it keep their meaning. FILE's content is kept as it was; the extension's
fit is added under `extensions`. The extension's calls are timed in FILE's seconds: the cape network's passes
are timed again at FILE's batch sizes, and every timed call is divided by the median ratio of those passes to
FILE's table (`speed_check`), so an extension made on another machine, or under another load, than FILE prices
its rows as FILE's machine would have (the fit's agreement is unchanged by the scale).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import nnls

from lerobot_cape.evaluation.realtime import (
    CALIBRATION_VERSION,
    CALL_OVERHEADS,
    NETWORK_PASS_TABLE,
    ROW_UNIT_COSTS,
    RTC,
    LatencyModel,
    LatencySettings,
    PlannerCall,
    RealTimeExecutor,
)
from lerobot_cape.policy.work import NETWORK_PASSES_AT

# The denoising network's passes are timed at these batch sizes, and at any other a timed call used.
PASS_BATCH_SIZES = (1, 2, 4, 8, 16, 32, 64)

DEFAULT_METHODS = ("CAPE", "MPD+Refine", "CAPE (paper)", "OMPL (true geometry)", "OMPL (observed cloud)")
DP_METHODS = ("DP", "DP+Guidance")  # timed when --dp-policy-path gives their checkpoint


def dp_checkpoint_of(method: str, dp_policy_paths) -> Path:
    """The checkpoint a DP row is timed on: the one of `dp_policy_paths` (`cape_dp_guidance` checkpoints, one per
    chunk) trained with the row's (horizon, n_action_steps), or the only one given to a row that names none."""
    from lerobot_cape.evaluation.reproduce import checkpoint_dp_chunk, row_dp_chunk

    paths = [Path(p) for p in ([] if dp_policy_paths is None else [dp_policy_paths]
                               if isinstance(dp_policy_paths, str | Path) else dp_policy_paths)]
    if not paths:
        raise ValueError(f"dp_policy_path: expected a cape_dp_guidance checkpoint to time {method!r}, got none")
    wanted = row_dp_chunk(method)
    if wanted is None and len(paths) == 1:
        return paths[0]
    chunks = {path: checkpoint_dp_chunk(path) for path in paths}
    matching = [path for path, chunk in chunks.items() if chunk == wanted]
    if not matching:
        raise ValueError(f"dp_policy_path: expected a checkpoint with (horizon, n_action_steps) {wanted} for "
                         f"{method!r}, got {[f'{p}: {c}' for p, c in chunks.items()]}")
    return matching[0]


def measure_calls(policy_path: str | Path, methods, task: str, episodes: int,
                  env_kwargs: dict | None = None,
                  dp_policy_path: str | Path | list | None = None) -> list[tuple[str, PlannerCall]]:
    """(row, call) for every planner call of `episodes` real-time episodes of each row, latency = wall time;
    each DP row runs on its own checkpoint among `dp_policy_path` (`dp_checkpoint_of`), the rest on
    `policy_path`."""
    from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors

    from lerobot_cape.evaluation.methods import METHODS, method_settings
    from lerobot_cape.evaluation.reproduce import spread_episodes
    from lerobot_cape.evaluation.runner import ENV_TYPE, _EpisodeObserver, load_policy

    torch.set_num_threads(1)  # as the evaluation jobs run
    executor = RealTimeExecutor(LatencySettings.from_config({"mode": "measured"}))
    env_cfg = make_env_config(ENV_TYPE, task=task, **(env_kwargs or {}))
    env = make_env(env_cfg, n_envs=1)[ENV_TYPE][0]
    calls = []
    for method in methods:
        if method not in METHODS:
            raise ValueError(f"methods: expected rows of {list(METHODS)}, got {method!r}")
        path = dp_checkpoint_of(method, dp_policy_path) if method in DP_METHODS else policy_path
        policy, preprocessor, postprocessor = load_policy(path, env_cfg, method_settings(method, task))
        env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
        observer = _EpisodeObserver(policy, render=False, record_plans=False)  # the true-geometry planner's layout
        seeds = spread_episodes(episodes)
        # One untimed episode first: a freshly loaded policy traces its network at each batch size it meets and
        # sets up lazily on its first calls, which would time as calls several times their work.
        for timed, seed in ((False, seeds[0]), *((True, s) for s in seeds)):
            torch.manual_seed(seed)
            episode = executor.run_episode(env, policy, env_preprocessor, env_postprocessor, preprocessor,
                                           postprocessor, seed, on_reset=observer.on_reset)
            if timed:
                calls += [(method, call) for call in episode.calls]
    env.close()
    return calls


def batch_sizes(calls: list[PlannerCall]) -> list[int]:
    """Every batch size the network ran at in `calls`, with PASS_BATCH_SIZES."""
    used = {int(item[len(NETWORK_PASSES_AT):]) for call in calls for item, n in call.work.items()
            if item.startswith(NETWORK_PASSES_AT) and n}
    return sorted(used | set(PASS_BATCH_SIZES))


def time_network_passes(policy_path: str | Path, sizes, repeats: int = 30) -> dict[int, float]:
    """Seconds of one pass of the checkpoint's denoising network at each batch size (median of `repeats`, one
    torch thread, the path planning takes: the traced network on a conditioned context, no autograd)."""
    from lerobot_cape.policy.diffusion import TaskContext
    from lerobot_cape.policy.modeling_cape import CapePolicy

    torch.set_num_threads(1)
    model = CapePolicy.from_pretrained(str(policy_path)).eval().model
    config, generator = model.config, torch.Generator().manual_seed(0)
    table = {}
    for size in sizes:
        def draw(*shape):
            return torch.randn(*shape, generator=generator)

        with torch.no_grad():
            context = model.condition(TaskContext(draw(size, config.pose_dim), draw(size, config.pose_dim),
                                                  draw(size, config.history_length, config.pose_dim)))
            tau = draw(size, config.horizon, config.pose_dim)
            model.eps(tau, 1, context)  # the trace for this size, made on first use
            times = []
            for _ in range(repeats):
                started = time.perf_counter()
                model.eps(tau, 1, context)
                times.append(time.perf_counter() - started)
        table[size] = float(np.median(times))
    return table


def _columns(calls: list[PlannerCall]) -> list[str]:
    """The unit costs the calls can fit: every unit cost of each kind of planner among them."""
    kinds = dict.fromkeys(call.kind for call in calls)
    return list(dict.fromkeys(item for kind in kinds for item in ROW_UNIT_COSTS[kind]))


def _features(calls: list[PlannerCall], columns: list[str]) -> np.ndarray:
    return np.array([[float(item == CALL_OVERHEADS[call.kind]) if item in CALL_OVERHEADS.values()
                      else call.work.get(item, 0) for item in columns] for call in calls])


def fit_unit_costs(calls: list[PlannerCall], exercised_only: bool = False,
                   fixed: dict[str, float] | None = None,
                   network_pass_s: dict[int, float] | None = None) -> dict[str, float]:
    """Seconds per unit (`realtime.ROW_UNIT_COSTS` of the calls' kinds) minimising the calls' squared relative
    error, all >= 0. A unit no call counted fits as 0 (`unexercised` names them), or is left out if
    `exercised_only`. The units in `fixed` keep their given costs, and the network's passes cost what
    `network_pass_s` says (the calls' time they account for is taken off before the fit); neither is returned."""
    if not calls:
        raise ValueError("calls: expected at least one measured planner call, got none")
    fixed = fixed or {}
    columns = [item for item in _columns(calls) if item not in fixed]
    if exercised_only:
        columns = [item for item in columns if item not in unexercised(calls)]
    wall = np.array([call.latency_s for call in calls])
    fixed_columns = [item for item in _columns(calls) if item in fixed]
    accounted = (_features(calls, fixed_columns) @ np.array([fixed[item] for item in fixed_columns])
                 if fixed_columns else np.zeros(len(calls)))
    if network_pass_s:
        passes = LatencyModel({}, network_pass_s=network_pass_s)
        accounted = accounted + np.array([passes.network_seconds(call.work) for call in calls])
    costs, _ = nnls(_features(calls, columns) / wall[:, None], 1.0 - accounted / wall)
    return dict(zip(columns, (float(c) for c in costs), strict=True))


def unexercised(calls: list[PlannerCall]) -> list[str]:
    """The work items of the calls' kinds that none of them counted (their unit costs are not measured)."""
    overheads = set(CALL_OVERHEADS.values())
    return [item for item in _columns(calls) if item not in overheads and not any(c.work.get(item) for c in calls)]


def agreement(model: LatencyModel, calls: list[PlannerCall]) -> dict[str, float]:
    """How closely `model` reproduces the calls' wall times: |modelled / measured - 1| quantiles, the totals' ratio."""
    modelled = np.array([model.seconds(call.work, call.kind) for call in calls])
    measured = np.array([call.latency_s for call in calls])
    relative = np.abs(modelled / measured - 1.0)
    return {"calls": len(calls), "median_relative_error": float(np.median(relative)),
            "p90_relative_error": float(np.quantile(relative, 0.9)), "max_relative_error": float(relative.max()),
            "total_ratio": float(modelled.sum() / measured.sum())}


def calibrate(calls: list[tuple[str, PlannerCall]], network_pass_s: dict[int, float] | None = None) -> dict:
    """The calibration file's content: unit costs from every call (the network's passes at `network_pass_s`,
    timed by `time_network_passes`; needed when a cape row was timed), and the fit's agreement on them and,
    for calls held out (every other call, predicted by a fit on the rest), on unseen calls."""
    planner_calls = [call for _, call in calls]
    table = dict(network_pass_s or {})
    unit_costs = fit_unit_costs(planner_calls, network_pass_s=table)
    model = LatencyModel(unit_costs, network_pass_s=table)
    # Fitted on every other call; a unit cost those calls never exercise falls back to the full fit's.
    held_out = LatencyModel({**unit_costs, **fit_unit_costs(planner_calls[0::2], exercised_only=True,
                                                            network_pass_s=table)}, network_pass_s=table)
    return {
        "version": CALIBRATION_VERSION,
        "unit_costs": unit_costs,
        **({NETWORK_PASS_TABLE: {str(size): seconds for size, seconds in sorted(table.items())}} if table else {}),
        "fit": _fit(model, held_out, calls),
        "machine": _machine(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }


def extend(existing: dict, calls: list[tuple[str, PlannerCall]]) -> dict:
    """`existing` (a calibration's content) with the unit costs it lacks of the calls' kinds, fitted with its own
    held fixed, and the extension's fit (agreement on these calls, in sample and held out) under `extensions`."""
    table = LatencyModel.from_calibration(existing, "--extend").network_pass_s  # a valid calibration, this version
    fixed = existing["unit_costs"]
    planner_calls = [call for _, call in calls]
    added = fit_unit_costs(planner_calls, fixed=fixed, network_pass_s=table)
    if not added:
        rows = list(dict.fromkeys(method for method, _ in calls))
        raise ValueError(f"--extend: expected rows whose unit costs the calibration lacks, got {rows}, every one "
                         f"of whose unit costs it has")
    model = LatencyModel({**fixed, **added}, network_pass_s=table)
    held_out = LatencyModel({**fixed, **added, **fit_unit_costs(planner_calls[0::2], exercised_only=True,
                                                                  fixed=fixed, network_pass_s=table)},
                            network_pass_s=table)
    extension = {"unit_costs": added, "fit": _fit(model, held_out, calls), "machine": _machine(),
                 "torch_threads": torch.get_num_threads(), "torch": torch.__version__}
    return {**existing, "unit_costs": {**fixed, **added},
            "extensions": [*existing.get("extensions", []), extension]}


def _fit(model: LatencyModel, held_out: LatencyModel, calls: list[tuple[str, PlannerCall]]) -> dict:
    planner_calls = [call for _, call in calls]
    per_row = {}
    for method in dict.fromkeys(method for method, _ in calls):
        row = [call for m, call in calls if m == method]
        per_row[method] = {"calls": len(row),
                           "measured_mean_s": float(np.mean([c.latency_s for c in row])),
                           "modelled_mean_s": float(np.mean([model.seconds(c.work, c.kind) for c in row]))}
    return {"in_sample": agreement(model, planner_calls),
            "held_out": agreement(held_out, planner_calls[1::2]) if len(planner_calls) > 1 else None,
            "rows": per_row, "unexercised": unexercised(planner_calls)}


def speed_check(policy_path: str | Path, existing: dict) -> dict:
    """The cape network's passes timed now at `existing`'s batch sizes, and their ratio to its table: how much
    faster (< 1) or slower (> 1) this machine runs than the one `existing` was fitted on."""
    table = {int(size): seconds for size, seconds in existing[NETWORK_PASS_TABLE].items()}
    now = time_network_passes(policy_path, sorted(table))
    ratios = [now[size] / table[size] for size in sorted(table) if table[size] > 0]
    return {NETWORK_PASS_TABLE: {str(size): seconds for size, seconds in now.items()},
            "median_ratio": float(np.median(ratios)) if ratios else None}


def _machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.platform()}"


def report(calibration: dict) -> str:
    lines = ["unit costs (seconds per unit):"]
    lines += [f"  {item:16s} {cost:.3e}" for item, cost in calibration["unit_costs"].items()]
    if calibration.get(NETWORK_PASS_TABLE):
        lines.append("network pass (ms) by batch size: " + ", ".join(
            f"{size}: {1e3 * seconds:.2f}" for size, seconds in calibration[NETWORK_PASS_TABLE].items()))
    lines += _report_fit(calibration["fit"])
    for extension in calibration.get("extensions", []):
        lines.append(f"extended with {sorted(extension['unit_costs'])}, the rest held fixed:")
        lines += _report_fit(extension["fit"])
        check = extension.get("speed_check")
        if check and check.get("median_ratio") is not None:
            lines.append(f"speed check: the cape network's passes take {check['median_ratio']:.3f} x the "
                         f"calibration's (median over its batch sizes); the timed calls were divided by it, so the "
                         f"added unit costs are in the calibration's seconds")
    return "\n".join(lines)


def _report_fit(fit: dict) -> list[str]:
    lines = []
    for name in ("in_sample", "held_out"):
        a = fit[name]
        if a is not None:
            lines.append(f"{name}: {a['calls']} calls, |modelled/measured - 1| median {a['median_relative_error']:.3f}"
                         f", 90th percentile {a['p90_relative_error']:.3f}, max {a['max_relative_error']:.3f}; "
                         f"total modelled/measured {a['total_ratio']:.3f}")
    lines += [f"  {method}: {row['calls']} calls, mean measured {1e3 * row['measured_mean_s']:.1f} ms, "
              f"modelled {1e3 * row['modelled_mean_s']:.1f} ms" for method, row in fit["rows"].items()]
    if fit.get("unexercised"):
        lines.append(f"warning: no timed call counted {fit['unexercised']}; their unit costs are 0 here (time a "
                     f"row that does)")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", type=Path, required=True, help="a cape checkpoint")
    parser.add_argument("--dp-policy-path", type=Path, action="append", default=None,
                        help="a cape_dp_guidance checkpoint, once per (horizon, n_action_steps): the DP rows are "
                             "timed too (by default), each on the one of its row's chunk")
    parser.add_argument("--methods", default=None,
                        help=f"comma-separated rows to time (default: {','.join(DEFAULT_METHODS)}, and "
                             f"{','.join(DP_METHODS)} with --dp-policy-path)")
    parser.add_argument("--task", default="medium_full")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per row")
    parser.add_argument("--max-episode-steps", type=int, default=None)
    parser.add_argument("--point-cloud-size", type=int, default=None)
    parser.add_argument("--out", type=Path, default=Path("latency_calibration.json"))
    parser.add_argument("--extend", type=Path, default=None, metavar="FILE",
                        help="a calibration to add the timed rows' missing unit costs to, its own held fixed")
    args = parser.parse_args(argv)
    existing = None
    if args.extend is not None:
        if not args.extend.is_file():
            raise SystemExit(f"--extend: expected a calibration file, got {str(args.extend)!r}, no such file")
        existing = json.loads(args.extend.read_text())
    os.environ.setdefault("MUJOCO_GL", "egl")
    env_kwargs = {name: value for name, value in (("max_episode_steps", args.max_episode_steps),
                                                  ("point_cloud_size", args.point_cloud_size)) if value is not None}
    if args.methods is None:
        methods = [*DEFAULT_METHODS, *(DP_METHODS if args.dp_policy_path is not None else ())]
    else:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if existing is not None:
        LatencyModel.from_calibration(existing, str(args.extend))  # refused before anything is timed
    calls = measure_calls(args.policy_path, methods, args.task, args.episodes, env_kwargs, args.dp_policy_path)
    timed = {"policy_path": str(args.policy_path), "task": args.task,
             "dp_policy_path": None if args.dp_policy_path is None else
             {m: str(dp_checkpoint_of(m, args.dp_policy_path)) for m in methods if m in DP_METHODS},
             "methods": methods, "episodes": args.episodes}
    if existing is None:
        rtc = [call for _, call in calls if call.kind == RTC]
        table = time_network_passes(args.policy_path, batch_sizes(rtc)) if rtc else None
        calibration = {**calibrate(calls, table), **timed}
    else:
        # In FILE's seconds: this machine's calls scaled by how fast the cape network runs here against FILE's
        # table, timed now, in the same conditions as the calls (a file without that table is taken as is).
        check = speed_check(args.policy_path, existing) if existing.get(NETWORK_PASS_TABLE) else None
        if check is not None:
            calls = [(method, dataclasses.replace(call, latency_s=call.latency_s / check["median_ratio"]))
                     for method, call in calls]
        calibration = extend(existing, calls)
        calibration["extensions"][-1].update(timed)
        if check is not None:
            calibration["extensions"][-1]["speed_check"] = check
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # Written whole, then moved into place: an interrupted write never leaves half a calibration.
    partial = args.out.with_name(args.out.name + ".partial")
    partial.write_text(json.dumps(calibration, indent=2))
    partial.replace(args.out)
    print(report(calibration))
    print(f"[cape-calibrate-latency] wrote {args.out}")


if __name__ == "__main__":
    main()
