"""Turns episode records into the paper's tables and figures: JSON, Markdown and PNG."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from lerobot_cape.evaluation.methods import METHODS, PAPER_TABLE, TABLE_CELLS

OUTCOMES = ("success", "collision", "not_completed")


def load_records(results_dir: Path) -> list[dict]:
    records = []
    for path in sorted((results_dir / "episodes").glob("*.jsonl")):
        records += [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return records


def summarise(records: list[dict]) -> dict:
    """SR/CR/NCR, hand-only collision share and refinement frequency of a group of episodes."""
    n = len(records)
    counts = {o: sum(r["outcome"] == o for r in records) for o in OUTCOMES}
    refinements = [t for r in records for t in r["refinement_s"]]
    first_plans = [t for r in records for t in r["first_plan_s"]]
    collisions = [r for r in records if r["outcome"] == "collision"]
    return {
        "episodes": n,
        "seeds": sorted(r["seed"] for r in records),
        "SR": counts["success"] / n,
        "CR": counts["collision"] / n,
        "NCR": counts["not_completed"] / n,
        "hand_collision_share": (sum(r["hand_collision"] for r in collisions) / len(collisions)) if collisions else None,
        "refinement_hz": (1.0 / float(np.mean(refinements))) if refinements else None,
        "refinements": len(refinements),
        "first_plan_ms": 1000.0 * float(np.mean(first_plans)) if first_plans else None,
        "mean_steps": float(np.mean([r["steps"] for r in records])),
    }


def group(records: list[dict], study: str) -> dict[tuple, list[dict]]:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        if r["study"] == study:
            settings = tuple(sorted((k, v) for k, v in r["overrides"].items() if k != "planner"))
            groups[(r["method"], r["task"], settings)].append(r)
    return groups


def _cell(summary: dict | None) -> str:
    return "-" if summary is None else f"{summary['SR']:.2f}/{summary['CR']:.2f}/{summary['NCR']:.2f}"


def table_one(records: list[dict]) -> dict:
    """{method: {"cells": {task: summary}, "hz": refinement frequency over all its cells}}."""
    groups = group(records, "table")
    table = {}
    for method in METHODS:
        cells = {c.task: summarise(groups[(method, c.task, ())]) for c in TABLE_CELLS if groups.get((method, c.task, ()))}
        all_records = [r for c in TABLE_CELLS for r in groups.get((method, c.task, ()), [])]
        if cells:
            table[method] = {"cells": cells, "hz": summarise(all_records)["refinement_hz"]}
    return table


def table_one_markdown(table: dict) -> str:
    header = "| Policy | " + " | ".join(f"{c.title} ({c.regime})" for c in TABLE_CELLS) + " | Refine Hz |"
    lines = [header, "|" + "---|" * (len(TABLE_CELLS) + 2)]
    for method, row in table.items():
        hz = "N/A" if row["hz"] is None or METHODS[method]["planner"] == "mpd" else f"{row['hz']:.2f}"
        lines.append(f"| {method} | " + " | ".join(_cell(row["cells"].get(c.task)) for c in TABLE_CELLS) + f" | {hz} |")
    for method, row in table.items():
        paper = PAPER_TABLE[method]
        hz = "N/A" if paper["hz"] is None else f"{paper['hz']:.2f}"
        lines.append(f"| {method} (paper) | " + " | ".join(paper["cells"]) + f" | {hz} |")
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


def sweep_markdown(records: list[dict], study: str, key: str) -> str:
    groups = group(records, study)
    if not groups:
        return ""
    lines = [f"| method | task | {key} | episodes | SR/CR/NCR |", "|---|---|---|---|---|"]
    for (method, task, settings), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], str(kv[0][2]))):
        s = summarise(rs)
        value = ", ".join(f"{k}={v}" for k, v in settings) or "default"
        lines.append(f"| {method} | {task} | {value} | {s['episodes']} | {_cell(s)} |")
    return "\n".join(lines)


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
    for ax, task in zip(axes[0], tasks):
        for method in ("CAPE", "MPD+Refine", "MPD"):
            points = sorted((dict(s)["guidance_scale"], summarise(rs)["SR"]) for (m, t, s), rs in groups.items()
                            if m == method and t == task)
            if points:
                ax.plot(*zip(*points), marker="o", label=method)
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


def plot_trajectories_3d(records: list[dict], path: Path) -> bool:
    """Executed path and successive plans of CAPE vs MPD on the same episode (the paper's Fig. 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recorded = {r["method"]: r for r in records if r["study"] == "trajectories" and r.get("plans")}
    if not recorded:
        return False
    fig = plt.figure(figsize=(6 * len(recorded), 5.5))
    for i, (method, r) in enumerate(sorted(recorded.items())):
        ax = fig.add_subplot(1, len(recorded), i + 1, projection="3d")
        if r.get("obstacle_points"):
            cloud = np.asarray(r["obstacle_points"])
            ax.scatter(*cloud.T, s=2, c="grey", alpha=0.5)
        plans = r["plans"]
        colours = plt.cm.viridis(np.linspace(0, 1, len(plans)))
        for plan, colour in list(zip(plans, colours))[:: max(1, len(plans) // 12)]:
            ax.plot(*np.asarray(plan).T, color=colour, lw=0.8, alpha=0.8)
        executed = np.asarray(r["executed"])
        ax.plot(*executed.T, color="red", lw=2.5, label="executed")
        ax.scatter(*executed[0], color="green", s=40, label="start")
        ax.scatter(*np.asarray(plans[0])[-1], color="black", marker="*", s=80, label="goal")
        ax.set_title(f"{method} on {r['task']} seed {r['seed']}: {r['outcome']}")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def write_report(results_dir: Path, run_info: dict) -> str:
    """Writes results.json, results.md and the plots; returns the Markdown."""
    # Only this run's shared settings: an earlier run into the same folder with others is left out.
    inference = run_info.get("settings", {}).get("inference", {})
    records = [r for r in load_records(results_dir) if r.get("inference", {}) == inference]
    table = table_one(records)
    markdown = ["# CAPE reproduction: results", "", "## Table I", "", table_one_markdown(table),
                "", "## Collisions: hand or arm", "", collisions_markdown(table)]
    sections = {
        "lambda": ("## SR vs guidance strength", sweep_markdown(records, "lambda", "lambda")),
        "m_delta": ("## m x delta (Env3 medium, wrist camera; SR/CR)", m_delta_markdown(records)),
        "chi": ("## Guidance start step chi (Env3 medium, wrist camera)", sweep_markdown(records, "chi", "chi")),
    }
    for title, body in sections.values():
        if body:
            markdown += ["", title, "", body]
    plots = []
    if plot_sr_vs_lambda(records, results_dir / "sr_vs_lambda.png"):
        plots.append("sr_vs_lambda.png")
    if plot_trajectories_3d(records, results_dir / "trajectories_env4.png"):
        plots.append("trajectories_env4.png")
    markdown += ["", "## Run", "", "```", json.dumps(run_info, indent=2), "```"]
    if plots:
        markdown += ["", "## Figures", ""] + [f"![{p}]({p})" for p in plots]
    text = "\n".join(markdown) + "\n"
    (results_dir / "results.md").write_text(text)
    summaries = {study: {f"{m}|{t}|{dict(s)}": summarise(rs) for (m, t, s), rs in group(records, study).items()}
                 for study in ("table", "lambda", "m_delta", "chi", "trajectories")}
    (results_dir / "results.json").write_text(json.dumps(
        {"run": run_info, "table_one": table, "studies": summaries, "episodes": len(records)}, indent=2))
    return text
