"""Turns episode records into the paper's tables and figures: JSON, Markdown and PNG.

Outcomes, rates and path metrics are the env's (`envs.metrics`); this module only groups and formats them.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from lerobot_cape.envs.metrics import outcome_rates
from lerobot_cape.evaluation.methods import (
    METHODS,
    MOVING_TASKS,
    ORACLE,
    PAPER_TABLE,
    REALTIME_CELLS,
    ROWS,
    TABLE_CELLS,
)

PLAN_TIMING = ("first_plan_ms", "replan_ms", "replan_median_ms", "plans_per_episode")


def load_records(results_dir: Path, job_names: Iterable[str] | None = None) -> list[dict]:
    """The episode records in `results_dir`; with `job_names`, only those jobs' (a job's name spells out all
    its settings, so an earlier run into the same folder with other settings, whose files stay there to be
    resumed, is left out of this run's tables)."""
    episodes = results_dir / "episodes"
    paths = sorted(episodes.glob("*.jsonl")) if job_names is None else [episodes / f"{n}.jsonl" for n in job_names]
    records = []
    for path in paths:
        if path.exists():
            records += [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return records


def summarise(records: list[dict]) -> dict:
    """SR/CR/NCR, hand-only collision share and refinement frequency of a group of episodes."""
    n = len(records)
    refinements = [t for r in records for t in r["refinement_s"]]
    first_plans = [t for r in records for t in r["first_plan_s"]]
    collisions = [r for r in records if r["outcome"] == "collision"]
    successes = [r for r in records if r["outcome"] == "success"]

    def success_mean(key: str) -> float | None:
        # Over successful episodes only: a collision cuts the path short, which would read as a shorter path.
        values = [r[key] for r in successes if r.get(key) is not None]
        return float(np.mean(values)) if values else None

    return {
        "episodes": n,
        "seeds": sorted(r["seed"] for r in records),
        **outcome_rates(records),
        "hand_collision_share": (sum(r["hand_collision"] for r in collisions) / len(collisions)) if collisions else None,
        "refinement_hz": (1.0 / float(np.mean(refinements))) if refinements else None,
        "refinements": len(refinements),
        "first_plan_ms": 1000.0 * float(np.mean(first_plans)) if first_plans else None,
        "mean_steps": float(np.mean([r["steps"] for r in records])),
        "path_length_m": success_mean("path_length"),
        "turning_angle_rad": success_mean("turning_angle"),
        "mean_squared_jerk": success_mean("mean_squared_jerk"),
        "replan_ms": 1000.0 * float(np.mean(refinements)) if refinements else None,
        "replan_median_ms": 1000.0 * float(np.median(refinements)) if refinements else None,
        "plans_per_episode": (len(refinements) + len(first_plans)) / n,
    }


def group(records: list[dict], study: str) -> dict[tuple, list[dict]]:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        if r["study"] == study:
            settings = {k: v for k, v in r["overrides"].items() if k != "planner"}
            if r.get("latency_mode") is not None:  # the same settings with and without a latency are two groups
                settings.update(latency_mode=r["latency_mode"], latency_periods=r.get("latency_periods"))
            settings = tuple(sorted(settings.items()))
            groups[(r["method"], r["task"], settings)].append(r)
    return groups


def _cell(summary: dict | None) -> str:
    return "-" if summary is None else f"{summary['SR']:.2f}/{summary['CR']:.2f}/{summary['NCR']:.2f}"


def table_one(records: list[dict]) -> dict:
    """{method: {"cells": {task: summary}, "hz": refinement frequency over all its cells}}."""
    # By method and cell alone: a row's settings are METHODS' (the CAPE rows' include EXTENDED_INFERENCE), so
    # grouping by the settings as the sweeps do would leave those rows out.
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        if r["study"] == "table":
            groups[(r["method"], r["task"])].append(r)
    table = {}
    for method in METHODS:
        cells = {c.task: summarise(groups[(method, c.task)]) for c in TABLE_CELLS if groups.get((method, c.task))}
        all_records = [r for c in TABLE_CELLS for r in groups.get((method, c.task), [])]
        if cells:
            table[method] = {"cells": cells, "hz": summarise(all_records)["refinement_hz"],
                             "timing": {k: summarise(all_records)[k] for k in PLAN_TIMING}}
    return table


def table_one_markdown(table: dict) -> str:
    header = "| Policy | " + " | ".join(f"{c.title} ({c.regime})" for c in TABLE_CELLS) + " | Refine Hz |"
    lines = [header, "|" + "---|" * (len(TABLE_CELLS) + 2)]
    for method, row in table.items():
        hz = "N/A" if row["hz"] is None or METHODS[method]["planner"] == "mpd" else f"{row['hz']:.2f}"
        lines.append(f"| {method} | " + " | ".join(_cell(row["cells"].get(c.task)) for c in TABLE_CELLS) + f" | {hz} |")
    for method in table:
        if method not in PAPER_TABLE:  # rows the paper has not (the classical anchors)
            continue
        paper = PAPER_TABLE[method]
        hz = "N/A" if paper["hz"] is None else f"{paper['hz']:.2f}"
        name = method.removesuffix(" (paper)")  # the paper's own numbers, under the paper's name
        lines.append(f"| {name}, paper's Table I | " + " | ".join(paper["cells"]) + f" | {hz} |")
    episodes = sorted({s["episodes"] for row in table.values() for s in row["cells"].values()})
    lines.append("")
    lines.append(f"Values are SR/CR/NCR; episodes per cell: {', '.join(map(str, episodes))}. "
                 "Refine Hz = 1 / mean wall time of one refinement (network + guidance), measured in these runs.")
    return "\n".join(lines)


def collisions_markdown(table: dict) -> str:
    """Where collisions come from: the paper's guidance covers only the end-effector sphere, so a collision
    with the hand uninvolved is the arm's links (forearm, elbow) sweeping through an obstacle."""
    header = "| Policy | " + " | ".join(f"{c.title} ({c.regime})" for c in TABLE_CELLS) + " |"
    lines = [header, "|" + "---|" * (len(TABLE_CELLS) + 1)]
    for method, row in table.items():
        cells = []
        for c in TABLE_CELLS:
            s = row["cells"].get(c.task)
            if s is None:
                cells.append("-")
                continue
            collisions = round(s["CR"] * s["episodes"])
            hand = round((s["hand_collision_share"] or 0.0) * collisions)
            cells.append(f"{collisions} ({hand} hand, {collisions - hand} arm only)")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Collisions per cell; \"hand\": the hand or fingers touched an obstacle (the part the "
                 "guidance's sphere covers), \"arm only\": only the links did.")
    return "\n".join(lines)


def _quality(summary: dict | None) -> str:
    if summary is None or summary["path_length_m"] is None:
        return "-"
    return f"{summary['path_length_m']:.2f} / {summary['turning_angle_rad']:.1f} / {summary['mean_squared_jerk']:.0f}"


def quality_markdown(table: dict) -> str:
    """Executed TCP path length, summed turning angle and mean squared jerk (metrics.py), per cell."""
    header = "| Policy | " + " | ".join(f"{c.title} ({c.regime})" for c in TABLE_CELLS) + " |"
    lines = [header, "|" + "---|" * (len(TABLE_CELLS) + 1)]
    for method, row in table.items():
        lines.append(f"| {method} | " + " | ".join(_quality(row["cells"].get(c.task)) for c in TABLE_CELLS) + " |")
    lines.append("")
    lines.append("Path length (m) / summed turning angle (rad) / mean squared jerk (m^2/s^6) of the executed TCP "
                 "path, means over each method's successful episodes (\"-\": none succeeded).")
    return "\n".join(lines)


def planning_time_markdown(table: dict) -> str:
    """Wall time per plan: the first plan and every later one (a refinement or re-plan), over all cells."""
    lines = ["| Policy | first plan (ms) | later plans, mean (ms) | later plans, median (ms) | plans per episode |",
             "|---|---|---|---|---|"]

    def ms(value: float | None) -> str:
        return "-" if value is None else f"{value:.1f}"

    for method, row in table.items():
        t = row["timing"]
        lines.append(f"| {method} | {ms(t['first_plan_ms'])} | {ms(t['replan_ms'])} | {ms(t['replan_median_ms'])} "
                     f"| {t['plans_per_episode']:.1f} |")
    lines.append("")
    lines.append("Measured in these runs, on this machine, with the other evaluation jobs sharing its cores.")
    return "\n".join(lines)


def sweep_markdown(records: list[dict], study: str, key: str) -> str:
    groups = group(records, study)
    if not groups:
        return ""
    lines = [f"| method | task | {key} | episodes | SR/CR/NCR |", "|---|---|---|---|---|"]
    # Only the settings the study varies: the rows' shared ones (geometry, candidates, ...) say nothing here.
    values: dict[str, set] = {}
    for _method, _task, settings in groups:
        for k, v in settings:
            values.setdefault(k, set()).add(str(v))
    swept = {k for k, vs in values.items() if len(vs) > 1}
    for (method, task, settings), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], str(kv[0][2]))):
        s = summarise(rs)
        value = ", ".join(f"{k}={v}" for k, v in settings if k in swept) or "default"
        lines.append(f"| {method} | {task} | {value} | {s['episodes']} | {_cell(s)} |")
    return "\n".join(lines)


SWEEP_PREFIX = "sweep_"  # a validation sweep's study (`reproduce._sweep_jobs`)


def swept_settings(records: list[dict], grid: dict | None = None) -> list[str]:
    """The settings a sweep varies: those its grid's axes name (an axis of objects names their keys), else,
    without the grid, those whose value differs between its records."""
    if grid:
        keys = []
        for stage in grid if isinstance(grid, list) else [grid]:  # a list of grids: a staged sweep's
            for axis, values in stage.items():
                keys += list(values[0]) if values and isinstance(values[0], dict) else [axis]
        return list(dict.fromkeys(keys))
    values: dict[str, set] = defaultdict(set)
    for r in records:
        for k, v in r["overrides"].items():
            values[k].add(json.dumps(v))
    return sorted(k for k, vs in values.items() if len(vs) > 1 and k != "planner")


def _plan_times(records: list[dict]) -> list[float]:
    return [t for r in records for t in (*r["first_plan_s"], *r["refinement_s"])]


def modelled_ms_per_call(records: list[dict], model) -> float | None:
    """The planning call of these episodes priced at a latency calibration (`realtime.LatencyModel`): the mean
    call's counted work at its unit costs, as the real-time executor would charge it; None without the counts
    (or, from before they were kept, the batch sizes of the network's passes, which the model prices)."""
    from lerobot_cape.evaluation.realtime import planner_kind_of
    from lerobot_cape.policy.work import NETWORK_PASSES_AT

    calls = sum(len(r["first_plan_s"]) + len(r["refinement_s"]) for r in records)
    if not calls or any(r.get("work") is None for r in records):
        return None
    if any(r["work"].get("network_calls") and not any(k.startswith(NETWORK_PASSES_AT) for k in r["work"])
           for r in records):
        return None
    total: dict[str, int] = defaultdict(int)
    for r in records:
        for item, n in r["work"].items():
            total[item] += n
    kinds = {planner_kind_of(r["overrides"]["planner"]) for r in records}
    if len(kinds) != 1:
        raise ValueError(f"records: expected one kind of planner to price, got {sorted(kinds)}")
    return 1000.0 * model.seconds({item: n / calls for item, n in total.items()}, kinds.pop())


def sweep_summary(records: list[dict], grid: dict | None = None, model=None) -> dict:
    """One sweep's points and each method's best: {"settings": swept names, "tasks", "points": [...], "best"}.

    A point is a method at one value of the swept settings, on every task of the sweep: SR/CR/NCR per task,
    the mean SR over its tasks (each task counts once), and the wall time of a planning call (mean over every
    call of its episodes) and per episode; with `model` (a latency calibration), also the mean call priced at it
    (`modelled_ms_per_call`: what the real-time table charges). The best point of a method has the highest mean
    SR; a tie goes to the faster call, then to the fewer planning seconds per episode.
    """
    keys = swept_settings(records, grid)
    tasks = list(dict.fromkeys(r["task"] for r in records))
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        groups[(r["method"], json.dumps([r["overrides"].get(k) for k in keys]))].append(r)
    points = []
    for (method, values), rs in groups.items():
        cells = {task: summarise([r for r in rs if r["task"] == task]) for task in tasks
                 if any(r["task"] == task for r in rs)}
        times = _plan_times(rs)
        latencies = [s for r in rs for s in (r.get("latency_s") or [])]
        points.append({
            "method": method,
            "settings": dict(zip(keys, json.loads(values), strict=True)),
            "cells": cells,
            "episodes": len(rs),
            "mean_SR": float(np.mean([c["SR"] for c in cells.values()])),
            "plan_ms_per_call": 1000.0 * float(np.mean(times)) if times else None,
            "plan_s_per_episode": sum(times) / len(rs),
            "latency_ms_per_call": 1000.0 * float(np.mean(latencies)) if latencies else None,
            "modelled_ms_per_call": None if model is None else modelled_ms_per_call(rs, model),
        })
    best = {}
    for method in dict.fromkeys(p["method"] for p in points):
        own = [p for p in points if p["method"] == method]
        # A point that misses a task or part of one (a run cut short) would be judged on other episodes than the
        # rest: only complete ones compete, each task with as many episodes as any point has of it.
        own = [p for p in own if _complete(p, points, tasks)] or own
        ranked = sorted(own, key=lambda p: (-round(p["mean_SR"], 9), p["plan_ms_per_call"] or 0.0,
                                            p["plan_s_per_episode"]))
        chosen = ranked[0]
        tied = [p for p in own if round(p["mean_SR"], 9) == round(chosen["mean_SR"], 9)]
        why = f"highest mean SR over {', '.join(tasks)} ({chosen['mean_SR']:.2f})"
        if len(tied) > 1:
            why += f", tied with {len(tied) - 1} other point(s): the fastest planning call"
        best[method] = {"settings": chosen["settings"], "mean_SR": chosen["mean_SR"],
                        "plan_ms_per_call": chosen["plan_ms_per_call"], "why": why}
    return {"settings": keys, "tasks": tasks, "points": points, "best": best}


def _complete(point: dict, points: list[dict], tasks: list[str]) -> bool:
    def episodes(p: dict, task: str) -> int:
        return p["cells"][task]["episodes"] if task in p["cells"] else 0

    return all(episodes(point, t) == max(episodes(p, t) for p in points) > 0 for t in tasks)


def sweep_summaries(records: list[dict], sweeps: dict | None = None, model=None) -> dict:
    """{sweep name: `sweep_summary`} for every sweep with records; `sweeps`: the run's config["sweeps"]
    (for the grids' setting names); `model`: a latency calibration to price the planning calls at."""
    sweeps = sweeps or {}
    names = list(dict.fromkeys([*sweeps, *(r["study"].removeprefix(SWEEP_PREFIX) for r in records
                                          if r["study"].startswith(SWEEP_PREFIX))]))
    summaries = {}
    for name in names:
        grid = sweeps.get(name, {}).get("grid")
        rs = [r for r in records if r["study"] == SWEEP_PREFIX + name]
        if grid:
            # Records of a point the grid no longer has (an earlier, larger grid's) are not this sweep's.
            from lerobot_cape.evaluation.reproduce import sweep_points

            points = sweep_points(name, grid)
            rs = [r for r in rs if any(all(r["overrides"].get(k) == v for k, v in p.items()) for p in points)]
        if rs:
            summaries[name] = sweep_summary(rs, grid, model)
    return summaries


def _value(v) -> str:
    return json.dumps(v)  # null (OMPL's re-plan rule without m), 0.25, [8, 16]


def sweep_table_markdown(name: str, summary: dict) -> str:
    """One sweep's table: a row per point, SR/CR/NCR per task, mean SR and planning time; then each
    method's best point and why."""
    keys, tasks = summary["settings"], summary["tasks"]
    latency = any(p["latency_ms_per_call"] is not None for p in summary["points"])
    priced = any(p.get("modelled_ms_per_call") is not None for p in summary["points"])
    header = ["method", *keys, *(f"{t} SR/CR/NCR" for t in tasks), "mean SR", "plan ms per call",
              "plan s per episode", *(["latency ms per call"] if latency else []),
              *(["modelled ms per call"] if priced else []), "episodes"]
    lines = [f"### Sweep `{name}`", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]

    def ms(value):
        return "-" if value is None else f"{value:.1f}"

    for p in summary["points"]:
        row = [p["method"], *(_value(p["settings"][k]) for k in keys), *(_cell(p["cells"].get(t)) for t in tasks),
               f"{p['mean_SR']:.2f}", ms(p["plan_ms_per_call"]), f"{p['plan_s_per_episode']:.2f}",
               *([ms(p["latency_ms_per_call"])] if latency else []),
               *([ms(p.get("modelled_ms_per_call"))] if priced else []), str(p["episodes"])]
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    for method, best in summary["best"].items():
        setting = ", ".join(f"{k}={_value(v)}" for k, v in best["settings"].items())
        lines.append(f"Best {method}: {setting} ({best['why']}).")
    return "\n".join(lines)


def sweeps_markdown(summaries: dict) -> str:
    if not summaries:
        return ""
    return "\n\n".join(sweep_table_markdown(name, summary) for name, summary in summaries.items()) + (
        "\n\nValues are SR/CR/NCR; mean SR over the sweep's tasks, each counted once; planning times are "
        "wall times of the policy's planning calls in these runs, on this machine. The best point of a row has "
        "the highest mean SR, a tie going to the faster call.")


def m_delta_markdown(records: list[dict]) -> str:
    """The paper's m x delta table (SR/CR); the 'Noise' column is MPD+Refine with the same m."""
    groups = group(records, "m_delta")
    if not groups:
        return ""
    cells: dict[tuple[int, str], dict] = {}
    for (method, _task, settings), rs in groups.items():
        settings = dict(settings)
        delta = "Noise" if METHODS[method]["planner"] == "mpd_refine" else str(settings["delta"])
        cells[(settings["m"], delta)] = summarise(rs)
    ms = sorted({m for m, _ in cells})
    deltas = sorted({d for _, d in cells if d != "Noise"}, key=int) + (["Noise"] if any(d == "Noise" for _, d in cells) else [])
    lines = ["| m \\ delta | " + " | ".join(deltas) + " |", "|" + "---|" * (len(deltas) + 1)]
    for m in ms:
        row = [f"{cells[(m, d)]['SR']:.2f}/{cells[(m, d)]['CR']:.2f}" if (m, d) in cells else "-" for d in deltas]
        lines.append(f"| {m} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def plot_sr_vs_lambda(records: list[dict], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = group(records, "lambda")
    if not groups:
        return False
    tasks = sorted({task for _, task, _ in groups})
    space = next(iter(groups.values()))[0].get("inference", {}).get("guidance_space", "normalized")
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=False):
        for method in ("CAPE", "MPD+Refine", "MPD"):
            points = sorted((dict(s)["guidance_scale"], summarise(rs)["SR"]) for (m, t, s), rs in groups.items()
                            if m == method and t == task)
            if points:
                ax.plot(*zip(*points, strict=False), marker="o", label=method)
        ax.set_xscale("log")
        ax.set_xlabel(f"guidance strength $\\lambda$ (guidance_space={space})")
        ax.set_ylabel("success rate")
        ax.set_ylim(0, 1.02)
        ax.set_title(task)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


# --- Real time (issue 21): each row with and without its planning time, the forced-latency sweep, SR by the
# obstacles' speed. Records come from `realtime.RealTimeExecutor` (latency_mode, latency_s, held_s, ...).

REALTIME = "realtime"  # each row without latency and at its own modelled latency
LATENCY_SWEEP = "latency_sweep"  # some rows at a latency forced to so many control periods
# The moving scenes draw their obstacles' speeds from 0.1 - 0.3 m/s (`moving_layouts`): three equal bins over it.
SPEED_EDGES: tuple[float, ...] = tuple(np.linspace(0.1, 0.3, 4).tolist())


def _own_latency(record: dict) -> bool:
    """The row's own planning time charged: modelled (or measured, where a run chose that), not forced."""
    return record.get("latency_mode") not in (None, "fixed")


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def realtime_summary(records: list[dict]) -> dict:
    """`summarise` plus what a latency changes: the mean planner call's latency (ms, over every call; None
    without latency), the mean seconds per episode without a new target, and the median time to the goal."""
    latencies = [t for r in records for t in (r.get("latency_s") or [])]
    to_goal = [r["time_to_goal_s"] for r in records
               if r["outcome"] == "success" and r.get("time_to_goal_s") is not None]
    return {
        **summarise(records),
        "mean_latency_ms": 1000.0 * float(np.mean(latencies)) if latencies else None,
        "held_s": _mean([r["held_s"] for r in records if r.get("held_s") is not None]),
        "time_to_goal_median_s": float(np.median(to_goal)) if to_goal else None,
    }


def realtime_table(records: list[dict]) -> dict:
    """{method: {task: {"none": summary, "own": summary}}} over REALTIME_CELLS, rows in ROWS order, only the
    cells (and kinds) with records.

    "none": the synchronous rollout: the realtime study's job or, on a static task that is also a Table I
    cell, Table I's own job (the same episodes, run once). "own": the row's own latency. Only the rows the
    realtime study ran, so a run of Table I alone has no real-time table.
    """
    rows = {r["method"] for r in records if r["study"] == REALTIME}
    tasks = {c.task for c in REALTIME_CELLS}
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        if r["method"] not in rows or r["task"] not in tasks or r["study"] not in (REALTIME, "table"):
            continue
        if r.get("latency_mode") is None:
            groups[(r["method"], r["task"], "none", r["study"])].append(r)
        elif r["study"] == REALTIME and _own_latency(r):
            groups[(r["method"], r["task"], "own", REALTIME)].append(r)
    table = {}
    for method in ROWS:
        cells = {}
        for c in REALTIME_CELLS:
            # The realtime study's own no-latency job if it ran one, else Table I's: never both, which would
            # count the same seeds twice.
            kinds = {"none": groups.get((method, c.task, "none", REALTIME))
                     or groups.get((method, c.task, "none", "table")),
                     "own": groups.get((method, c.task, "own", REALTIME))}
            cell = {kind: realtime_summary(rs) for kind, rs in kinds.items() if rs}
            if cell:
                cells[c.task] = cell
        if cells:
            table[method] = cells
    return table


def _cells_header(cells, first: str = "Policy") -> list[str]:
    return [f"| {first} | " + " | ".join(f"{c.title} ({c.regime})" for c in cells) + " |",
            "|" + "---|" * (len(cells) + 1)]


def _sr(summary: dict | None) -> str:
    return "-" if summary is None else f"{summary['SR']:.2f}"


def _number(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _timing(summary: dict | None) -> str:
    if summary is None:
        return "-"
    return (f"{_number(summary['mean_latency_ms'], 0)} / {_number(summary['held_s'], 2)} / "
            f"{_number(summary['time_to_goal_median_s'], 1)}")


def realtime_markdown(table: dict) -> str:
    """The real-time table: SR without latency next to SR at the row's own latency, then the outcomes and the
    timing at its own latency, one column per REALTIME_CELLS cell."""
    if not table:
        return ""

    def rows(cell_text, own_only: bool = False) -> list[str]:
        # At own latency, only the rows that ran with one (not the OMPL oracle).
        return [f"| {method} | " + " | ".join(cell_text(cells.get(c.task) or {}) for c in REALTIME_CELLS) + " |"
                for method, cells in table.items()
                if not own_only or any("own" in cell for cell in cells.values())]

    def arrow(cell: dict) -> str:
        return "-" if not cell else f"{_sr(cell.get('none'))} → {_sr(cell.get('own'))}"

    episodes = sorted({s["episodes"] for cells in table.values() for cell in cells.values() for s in cell.values()})
    return "\n".join([
        "### SR: no latency → own modelled latency", "", *_cells_header(REALTIME_CELLS), *rows(arrow), "",
        "### SR/CR/NCR at own latency", "", *_cells_header(REALTIME_CELLS), *rows(lambda c: _cell(c.get("own")), True), "",
        "### Mean latency (ms) / held (s) / median time to goal (s), at own latency", "",
        *_cells_header(REALTIME_CELLS), *rows(lambda c: _timing(c.get("own")), True), "",
        f"No latency: the synchronous rollout (a static Table I cell shares Table I's episodes); own latency: each "
        f"planner call's modelled time charged in simulated time, the arm holding or finishing the last plan "
        f"meanwhile (\"held\": seconds per episode with no new target). The OMPL oracle plans against the "
        f"obstacles' known motion from t = 0 and runs without latency. \"-\": not run. Episodes per cell: "
        f"{', '.join(map(str, episodes))}.",
    ])


def _ordered_tasks(tasks) -> list[str]:
    """REALTIME_CELLS' order, any other task after them."""
    order = [c.task for c in REALTIME_CELLS]
    return sorted(set(tasks), key=lambda t: (order.index(t) if t in order else len(order), t))


def _task_title(task: str) -> str:
    cell = next((c for c in REALTIME_CELLS if c.task == task), None)
    return task if cell is None else f"{cell.title} ({cell.regime})"


def _periods(value: float) -> str:
    return f"{value:g}"  # the JSON key of a forced latency: "0", "1", "2.5"


def latency_sweep_table(records: list[dict]) -> dict:
    """{method: {task: {periods: summary}}}: the latency sweep's rows under a latency forced to so many control
    periods (as text, JSON's keys, in increasing order); rows in ROWS order, tasks in REALTIME_CELLS'."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        if r["study"] != LATENCY_SWEEP:
            continue
        if r.get("latency_mode") != "fixed" or r.get("latency_periods") is None:
            raise ValueError(f"latency_mode, latency_periods: expected 'fixed' and a number of control periods in "
                             f"study {LATENCY_SWEEP!r}, got {r.get('latency_mode')!r} and {r.get('latency_periods')!r} "
                             f"({r['method']} on {r['task']}, seed {r['seed']})")
        groups[(r["method"], r["task"], float(r["latency_periods"]))].append(r)
    table = {}
    for method in ROWS:
        cells = {}
        for task in _ordered_tasks(t for m, t, _ in groups if m == method):
            periods = sorted(p for m, t, p in groups if (m, t) == (method, task))
            cells[task] = {_periods(p): realtime_summary(groups[(method, task, p)]) for p in periods}
        if cells:
            table[method] = cells
    return table


def latency_sweep_markdown(table: dict) -> str:
    """One table per task: a row per method, SR/CR/NCR per forced latency."""
    if not table:
        return ""
    lines = []
    for task in _ordered_tasks(t for cells in table.values() for t in cells):
        periods = sorted({p for cells in table.values() for p in cells.get(task, {})}, key=float)
        lines += [f"### {_task_title(task)}", "",
                  "| Policy \\ latency (control periods) | " + " | ".join(periods) + " |",
                  "|" + "---|" * (len(periods) + 1)]
        for method, cells in table.items():
            if task in cells:
                lines.append(f"| {method} | " + " | ".join(_cell(cells[task].get(p)) for p in periods) + " |")
        lines.append("")
    lines.append("Values are SR/CR/NCR with every planner call's latency forced to that many control periods, "
                 "the arm holding or finishing the last plan meanwhile.")
    return "\n".join(lines)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    _pyplot().close(fig)


def plot_sr_vs_latency(records: list[dict], path: Path) -> bool:
    """SR against the forced latency, a subplot per task and a line per method; False (no file) without
    latency sweep records."""
    table = latency_sweep_table(records)
    if not table:
        return False
    plt = _pyplot()
    tasks = _ordered_tasks(t for cells in table.values() for t in cells)
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for method, cells in table.items():
            if task in cells:
                points = sorted((float(p), s["SR"]) for p, s in cells[task].items())
                ax.plot(*zip(*points, strict=True), marker="o", label=method)
        ax.set(xlabel="forced latency (control periods)", ylabel="success rate", ylim=(0, 1.02),
               title=_task_title(task))
        ax.grid(alpha=0.3)
        ax.legend()
    _save(fig, path)
    return True


def speed_bin(speed: float) -> int:
    """Which SPEED_EDGES bin a speed falls in (each closed on the left, the last on both sides); a speed
    beyond the range counts in the end bin."""
    return int(np.clip(np.searchsorted(SPEED_EDGES, speed, side="right") - 1, 0, len(SPEED_EDGES) - 2))


def speed_table(records: list[dict]) -> dict:
    """{method: {task: [{"low", "high", "episodes", "SR"} per bin]}}: SR by each episode's fastest obstacle,
    at the row's own latency on the moving scenes (SR None in an empty bin)."""
    groups: dict[tuple, list[list[dict]]] = defaultdict(lambda: [[] for _ in SPEED_EDGES[1:]])
    for r in records:
        if r["study"] == REALTIME and r["task"] in MOVING_TASKS and _own_latency(r) and r.get("obstacle_speeds"):
            groups[(r["method"], r["task"])][speed_bin(max(r["obstacle_speeds"]))].append(r)
    table = {}
    for method in ROWS:
        tasks = [t for t in MOVING_TASKS if (method, t) in groups]
        if tasks:
            table[method] = {t: [{"low": low, "high": high, "episodes": len(rs),
                                  "SR": outcome_rates(rs)["SR"] if rs else None}
                                 for low, high, rs in zip(SPEED_EDGES[:-1], SPEED_EDGES[1:], groups[(method, t)],
                                                          strict=True)]
                             for t in tasks}
    return table


def speed_markdown(table: dict) -> str:
    """The numbers of the SR-vs-speed figure, with each bin's episode count."""
    if not table:
        return ""
    bins = next(iter(next(iter(table.values())).values()))
    lines = ["| Policy | Task | " + " | ".join(f"{b['low']:.2f}-{b['high']:.2f} m/s" for b in bins) + " |",
             "|" + "---|" * (len(bins) + 2)]
    for method, cells in table.items():
        for task, row in cells.items():
            lines.append(f"| {method} | {_task_title(task)} | "
                         + " | ".join(f"{_sr(b if b['episodes'] else None)} (n={b['episodes']})" for b in row) + " |")
    lines.append("")
    lines.append("SR at each row's own latency, by the speed of the episode's fastest moving obstacle; n: episodes.")
    return "\n".join(lines)


def plot_sr_vs_obstacle_speed(records: list[dict], path: Path) -> bool:
    """SR against the fastest obstacle's speed at each row's own latency, a subplot per moving task and a line
    per method; False (no file) without such records."""
    table = speed_table(records)
    if not table:
        return False
    plt = _pyplot()
    tasks = [t for t in MOVING_TASKS if any(t in cells for cells in table.values())]
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for method, cells in table.items():
            points = [((b["low"] + b["high"]) / 2, b["SR"]) for b in cells.get(task, []) if b["SR"] is not None]
            if points:
                ax.plot(*zip(*points, strict=True), marker="o", label=method)
        ax.set(xlabel="fastest obstacle speed (m/s)", ylabel="success rate", ylim=(0, 1.02),
               xlim=(SPEED_EDGES[0], SPEED_EDGES[-1]), title=_task_title(task))
        ax.grid(alpha=0.3)
        ax.legend()
    _save(fig, path)
    return True


def realtime_results(records: list[dict]) -> dict:
    """What results.json keeps of the real-time studies (empty where a run has none)."""
    return {"realtime": realtime_table(records), "latency_sweep": latency_sweep_table(records),
            "speed": speed_table(records)}


# The real-time issue's targets (issue 21) that episode records can check, each against its threshold.
LEARNED_ROWS = ("DP", "DP+Guidance", "MPD", "MPD+Refine", "CAPE (paper)")
TARGET_SR, TARGET_MARGIN, TARGET_LATENCY_COST, TARGET_ORACLE_SR, TARGET_TIME_RATIO = 0.90, 0.15, 0.03, 0.98, 1.3


def realtime_targets(results: dict) -> list[dict]:
    """Each target of the real-time study on each cell the run has, as {"target", "task", "measured", "met"}:
    CAPE's SR at its own latency on the moving scenes (>= 0.90, and 0.15 above every other learned row and OMPL
    (observed cloud) at theirs), its SR at its own latency within 0.03 of its SR without (every cell), CAPE with 2
    control periods forced above MPD+Refine without latency (moving scenes), the oracle's SR (>= 0.98), and CAPE's
    median time to goal at its own latency within 1.3 x the oracle's (moving scenes). A cell missing a row a
    target compares is left out, not counted as met."""
    table, sweep = results.get("realtime") or {}, results.get("latency_sweep") or {}

    def summary(method, task, kind):  # kind "none" or "own"
        return (table.get(method) or {}).get(task, {}).get(kind)

    def forced(method, task, periods):
        return (sweep.get(method) or {}).get(task, {}).get(_periods(periods))

    targets = []

    def add(target, task, measured, met):
        targets.append({"target": target, "task": task, "measured": measured, "met": bool(met)})

    for task in (c.task for c in REALTIME_CELLS):
        cape_own, cape_none = summary("CAPE", task, "own"), summary("CAPE", task, "none")
        if cape_own and cape_none:
            gap = abs(cape_own["SR"] - cape_none["SR"])
            add("CAPE's SR at its own latency within 0.03 of its SR without", task,
                f"{cape_none['SR']:.2f} -> {cape_own['SR']:.2f}", gap <= TARGET_LATENCY_COST + 1e-9)
        if task not in MOVING_TASKS:
            continue
        if cape_own:
            add("CAPE's SR at its own latency >= 0.90", task, f"{cape_own['SR']:.2f}", cape_own["SR"] >= TARGET_SR)
            others = {m: summary(m, task, "own") for m in (*LEARNED_ROWS, "OMPL (observed cloud)")}
            others = {m: s for m, s in others.items() if s}
            if others:
                best = max(others, key=lambda m: others[m]["SR"])
                margin = cape_own["SR"] - others[best]["SR"]
                add("CAPE 0.15 above every other learned row and OMPL (observed cloud), each at its own latency",
                    task, f"{margin:+.2f} over {best} ({others[best]['SR']:.2f})", margin >= TARGET_MARGIN - 1e-9)
        # MPD+Refine without latency: the real-time study's, else the latency sweep's point at 0 periods.
        cape_forced, refine = forced("CAPE", task, 2), summary("MPD+Refine", task, "none") or forced("MPD+Refine", task, 0)
        if cape_forced and refine:
            add("CAPE with 2 control periods forced above MPD+Refine without latency", task,
                f"{cape_forced['SR']:.2f} against {refine['SR']:.2f}", cape_forced["SR"] > refine["SR"])
        oracle = summary(ORACLE, task, "none")
        if oracle:
            add("the oracle's SR >= 0.98", task, f"{oracle['SR']:.2f}", oracle["SR"] >= TARGET_ORACLE_SR)
        if cape_own and oracle and cape_own.get("time_to_goal_median_s") and oracle.get("time_to_goal_median_s"):
            ratio = cape_own["time_to_goal_median_s"] / oracle["time_to_goal_median_s"]
            add("CAPE's median time to goal within 1.3 x the oracle's", task,
                f"{cape_own['time_to_goal_median_s']:.2f} s against {oracle['time_to_goal_median_s']:.2f} s "
                f"({ratio:.2f} x)", ratio <= TARGET_TIME_RATIO)
    return targets


def realtime_targets_markdown(targets: list[dict]) -> str:
    if not targets:
        return ""
    lines = ["| Target | Cell | Measured | Met |", "|---|---|---|---|"]
    lines += [f"| {t['target']} | {_task_title(t['task'])} | {t['measured']} | {'yes' if t['met'] else 'no'} |"
              for t in targets]
    met = sum(t["met"] for t in targets)
    lines += ["", f"{met} of {len(targets)} met. Checked from these episodes alone (the eval split's, each row at "
                  f"the setting its validation sweep chose); determinism is checked by the test suite."]
    return "\n".join(lines)


def realtime_sections(results: dict) -> list[str]:
    """The real-time tables as Markdown lines, each section opened by a blank line, from `realtime_results`'
    output or a results.json (where a run without these studies has none)."""
    sections = [("## Real time", realtime_markdown(results.get("realtime") or {})),
                ("## Latency sweep", latency_sweep_markdown(results.get("latency_sweep") or {})),
                ("## SR vs obstacle speed", speed_markdown(results.get("speed") or {})),
                ("## Real-time targets", realtime_targets_markdown(realtime_targets(results)))]
    return [line for title, body in sections if body for line in ("", title, "", body)]


def realtime_videos(results_dir: Path, job_names: Iterable[str] | None = None) -> list[str]:
    """The real-time study's videos (`<job>-seed<seed>-<outcome>.mp4`), relative to the results folder; with
    `job_names`, only those jobs' (an earlier run's videos stay in the folder)."""
    videos = sorted((results_dir / "videos").glob(f"{REALTIME}-*.mp4"))
    if job_names is not None:
        names = set(job_names)
        videos = [v for v in videos if v.name.rsplit("-seed", 1)[0] in names]
    return [f"videos/{v.name}" for v in videos]


def _footprint(obstacle: dict, sides: int = 24) -> np.ndarray:
    """The obstacle's outline on the table, (k, 2): a yawed rectangle or a circle."""
    x, y, _ = obstacle["position"]
    if obstacle["kind"] == "box":
        hx, hy = obstacle["size"][:2]
        corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    else:
        angles = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        corners = obstacle["size"][0] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    c, s = np.cos(obstacle.get("yaw", 0.0)), np.sin(obstacle.get("yaw", 0.0))
    return corners @ np.array([[c, s], [-s, c]]) + [x, y]


def _prism_faces(outline: np.ndarray, height: float) -> list[np.ndarray]:
    bottom, top = np.c_[outline, np.zeros(len(outline))], np.c_[outline, np.full(len(outline), height)]
    sides = [np.array([bottom[i], bottom[i - 1], top[i - 1], top[i]]) for i in range(len(outline))]
    return [bottom, top, *sides]


def plot_trajectories_3d(records: list[dict], path: Path, task: str, seed: int) -> bool:
    """CAPE vs MPD on one episode (the paper's Fig. 4): the layout's obstacles, the successive plans
    coloured from the first (dark) to the last (yellow), and the executed path; a 3-D view above,
    the top view below, both to scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    recorded = {r["method"]: r for r in records
                if r["study"] == "trajectories" and r["task"] == task and r["seed"] == seed and r.get("plans")}
    if not recorded:
        return False
    paths = [np.asarray(p) for r in recorded.values() for p in (*r["plans"], r["executed"])]
    low = np.min([p.min(axis=0) for p in paths], axis=0) - 0.12
    high = np.max([p.max(axis=0) for p in paths], axis=0) + 0.12
    low[2], high[2] = 0.0, max(high[2], 0.25)
    fig = plt.figure(figsize=(6.5 * len(recorded), 11))
    for i, (method, r) in enumerate(sorted(recorded.items())):
        ax3d = fig.add_subplot(2, len(recorded), i + 1, projection="3d")
        top = fig.add_subplot(2, len(recorded), len(recorded) + i + 1)
        for obstacle in r.get("obstacles") or []:
            outline = _footprint(obstacle)
            if np.all(outline.max(axis=0) < low[:2]) or np.all(outline.min(axis=0) > high[:2]):
                continue  # away from the paths: would only stretch the axes
            height = 2.0 * obstacle["size"][-1]
            ax3d.add_collection3d(Poly3DCollection(_prism_faces(outline, height), facecolor="grey",
                                                   edgecolor="dimgrey", linewidth=0.3, alpha=0.25))
            top.add_patch(Polygon(outline, closed=True, facecolor=plt.cm.Greys(0.3 + 2 * height), alpha=0.8))
        plans = r["plans"]
        colours = plt.cm.viridis(np.linspace(0, 1, len(plans)))
        for plan, colour in list(zip(plans, colours, strict=False))[:: max(1, len(plans) // 12)]:
            plan = np.asarray(plan)
            ax3d.plot(*plan.T, color=colour, lw=0.9, alpha=0.9)
            top.plot(*plan[:, :2].T, color=colour, lw=0.9, alpha=0.9)
        executed = np.asarray(r["executed"])
        goal = np.asarray(plans[0])[-1]
        for ax, dims in ((ax3d, slice(0, 3)), (top, slice(0, 2))):
            ax.plot(*executed[:, dims].T, color="red", lw=2.5, label="executed")
            ax.scatter(*executed[0, dims], color="green", s=40, zorder=5, label="start")
            ax.scatter(*goal[dims], color="black", marker="*", s=90, zorder=5, label="goal")
        ax3d.set(xlim=(low[0], high[0]), ylim=(low[1], high[1]), zlim=(low[2], high[2]),
                 xlabel="x [m]", ylabel="y [m]", zlabel="z [m]")
        ax3d.set_box_aspect(high - low)
        # `plans` holds the plan in force after every step; the planner made first plan + refinements of them.
        planned = len(r["first_plan_s"]) + len(r["refinement_s"])
        ax3d.set_title(f"{method} on {task} episode {seed}: {r['outcome']} ({planned} plan{'s' if planned != 1 else ''})")
        ax3d.legend(loc="upper left", fontsize=8)
        top.set(xlim=(low[0], high[0]), ylim=(low[1], high[1]), xlabel="x [m]", ylabel="y [m]", aspect="equal")
        top.set_title("top view (obstacles darker = taller; plans dark -> yellow over time)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def table_sections(table: dict) -> list[str]:
    """Table I and its companions (collisions, path quality, planning time) as Markdown lines, from
    `table_one`'s output (what results.json keeps under "table_one")."""
    return ["## Table I", "", table_one_markdown(table),
            "", "## Collisions: hand or arm", "", collisions_markdown(table),
            "", "## Trajectory quality", "", quality_markdown(table),
            "", "## Planning time", "", planning_time_markdown(table)]


def results_document(results: dict, source: str) -> str:
    """The tables of one run's results.json as a Markdown page, headed by where they come from (the page
    the README links; regenerated, never edited by hand)."""
    run = results["run"]
    settings = run.get("settings", {})
    sweeps = results.get("sweeps") or {}
    cells = [cell for row in results["table_one"].values() for cell in row["cells"].values()]
    cells += [cell for sweep in sweeps.values() for point in sweep["points"] for cell in point["cells"].values()]
    for study in ("realtime", "latency_sweep"):  # {method: {task: {kind or periods: summary}}}
        cells += [s for row in (results.get(study) or {}).values() for cell in row.values() for s in cell.values()]
    seeds = sorted({seed for cell in cells for seed in cell["seeds"]})
    facts = [
        f"- Command: `{run.get('command', '?')}` (config `{run.get('config', '?')}`), "
        f"{run.get('layout_split', '?')} layouts, commit {run.get('commit') or 'not recorded'}.",
        f"- Data seed {settings.get('data', {}).get('seed', '?')}; training seeds "
        f"{settings.get('train', {}).get('seed', '?')} (CAPE) and {settings.get('train_dp', {}).get('seed', '?')} "
        f"(Diffusion Policy), {settings.get('train', {}).get('steps', '?')} steps; evaluation episodes "
        f"(= sampler seeds) {', '.join(map(str, seeds))}.",
        f"- Machine: {run.get('machine', '?')}"
        + (f" ({', '.join(f'{k} {v}' for k, v in run['packages'].items())})" if run.get("packages") else "")
        + f"; stage times summed {run.get('wall_time_s', '?')} s (stages that ran "
        f"side by side each counted whole)"
        + (f", {run['this_invocation_s']} s of wall clock in its last invocation." if "this_invocation_s" in run
           else "."),
    ]
    return "\n".join([
        "# Results of one run of the main job", "",
        f"Generated by `cape-report {source}` from that run's results.json; do not edit by hand.", "",
        *facts, "", *(table_sections(results["table_one"]) if results["table_one"] else []),
        *(["## Validation sweeps", "", sweeps_markdown(sweeps)] if sweeps else []),
        *realtime_sections(results)[0 if results["table_one"] or sweeps else 1:], ""])


def main(argv: list[str] | None = None) -> None:
    """`cape-report RESULTS_JSON [--out PAGE] [--sweeps [--calibration FILE]]`: a run's tables as Markdown, from
    its results.json; `--sweeps`: only its validation sweeps' tables, each naming the best setting of every row;
    `--calibration`: each point's planning call also priced at that latency calibration (from the run folder's
    episode records, which count each episode's planning work)."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("results", type=Path, help="a run's results.json (or the run's folder)")
    parser.add_argument("--out", type=Path, help="write the page here (default: print it)")
    parser.add_argument("--sweeps", action="store_true",
                        help="only the validation sweeps (a cape-reproduce config with 'sweeps', e.g. sweep_dp)")
    parser.add_argument("--calibration", type=Path,
                        help="with --sweeps: price each point's planning call at this cape-calibrate-latency file")
    args = parser.parse_args(argv)
    if args.calibration is not None and not args.sweeps:
        parser.error("--calibration: expected together with --sweeps, got it alone")
    path = args.results / "results.json" if args.results.is_dir() else args.results
    try:
        results = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise SystemExit(f"results: expected a readable results.json, got {str(path)!r} ({error})") from error
    if "table_one" not in results or "run" not in results:
        raise SystemExit(f"results: expected a cape-reproduce results.json with 'run' and 'table_one', got "
                         f"keys {sorted(results)} in {str(path)!r}")
    if args.sweeps:
        if not results.get("sweeps"):
            raise SystemExit(f"results: expected the results of a run with sweeps ('sweeps' with points), got "
                             f"none in {str(path)!r}")
        sweeps = results["sweeps"]
        if args.calibration is not None:
            from lerobot_cape.evaluation.realtime import LatencyModel

            model = LatencyModel.load(args.calibration)
            records = [r for r in load_records(path.parent) if r["study"].startswith(SWEEP_PREFIX)]
            sweeps = sweep_summaries(records, results["run"].get("settings", {}).get("sweeps"), model)
        page = sweeps_markdown(sweeps) + "\n"
    else:
        page = results_document(results, " ".join(argv if argv is not None else sys.argv[1:]))
    if args.out:
        args.out.write_text(page)
    else:
        print(page, end="")


def write_report(results_dir: Path, run_info: dict, job_names: Iterable[str] | None = None) -> str:
    """Writes results.json, results.md and the plots from the records of `job_names` (None: every record in
    the folder); returns the Markdown."""
    figure = run_info.get("trajectory_figure")
    records = [r for r in load_records(results_dir, job_names)
               if r["study"] != "trajectories" or (figure and (r["task"], r["seed"]) == (figure["task"], figure["seed"]))]
    table = table_one(records)
    markdown = ["# CAPE reproduction: results", "", *(table_sections(table) if table else [])]
    sections = {
        "lambda": ("## SR vs guidance strength", sweep_markdown(records, "lambda", "lambda")),
        "m_delta": ("## m x delta (Env3 medium, wrist camera; SR/CR)", m_delta_markdown(records)),
        "chi": ("## Guidance start step chi (Env3 medium, wrist camera)", sweep_markdown(records, "chi", "chi")),
    }
    for title, body in sections.values():
        if body:
            markdown += ["", title, "", body]
    sweeps = sweep_summaries(records, run_info.get("settings", {}).get("sweeps"))
    if sweeps:
        markdown += ["", "## Validation sweeps", "", sweeps_markdown(sweeps)]
    realtime = realtime_results(records)
    markdown += realtime_sections(realtime)
    videos = realtime_videos(results_dir, job_names)
    if videos:
        markdown += ["", "## Real-time videos", "", *(f"- [{Path(v).name}]({v})" for v in videos)]
    plots = []
    if plot_sr_vs_lambda(records, results_dir / "sr_vs_lambda.png"):
        plots.append("sr_vs_lambda.png")
    for name, plot in (("sr_vs_latency.png", plot_sr_vs_latency),
                       ("sr_vs_obstacle_speed.png", plot_sr_vs_obstacle_speed)):
        if plot(records, results_dir / name):
            plots.append(name)
    if figure:
        name = f"trajectories_{figure['task']}.png"
        if plot_trajectories_3d(records, results_dir / name, figure["task"], figure["seed"]):
            plots.append(name)
    markdown += ["", "## Run", "", "```", json.dumps(run_info, indent=2), "```"]
    if plots:
        markdown += ["", "## Figures", ""] + [f"![{p}]({p})" for p in plots]
    text = "\n".join(markdown) + "\n"
    (results_dir / "results.md").write_text(text)
    summaries = {study: {f"{m}|{t}|{dict(s)}": summarise(rs) for (m, t, s), rs in group(records, study).items()}
                 for study in ("table", "lambda", "m_delta", "chi", "trajectories", REALTIME, LATENCY_SWEEP)}
    (results_dir / "results.json").write_text(json.dumps(
        {"run": run_info, "table_one": table, "studies": summaries, "sweeps": sweeps, **realtime,
         "episodes": len(records)}, indent=2))
    return text
