"""The main job: RRT data -> `lerobot-train` -> the four methods on identical episodes -> Table I.

    cape-reproduce                      # default size (the bundled config reproduce_default), CPU
    cape-reproduce --full               # the whole table and the ablations (reproduce_full)
    cape-reproduce --config my_run.json # a config file of your own; a bundled one by name
    cape-reproduce --config sweep_dp --out results_sweep_dp   # a baseline's validation sweep (docs/sweeps.md)

The bundled configs are package data in `lerobot_cape/evaluation/configs/`, so a plain
`pip install` runs the same job as the source tree.

Each stage skips itself when its output already exists, so an interrupted run resumes; nothing
written is overwritten except the report. Episode seeds are benchmark episode indices (layout =
seed // 5, initial pose = seed % 5); the environment derives its layouts from its own evaluation
seed base, disjoint from the data seed.

A config's `sweeps` (the bundled sweep_*.json) are validation sweeps of the baseline rows' own settings, on
validation layouts only: each a few rows on a few tasks at every point of a grid. A point may set Diffusion
Policy's (horizon, n_action_steps): each such chunk is a `lerobot-train --policy.type=diffusion` training of its
own (`train_dp` with that chunk, the same data, steps and seed), made once and reused by every point on it.
Only the checkpoints some job needs are trained (an OMPL sweep trains nothing and makes no data).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import platform
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from pathlib import Path

from tqdm import tqdm

from lerobot_cape.evaluation.classical import CLASSICAL_PLANNERS
from lerobot_cape.evaluation.methods import (
    DIFFUSION_POLICY_PLANNERS,
    DP_CHUNK,
    METHODS,
    MOVING_OBSTACLE_INFERENCE,
    MOVING_SCENES_ONLY,
    MOVING_TASKS,
    ORACLE,
    REALTIME_CELLS,
    ROWS,
    TABLE_CELLS,
    Job,
    method_settings,
)

CONFIG_DIR = Path(__file__).resolve().parent / "configs"  # the bundled configs (package data)
DATASET_REPO_ID = "local/cape_rrt"
DP_DATASET_REPO_ID = "local/cape_rrt_dp"  # the same demonstrations, the goal as Diffusion Policy's env state
FIGURE_AUTO = "auto"  # trajectory_figure.seed: chosen from Table I's outcomes by `choose_figure_episode`
STAGE_TIMES = "stage_times.json"  # wall time of each stage, kept across resumed invocations
# realtime.latency.calibration "auto": the run calibrates its own unit costs (`calibrate_latency_stage`) into
# this file under --out, once, after the trainings, so the modelled latencies are this machine's and this
# network's; a rerun into the same folder reuses it (its tables stay identical).
AUTO_CALIBRATION = "auto"
CALIBRATION_FILE = "latency_calibration.json"
INVOCATIONS = "invocations.jsonl"  # every invocation of a run folder: command, commit, start
# Studies whose jobs carry their own latency (possibly none); the config's top-level `latency` is the others'.
REALTIME_STUDIES = ("realtime", "latency_sweep")


def resolve_config(config: str | Path) -> Path:
    """A config file: `config` itself when it is a file, else the bundled config of that name."""
    path = Path(config)
    if path.is_file():
        return path
    bundled = CONFIG_DIR / f"{path.name.removesuffix('.json')}.json"
    if path.parent == Path(".") and bundled.is_file():
        return bundled
    names = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.json")))
    raise SystemExit(f"--config: expected a JSON file or a bundled config ({names}), got {str(config)!r}")


def spread_episodes(count: int) -> tuple[int, ...]:
    """`count` benchmark episodes spread over the 20 layouts and 5 initial poses (all 100 at 100)."""
    if not 1 <= count <= 100:
        raise ValueError(f"episodes: expected 1..100 per cell, got {count}")
    return tuple(5 * ((i * 20) // count) + i % 5 for i in range(count))


def plan_jobs(config: dict, out: Path | None = None) -> list[Job]:
    """Every evaluation job the config asks for; identical episodes for every method of a study.

    `config["inference"]` (optional) holds policy settings every job shares, e.g. the guidance space and
    strength chosen on validation layouts; a study's own settings (the swept lambda, m, delta, chi) win.
    The trajectory figure is left out: `figure_jobs` plans it once Table I has run (its `"seed": "auto"`
    reads Table I's outcomes).
    `config["latency"]` (optional; none: the synchronous rollout, which charges no planning time) charges
    every job's planning time in simulated time (`realtime.LatencySettings`: {"mode": "fixed", "periods": 2},
    {"mode": "modelled", "calibration": "<cape-calibrate-latency file>"} or {"mode": "measured"}) except
    the real-time studies' (`config["realtime"]`, `_realtime_jobs`), which set their own; their calibration
    "auto" is `out`/latency_calibration.json, checked once the run has made it (`require_latency_costs`).
    """
    inference = config.get("inference", {})
    latency = config.get("latency") or {}
    study_jobs = _study_jobs(config, out)
    if latency:
        # A bad field, or a calibration without some row's unit costs, fails before any job runs.
        require_latency_costs(latency, [j for j in study_jobs if j.study not in REALTIME_STUDIES])
    jobs = [dataclasses.replace(job, inference=dict(inference),
                                latency=dict(job.latency if job.study in REALTIME_STUDIES else latency))
            for job in study_jobs]
    for settings in {json.dumps(j.latency, sort_keys=True) for j in jobs if j.study in REALTIME_STUDIES and j.latency}:
        settings = json.loads(settings)
        own = settings.get("calibration") == str((out or Path(".")) / CALIBRATION_FILE)
        # The run's own ("auto") is made, or extended with the rows it lacks, by `calibrate_latency_stage`.
        if settings.get("calibration") is None or (Path(settings["calibration"]).exists() and not own):
            require_latency_costs(settings, [j for j in jobs if j.latency == settings])
    # A real-time job identical to another study's (Table I's no-latency cells) runs once, as that one.
    unique = {}
    for job in jobs:
        unique.setdefault(job.name, job)
    return list(unique.values())


def require_latency_costs(latency: dict, jobs: list[Job]) -> None:
    """Refuses a bad `latency` setting, or a calibration without the unit costs of some job's planner."""
    from lerobot_cape.evaluation.realtime import LatencySettings

    LatencySettings.from_config(latency).require_planners(job.overrides.get("planner") for job in jobs)


def _study_jobs(config: dict, out: Path | None = None) -> list[Job]:
    jobs = []
    table = config.get("table")  # a sweep config has none
    if table:
        table_episodes = spread_episodes(table["episodes"])
        tasks = table.get("tasks", [c.task for c in TABLE_CELLS])
        methods = table.get("methods", list(METHODS))  # a validation run compares a few rows
        for cell in (c for c in TABLE_CELLS if c.task in tasks):
            for method in methods:
                jobs.append(Job(method, cell.task, table_episodes, method_settings(method, cell.task), "table",
                                videos=table.get("videos", 0)))
    jobs += _sweep_jobs(config)
    jobs += _realtime_jobs(config, out)
    sweeps = config.get("ablations", {})
    if "lambda" in sweeps:
        sweep = sweeps["lambda"]
        for task in sweep["tasks"]:
            for value in sweep["values"]:
                for method in ("CAPE", "MPD+Refine", "MPD"):
                    jobs.append(Job(method, task, spread_episodes(sweep["episodes"]),
                                    {**method_settings(method, task), "guidance_scale": value}, "lambda"))
    if "m_delta" in sweeps:
        sweep = sweeps["m_delta"]
        for m in sweep["m"]:
            for delta in sweep["delta"]:
                jobs.append(Job("CAPE", sweep["task"], spread_episodes(sweep["episodes"]),
                                {**method_settings("CAPE", sweep["task"]), "m": m, "delta": delta}, "m_delta"))
            jobs.append(Job("MPD+Refine", sweep["task"], spread_episodes(sweep["episodes"]),
                            {**method_settings("MPD+Refine", sweep["task"]), "m": m}, "m_delta"))
    if "chi" in sweeps:
        sweep = sweeps["chi"]
        for chi in sweep["values"]:
            jobs.append(Job("CAPE", sweep["task"], spread_episodes(sweep["episodes"]),
                            {**method_settings("CAPE", sweep["task"]), "chi": chi}, "chi"))
    return jobs


SWEEP_KEYS = ("methods", "tasks", "episodes", "grid", "description", "without")
SWEEP_PREFIX = "sweep_"  # a sweep's jobs have study "sweep_<name>"


def sweep_points(name: str, grid: dict | list[dict]) -> list[dict]:
    """Every point of a sweep's grid, in the grid's order: the product of its axes. An axis is a list of
    values of the setting it names, or a list of objects, each a point's values of several settings that
    go together (Diffusion Policy's horizon and n_action_steps).

    A grid may also be a list of grids, its stages (a coordinate search: one setting swept at the others'
    cheapest values, then the next at the first's best): their points in order, each point once."""
    if isinstance(grid, list):
        if not grid:
            raise ValueError(f"sweeps.{name}.grid: expected a grid or a non-empty list of grids, got []")
        points = []
        for stage, stage_grid in enumerate(grid):
            for point in _grid_points(f"sweeps.{name}.grid[{stage}]", stage_grid):
                if point not in points:
                    points.append(point)
        return points
    return _grid_points(f"sweeps.{name}.grid", grid)


def _grid_points(where: str, grid: dict) -> list[dict]:
    if not isinstance(grid, dict) or not grid:
        raise ValueError(f"{where}: expected an object of axes {{setting: [values]}}, got {grid!r}")
    points = [{}]
    for axis, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"{where}.{axis}: expected a non-empty list of values, got {values!r}")
        if any(isinstance(v, dict) for v in values) and not all(isinstance(v, dict) and v for v in values):
            raise ValueError(f"{where}.{axis}: expected only values or only objects of settings, got {values!r}")
        settings = values if isinstance(values[0], dict) else [{axis: v} for v in values]
        points = [{**point, **s} for point in points for s in settings]
    for point in points:
        if any(k in point for k in DP_CHUNK) and not all(k in point for k in DP_CHUNK):
            raise ValueError(f"{where}: expected horizon and n_action_steps together (each pair is a training "
                             f"of its own), got {point}")
    return points


def _sweep_jobs(config: dict) -> list[Job]:
    """The validation sweeps' jobs (`config["sweeps"]`, issue 24): for each sweep, each method on each task at
    each point of its grid, on the same episodes. On validation layouts only: a sweep chooses a row's
    settings, which the evaluation layouts must not see."""
    sweeps = config.get("sweeps") or {}
    if not sweeps:
        return []
    split = config.get("env", {}).get("layout_split")
    if split != "validation":
        raise ValueError(f"env.layout_split: a config with sweeps runs on validation layouts only, got {split!r}")
    jobs = []
    for name, sweep in sweeps.items():
        if not name.replace("_", "").isalnum() or not name.islower():
            raise ValueError(f"sweeps: expected names of lower-case letters, digits and '_', got {name!r}")
        unknown = sorted(set(sweep) - set(SWEEP_KEYS))
        if unknown:
            raise ValueError(f"sweeps.{name}: expected keys among {list(SWEEP_KEYS)}, got {unknown}")
        methods = sweep.get("methods") or []
        bad = [m for m in methods if m not in METHODS]
        if not methods or bad:
            raise ValueError(f"sweeps.{name}.methods: expected rows among {list(METHODS)}, got {methods!r}")
        if not sweep.get("tasks"):
            raise ValueError(f"sweeps.{name}.tasks: expected a non-empty list of env tasks, got {sweep.get('tasks')!r}")
        episodes = spread_episodes(sweep["episodes"])
        # Row settings the sweep runs without (at the paper's default): a sweep made before a row gained them.
        without = sweep.get("without") or []
        if not isinstance(without, list) or not all(isinstance(k, str) for k in without):
            raise ValueError(f"sweeps.{name}.without: expected a list of setting names, got {without!r}")
        # Point by point, in the grid's order (cheapest first in the bundled sweeps), every task of a point
        # before the next point: a sweep cut short has whole points finished, which are all a row's best
        # point is chosen from.
        for point in sweep_points(name, sweep.get("grid")):
            for task in sweep["tasks"]:
                for method in methods:
                    if any(k in point for k in DP_CHUNK) and METHODS[method]["planner"] not in DIFFUSION_POLICY_PLANNERS:
                        raise ValueError(f"sweeps.{name}.grid: horizon and n_action_steps are Diffusion Policy's "
                                         f"trainings, got them for {method!r}")
                    row = {k: v for k, v in method_settings(method, task).items() if k not in without}
                    jobs.append(Job(method, task, episodes, {**row, **point}, SWEEP_PREFIX + name))
    return jobs


REALTIME_KEYS = ("tasks", "methods", "episodes", "latency", "videos", "latency_sweep", "calibration")
_REALTIME_PARTS = {"videos": ("task",), "calibration": ("task", "episodes"),
                   "latency_sweep": ("tasks", "methods", "periods", "episodes")}


def _realtime_episodes(where: str, count) -> tuple[int, ...]:
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 100:
        raise ValueError(f"{where}: expected 1..100 episodes per cell, got {count!r}")
    return spread_episodes(count)


def _check_realtime_parts(realtime: dict) -> None:
    """Refuses an unknown key, a calibration of no real episodes or a negative forced latency, by name."""
    for part, keys in _REALTIME_PARTS.items():
        value = realtime.get(part)
        if value is None:
            continue
        if not isinstance(value, dict) or set(value) - set(keys):
            got = sorted(set(value) - set(keys)) if isinstance(value, dict) else value
            raise ValueError(f"realtime.{part}: expected an object with keys among {list(keys)}, got {got!r}")
    calibration = realtime.get("calibration") or {}
    if "episodes" in calibration:
        _realtime_episodes("realtime.calibration.episodes", calibration["episodes"])
    periods = (realtime.get("latency_sweep") or {}).get("periods", [0])
    if not isinstance(periods, list) or not periods or any(
            isinstance(p, bool) or not isinstance(p, int | float) or not 0 <= p < float("inf") for p in periods):
        raise ValueError(f"realtime.latency_sweep.periods: expected a non-empty list of latencies >= 0 (control "
                         f"periods), got {periods!r}")


def _realtime_jobs(config: dict, out: Path | None) -> list[Job]:
    """The real-time study (issue 21): every row on every real-time cell with no latency and at its own
    latency (`realtime.latency`, by default modelled at this run's calibration), the oracle without latency on
    the moving scenes, one video per row on `videos.task`; and the latency sweep, every row but the oracle at
    each forced latency (control periods) on its tasks. A static cell's no-latency job that Table I also runs
    (same row, task and episodes) is Table I's job, run once."""
    realtime = config.get("realtime")
    if not realtime:
        return []
    unknown = sorted(set(realtime) - set(REALTIME_KEYS))
    if unknown:
        raise ValueError(f"realtime: expected keys among {list(REALTIME_KEYS)}, got {unknown}")
    _check_realtime_parts(realtime)
    cells = [c.task for c in REALTIME_CELLS]
    tasks = realtime.get("tasks", cells)
    methods = realtime.get("methods", list(ROWS))
    bad_tasks, bad_methods = [t for t in tasks if t not in cells], [m for m in methods if m not in ROWS]
    if not tasks or bad_tasks:
        raise ValueError(f"realtime.tasks: expected real-time cells among {cells}, got {tasks!r}")
    if not methods or bad_methods:
        raise ValueError(f"realtime.methods: expected rows among {list(ROWS)}, got {methods!r}")
    latency = _resolve_calibration(dict(realtime.get("latency", {"mode": "modelled", "calibration": AUTO_CALIBRATION})),
                                   out)
    video_task = (realtime.get("videos") or {}).get("task")
    if video_task is not None and video_task not in tasks:
        raise ValueError(f"realtime.videos.task: expected one of realtime.tasks {tasks}, got {video_task!r}")
    table = config.get("table") or {}
    table_episodes = spread_episodes(table["episodes"]) if table else None
    episodes = _realtime_episodes("realtime.episodes", realtime.get("episodes", 100))
    jobs = []
    for task in tasks:
        for method in methods:
            if method == ORACLE and task not in MOVING_TASKS:
                continue  # on a static scene the oracle is OMPL (true geometry)
            settings = method_settings(method, task)
            # The oracle's space-time schedule is timed from t = 0: it runs only without latency.
            video = int(task == video_task)
            shared = (episodes == table_episodes and task in table.get("tasks", [c.task for c in TABLE_CELLS])
                      and method in table.get("methods", list(METHODS)))
            jobs.append(Job(method, task, episodes, settings, "table" if shared else "realtime",
                            videos=video if method == ORACLE else 0))
            if method != ORACLE:
                jobs.append(Job(method, task, episodes, method_settings(method, task, under_latency=True), "realtime",
                                videos=video, latency=latency))
    sweep = realtime.get("latency_sweep")
    if sweep:
        periods = sweep.get("periods", [0, 1, 2, 4, 8])
        sweep_tasks = sweep.get("tasks", [t for t in tasks if t in MOVING_TASKS])
        if not sweep_tasks or any(t not in cells for t in sweep_tasks):
            raise ValueError(f"realtime.latency_sweep.tasks: expected real-time cells among {cells}, got {sweep_tasks!r}")
        sweep_methods = sweep.get("methods", [m for m in methods if m != ORACLE])
        if ORACLE in sweep_methods or any(m not in ROWS for m in sweep_methods):
            raise ValueError(f"realtime.latency_sweep.methods: expected rows among {list(METHODS)} (the oracle "
                             f"runs without latency), got {sweep_methods!r}")
        sweep_episodes = _realtime_episodes("realtime.latency_sweep.episodes", sweep.get("episodes", 20))
        for task in sweep_tasks:
            for method in sweep_methods:
                for p in periods:
                    jobs.append(Job(method, task, sweep_episodes,
                                    method_settings(method, task, under_latency=True), "latency_sweep",
                                    latency={"mode": "fixed", "periods": p}))
    return jobs


def _resolve_calibration(latency: dict, out: Path | None) -> dict:
    """`latency` with calibration "auto" replaced by this run's file (under `out`)."""
    if latency.get("calibration") == AUTO_CALIBRATION:
        latency["calibration"] = str((out or Path(".")) / CALIBRATION_FILE)
    return latency


def calibrate_latency_stage(config: dict, out: Path, jobs: list[Job], policy_path: Path | None,
                            dp_paths: dict) -> tuple[Path | None, bool]:
    """`out`/latency_calibration.json, made by cape-calibrate-latency on this run's checkpoints when a job's
    latency asks for it (calibration "auto") and it does not exist yet; on validation layouts (it times
    planning work, and chooses nothing the evaluation layouts may see); and whether it was made now. None when
    no job asks. A file made without some job's kind of planner (a run first invoked without the DP rows'
    checkpoint) is extended with those rows' unit costs, its own held fixed, so that the latencies of the
    episodes already run under it stay what they were."""
    from lerobot_cape.evaluation.realtime import LatencyModel, planner_kind_of

    path = out / CALIBRATION_FILE
    wanted = [j for j in jobs if j.latency.get("calibration") == str(path)]
    if not wanted:
        return None, False
    rows = list(dict.fromkeys(j.method for j in wanted))
    extend = []
    if path.exists():
        model = LatencyModel.load(path)
        extend = [m for m in rows if model.missing(planner_kind_of(METHODS[m]["planner"]))]
        if not extend:
            print(f"[calibrate] reusing {path}")
            return path, False
        print(f"[calibrate] {path} has no unit costs for {extend}: timing them, its own held fixed", flush=True)
        rows = extend
    calibration = config.get("realtime", {}).get("calibration", {})
    # Each DP row is timed on its own checkpoint (its chunk's); a row without one is not in this run.
    dp_checkpoints = {m: dp_paths.get(row_dp_chunk(m)) for m in rows
                      if METHODS[m]["planner"] in DIFFUSION_POLICY_PLANNERS}
    if extend and all(m in dp_checkpoints and dp_checkpoints[m] is None for m in rows):
        return path, False  # no DP checkpoint to time: the DP jobs are not in this run
    if policy_path is None and any(METHODS[m]["planner"] not in CLASSICAL_PLANNERS + tuple(DIFFUSION_POLICY_PLANNERS)
                                   for m in rows):
        raise SystemExit("[calibrate] the real-time jobs need a cape checkpoint to calibrate on, got none")
    rows = [m for m in rows if m not in dp_checkpoints or dp_checkpoints[m] is not None]
    command = [sys.executable, "-m", "lerobot_cape.evaluation.calibrate_latency",
               "--policy-path", str(policy_path), "--methods", ",".join(rows),
               "--task", calibration.get("task", "medium_full"), "--episodes", str(calibration.get("episodes", 3)),
               "--out", str(path)]
    for dp_path in dict.fromkeys(p for p in dp_checkpoints.values() if p is not None):
        command += ["--dp-policy-path", str(dp_path)]
    if extend:
        command += ["--extend", str(path)]
    env = config.get("env", {})
    for key in ("max_episode_steps", "point_cloud_size"):
        if key in env:
            command += [f"--{key.replace('_', '-')}", str(env[key])]
    log = out / ("calibrate_latency.log" if not extend else f"calibrate_latency.extend.{int(time.time())}.log")
    _run(command, log, extra_env={"CAPE_LAYOUT_SPLIT": "validation"})
    return path, True


def figure_jobs(config: dict, seed: int) -> list[Job]:
    """The 3-D figure's two episodes (CAPE and MPD, every plan recorded) on benchmark episode `seed`."""
    task, inference = config["trajectory_figure"]["task"], config.get("inference", {})
    return [Job(method, task, (seed,), method_settings(method, task), "trajectories", videos=1, record_plans=True,
                inference=dict(inference), tag=f"episode{seed}") for method in ("CAPE", "MPD")]


def choose_figure_episode(records: list[dict], task: str) -> tuple[int, str]:
    """The figure episode for `"seed": "auto"`, by a rule that reads outcomes only, and why it was chosen.

    The paper's figure shows CAPE's plan leaving clutter that MPD's plan runs into, so the rule takes the
    first Table I episode of `task` on which CAPE succeeded and MPD collided; failing that, the first on
    which CAPE succeeded; failing that, the first episode.
    """
    table = [r for r in records if r["study"] == "table" and r["task"] == task]
    if not table:
        raise ValueError(f"trajectory_figure.seed: 'auto' needs Table I episodes of {task!r}, the run has none")
    outcome = {(r["method"], r["seed"]): r["outcome"] for r in table}
    seeds = sorted({r["seed"] for r in table})
    rules = (("the first where CAPE succeeded and MPD collided",
              lambda s: outcome.get(("CAPE", s)) == "success" and outcome.get(("MPD", s)) == "collision"),
             ("the first where CAPE succeeded (MPD never collided where it did)",
              lambda s: outcome.get(("CAPE", s)) == "success"))
    for why, rule in rules:
        chosen = [s for s in seeds if rule(s)]
        if chosen:
            return chosen[0], why
    return seeds[0], "the first episode (CAPE succeeded in none)"


def _run(command: list[str], log_path: Path, extra_env: dict | None = None) -> None:
    """Runs a stage's command, echoing its output live and keeping a log."""
    print("$ " + " ".join(command), flush=True)
    # One torch thread: on two cores a second thread slows the small network down (measured), and the
    # data-loading worker needs the other core.
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(extra_env or {})}
    with log_path.open("w") as log:
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                   env=env)
        for line in process.stdout:
            sys.stdout.write(line)
            log.write(line)
        if process.wait() != 0:
            raise SystemExit(f"stage failed ({process.returncode}): {' '.join(command)}; log: {log_path}")


class StageClock:
    """Wall time per stage in `out/stage_times.json`, so a resumed run still reports what each stage took."""

    def __init__(self, out: Path):
        self.path = out / STAGE_TIMES
        self.times: dict[str, float] = json.loads(self.path.read_text()) if self.path.exists() else {}
        self._lock = threading.Lock()  # the two trainings finish in their own threads

    def record(self, stage: str, started: float, accumulate: bool = False) -> None:
        """Stores the time since `started`; `accumulate` adds it to earlier invocations' (evaluation resumes)."""
        with self._lock:
            seconds = time.perf_counter() - started + (self.times.get(stage, 0.0) if accumulate else 0.0)
            self.times[stage] = round(seconds, 1)
            self.path.write_text(json.dumps(self.times, indent=2))


def make_data(config: dict, out: Path) -> tuple[Path, bool]:
    """The RRT dataset under `out/dataset`, and whether it was made now (False: an earlier run's)."""
    root = out / "dataset"
    if (root / "meta" / "info.json").exists():
        print(f"[data] reusing {root}")
        return root, False
    data = config["data"]
    _run([sys.executable, "-m", "lerobot_cape.data.make_dataset", "--num-trajectories", str(data["num_trajectories"]),
          "--root", str(root), "--seed", str(data["seed"])], out / "make_dataset.log")
    return root, True


def checkpoint_inference(config: dict) -> dict:
    """The inference settings the trained checkpoint carries: the run's shared `inference`, then the CAPE
    row's, so that a user who loads it elsewhere plans as the table's CAPE does. The rows themselves do not
    read them (`runner.load_policy` starts every row from the paper's defaults). Not the obstacles' motion:
    whether a cloud's rows stay the same points is a property of the user's pipeline, so a checkpoint loads
    with the paper's static cost until its user says so; nor what the row sets on the moving scenes alone
    (`MOVING_SCENES_ONLY`), so that it plans a static scene as the table's CAPE does."""
    moving = {*MOVING_OBSTACLE_INFERENCE, "moving_m", "moving_delta", *MOVING_SCENES_ONLY}
    row = {k: v for k, v in METHODS["CAPE"].items() if k not in moving}
    return {**config.get("inference", {}), **row}


def trained_steps(train_dir: Path) -> int | None:
    """The step of the last checkpoint `lerobot-train` saved under `train_dir` (None: none saved)."""
    state = train_dir / "checkpoints" / "last" / "training_state" / "training_step.json"
    return int(json.loads(state.read_text())["step"]) if state.exists() else None


def resume_training(train_dir: Path, steps: int, log_path: Path, stage: str, dataset_root: Path) -> bool:
    """Resumes an interrupted training from its last checkpoint (`lerobot-train --resume=true`, whose data order
    and random state continue where they stopped); False when there is nothing to resume, after moving aside a
    folder without a checkpoint (lerobot-train refuses an existing output dir)."""
    done = trained_steps(train_dir)
    if done is None:
        if train_dir.exists():
            shutil.move(train_dir, train_dir.with_name(f"{train_dir.name}.interrupted.{int(time.time())}"))
        return False
    if done > steps:
        raise SystemExit(f"{train_dir}: expected a training of at most {steps} steps to resume, got a checkpoint at "
                         f"step {done} (another config's run; use another --out)")
    print(f"{stage} resuming {train_dir} from step {done} of {steps}", flush=True)
    saved = train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    # The folders again: the saved config holds them as given, relative to where the run started.
    _run([sys.executable, "-m", "lerobot.scripts.lerobot_train", f"--config_path={saved}", "--resume=true",
          f"--steps={steps}", f"--output_dir={train_dir}", f"--dataset.root={dataset_root}"],
         log_path.with_name(f"{log_path.stem}.resumed.{done}.log"))
    return True


def adopt_training(source: Path, out: Path, config: dict) -> bool:
    """Makes `source`, a CAPE training's checkpoint folder made elsewhere (`pretrained_model/` and
    `training_state/`, as `lerobot-train` saves them: another machine's, a GPU's, or the repository's
    `checkpoints/full_run/cape`), this run's CAPE training, so that `train` reuses it (or resumes it, where it
    stopped early and kept its optimizer state). A run that already has a training keeps it (False). One made
    with other settings than `config["train"]` is refused, naming the setting."""
    last = out / "train" / "checkpoints" / "last"
    if trained_steps(out / "train") is not None:
        print(f"[train] {out / 'train'} has its own training; not adopting {source}", flush=True)
        return False
    saved_path = source / "pretrained_model" / "train_config.json"
    step_path = source / "training_state" / "training_step.json"
    for path in (saved_path, step_path):
        if not path.is_file():
            raise SystemExit(f"--adopt-cape-training {source}: expected a lerobot-train checkpoint folder with "
                             f"{path.relative_to(source)}, got none")
    saved, step = json.loads(saved_path.read_text()), int(json.loads(step_path.read_text())["step"])
    t = config["train"]
    expected = {"policy.type": "cape", "steps": t["steps"], "seed": t["seed"], "batch_size": t["batch_size"],
                **t.get("policy", {})}
    for key, value in expected.items():
        section, _, name = key.rpartition(".")
        got = (saved.get(section, {}) if section else saved).get(name)
        if not _same_setting(got, value):
            raise SystemExit(f"--adopt-cape-training {source}: expected {key} {value!r} (this config's), "
                             f"got {got!r}")
    resumable = (source / "training_state" / "optimizer_state.safetensors").is_file()
    if step > t["steps"] or (step < t["steps"] and not resumable):
        raise SystemExit(f"--adopt-cape-training {source}: expected a training of {t['steps']} steps, or an "
                         f"unfinished one with its optimizer state to resume, got step {step}")
    # lerobot-train's own layout, checkpoints/<step> and `last` linking to it: a resumed training re-links
    # `last` at its next save, which fails on a real folder.
    step_dir = last.parent / f"{step:06d}"
    for path in (last, step_dir):
        if path.exists() or path.is_symlink():
            shutil.move(path, path.with_name(f"{path.name}.replaced.{int(time.time())}"))
    last.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(source, step_dir)
    last.symlink_to(step_dir.name)
    print(f"[train] adopted {source} (step {step} of {t['steps']}) as {step_dir}", flush=True)
    # The inference settings a checkpoint carries for its users (`checkpoint_inference`) do not change the network:
    # the copy takes this config's (a row chosen since the training was made), saying which.
    inference = checkpoint_inference(config)
    changed = {k: v for k, v in inference.items() if not _same_setting(saved["policy"].get(k), v)}
    if changed:
        model = step_dir / "pretrained_model"
        policy_config = json.loads((model / "config.json").read_text())
        (model / "config.json").write_text(json.dumps({**policy_config, **changed}, indent=4))
        saved["policy"].update(changed)
        (model / "train_config.json").write_text(json.dumps(saved, indent=4))
        moves = ", ".join(f"{k} {policy_config.get(k)!r} -> {v!r}" for k, v in changed.items())
        print(f"[train] the adopted checkpoint carries this config's inference settings: {moves}", flush=True)
    return True


NETWORK_RECORD = "network.json"  # in a run folder: the CAPE network its episode records were made with


def network_digest(policy_path: Path | None) -> str | None:
    """sha256 of a checkpoint's weights (`model.safetensors`); None for a run without a CAPE checkpoint."""
    if policy_path is None:
        return None
    return hashlib.sha256((Path(policy_path) / "model.safetensors").read_bytes()).hexdigest()


def record_network(out: Path, policy_path: Path | None) -> None:
    """Writes `out/network.json`, naming the network this run's records are made with (where it has none yet),
    so that the records can later join another run folder on the same network (`adopt_records`)."""
    path = out / NETWORK_RECORD
    digest = network_digest(policy_path)
    if path.is_file():
        made_with = json.loads(path.read_text())["model_sha256"]
        if made_with != digest:
            print(f"[eval] {out}'s records were made with network {made_with}; this run evaluates {digest}: the "
                  f"jobs it has finished are reused as they are", flush=True)
        return
    path.write_text(json.dumps({"policy_path": None if policy_path is None else str(policy_path),
                                "model_sha256": digest}, indent=2) + "\n")


def adopt_records(source: Path, out: Path, policy_path: Path | None) -> int:
    """Copies episode records made elsewhere (`source/episodes/*.jsonl`, with the `source/network.json` their run
    wrote; e.g. the repository's `checkpoints/full_run/results_sweep_mpd`) into this run, which then reuses
    them as its own finished episodes, when this run evaluates the same network (or, both, none). A job this run
    has no fewer records of is kept; one it has fewer of is moved aside (`.replaced.<time>`), not lost. Returns
    how many jobs' records were copied."""
    made_with_path = source / NETWORK_RECORD
    if not made_with_path.is_file():
        raise SystemExit(f"--adopt-records {source}: expected the {NETWORK_RECORD} of the run that made the records, "
                         f"got none")
    made_with = json.loads(made_with_path.read_text()).get("model_sha256")
    digest = network_digest(policy_path)
    if made_with != digest:
        print(f"[eval] not adopting {source}: its records were made with network {made_with}, this run evaluates "
              f"{digest}", flush=True)
        return 0
    if not _adopt_calibration(source, out):
        return 0
    episodes = out / "episodes"
    episodes.mkdir(parents=True, exist_ok=True)
    copied = 0
    for carried in sorted((source / "episodes").glob("*.jsonl")):
        target = episodes / carried.name
        if target.is_file():
            if len(target.read_text().splitlines()) >= len(carried.read_text().splitlines()):
                continue
            shutil.move(target, target.with_name(f"{target.name}.replaced.{int(time.time())}"))
        shutil.copyfile(carried, target)
        copied += 1
    if not (out / NETWORK_RECORD).is_file():
        shutil.copyfile(made_with_path, out / NETWORK_RECORD)
    _adopt_invocations(source, out)
    print(f"[eval] adopted the records of {copied} jobs from {source}", flush=True)
    return copied


def _adopt_invocations(source: Path, out: Path) -> None:
    """The invocations that made the adopted records (`source`'s invocations.jsonl, where it has one) join this
    run's, each once, in the order they started: the results name every commit their episodes ran from."""
    carried = source / INVOCATIONS
    if not carried.is_file():
        return
    own = out / INVOCATIONS
    lines = [*carried.read_text().splitlines(), *(own.read_text().splitlines() if own.is_file() else [])]
    invocations = list({json.dumps(i, sort_keys=True): i for i in map(json.loads, filter(str.strip, lines))}.values())
    invocations.sort(key=lambda i: i.get("started_utc", ""))
    partial = own.with_name(own.name + ".partial")  # written whole, then moved: no half-written log
    partial.write_text("".join(json.dumps(i) + "\n" for i in invocations))
    partial.replace(own)


def _adopt_calibration(source: Path, out: Path) -> bool:
    """The latency calibration the records were made under (`source`'s, if it has one) becomes this run's, so that
    its modelled latencies stay theirs: copied where this run has none, or has one it extends (the same unit costs
    and fewer). False, adopting nothing, when this run's calibration gives another cost to some unit."""
    carried, own = source / CALIBRATION_FILE, out / CALIBRATION_FILE
    if not carried.is_file():
        return True
    if not own.is_file():
        out.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(carried, own)
        return True
    carried_costs = json.loads(carried.read_text())["unit_costs"]
    own_costs = json.loads(own.read_text())["unit_costs"]
    shared = set(carried_costs) & set(own_costs)
    if any(carried_costs[item] != own_costs[item] for item in shared):
        print(f"[eval] not adopting {source}: its records were made under another latency calibration than "
              f"{own}", flush=True)
        return False
    if set(carried_costs) > set(own_costs):  # the carried one extends this run's
        shutil.move(own, own.with_name(f"{own.name}.replaced.{int(time.time())}"))
        shutil.copyfile(carried, own)
    return True


def _same_setting(got, expected) -> bool:
    """A saved config value (JSON: lists for tuples) against a run config's (JSON, or a CLI string)."""
    if isinstance(expected, (list, tuple)) and isinstance(got, (list, tuple)):
        return len(got) == len(expected) and all(map(_same_setting, got, expected))
    if isinstance(expected, float) or isinstance(got, float):
        try:
            return float(got) == float(expected)
        except (TypeError, ValueError):
            return False
    return got == expected or str(got).lower() == str(expected).lower()


def train(config: dict, out: Path, dataset_root: Path) -> tuple[Path, bool]:
    """The checkpoint `lerobot-train` leaves under `out/train`, and whether it was trained now."""
    train_dir = out / "train"
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    t = config["train"]
    if trained_steps(train_dir) == t["steps"]:
        print(f"[train] reusing {checkpoint}")
        return checkpoint, False
    if resume_training(train_dir, t["steps"], out / "train.log", "[train]", dataset_root):
        return checkpoint, True
    flags = [f"--{k}={v}" for k, v in t.get("policy", {}).items()]
    flags += [f"--policy.{k}={str(v).lower() if isinstance(v, bool) else v}"
              for k, v in checkpoint_inference(config).items()]
    # The CLI by module path, so a venv that is not activated still finds it.
    _run([sys.executable, "-m", "lerobot.scripts.lerobot_train", "--policy.type=cape", "--policy.device=cpu", "--policy.push_to_hub=false",
          f"--dataset.repo_id={DATASET_REPO_ID}", f"--dataset.root={dataset_root}", f"--steps={t['steps']}",
          f"--batch_size={t['batch_size']}", f"--seed={t['seed']}", f"--num_workers={t.get('num_workers', 1)}",
          "--wandb.enable=false", f"--log_freq={t.get('log_freq', 100)}", f"--save_freq={t.get('save_freq', t['steps'])}",
          f"--output_dir={train_dir}", *flags], out / "train.log")
    return checkpoint, True


def _diffusion_default(name: str):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    return {f.name: f.default for f in dataclasses.fields(DiffusionConfig)}[name]


def trained_dp_chunk(config: dict) -> tuple[int, int]:
    """(horizon, n_action_steps) of the Diffusion Policy `config["train_dp"]` trains (LeRobot's defaults
    unless it sets them): the table's DP rows run on it."""
    policy = config["train_dp"].get("policy", {})
    return tuple(int(policy.get(k, _diffusion_default(k))) for k in DP_CHUNK)


def checkpoint_dp_chunk(path: Path) -> tuple[int, int]:
    """(horizon, n_action_steps) of a `diffusion` or `cape_dp_guidance` checkpoint."""
    saved = json.loads((path / "config.json").read_text())
    return tuple(int(saved.get(k, _diffusion_default(k))) for k in DP_CHUNK)


def row_dp_chunk(method: str) -> tuple[int, int] | None:
    """The (horizon, n_action_steps) a DP row names (`methods.METHODS`), None where it names none."""
    row = METHODS[method]
    return (int(row["horizon"]), int(row["n_action_steps"])) if "horizon" in row else None


def job_dp_chunk(job: Job) -> tuple[int, int] | None:
    """The chunk a DP job runs on (its row's, `methods.METHODS`, or its sweep point's); None where it names none
    (a row of a config's own): the table's DP checkpoint."""
    if "horizon" not in job.overrides:
        return None
    return int(job.overrides["horizon"]), int(job.overrides["n_action_steps"])


def check_dp_chunk(config: dict, chunk: tuple[int, int]) -> None:
    """Refuses a (horizon, n_action_steps) LeRobot's Diffusion Policy cannot train or run, before any training:
    the U-Net halves the horizon len(down_dims) times, and a chunk's executed actions start at the
    current observation, the last of n_obs_steps (`DiffusionPolicy.select_action`)."""
    policy = config["train_dp"].get("policy", {})
    horizon, n_action_steps = chunk
    down_dims = policy.get("down_dims", _diffusion_default("down_dims"))
    n_obs_steps = int(policy.get("n_obs_steps", _diffusion_default("n_obs_steps")))
    factor = 2 ** len(down_dims)
    if horizon < factor or horizon % factor:
        raise ValueError(f"horizon: expected a multiple of 2**len(down_dims) = {factor} (train_dp.policy.down_dims "
                         f"{list(down_dims)}), got {horizon}")
    if not 1 <= n_action_steps <= horizon - n_obs_steps + 1:
        raise ValueError(f"n_action_steps: expected 1..horizon - n_obs_steps + 1 = {horizon - n_obs_steps + 1} "
                         f"(horizon {horizon}, n_obs_steps {n_obs_steps}), got {n_action_steps}")


def _dp_suffix(config: dict, chunk: tuple[int, int] | None) -> str:
    """"" for the table's DP training (folders train_dp, dp_guidance), "_h16_a8" for another chunk's."""
    return "" if chunk is None or chunk == trained_dp_chunk(config) else f"_h{chunk[0]}_a{chunk[1]}"


_DP_DATASET_LOCK = threading.Lock()  # the trainings run in threads; the converted dataset is made once


def _dp_dataset(out: Path, dataset_root: Path) -> Path:
    from lerobot_cape.dp_guidance.dataset import goal_as_environment_state

    dp_dataset = out / "dataset_dp"
    with _DP_DATASET_LOCK:
        if not (dp_dataset / "meta" / "info.json").exists():
            shutil.rmtree(dp_dataset, ignore_errors=True)
            goal_as_environment_state(dataset_root, dp_dataset, DP_DATASET_REPO_ID)
    return dp_dataset


def train_dp(config: dict, out: Path, dataset_root: Path, chunk: tuple[int, int] | None = None) -> tuple[Path, bool]:
    """LeRobot's Diffusion Policy trained by `lerobot-train --policy.type=diffusion` on the same demonstrations
    (`config["train_dp"]` is that lerobot-train config; `chunk`: (horizon, n_action_steps) instead of its own,
    the same data, steps and seed), and its `cape_dp_guidance` checkpoint under `out/dp_guidance` (another
    chunk's: `out/dp_guidance_h16_a8`); returns that and whether it was trained now."""
    from lerobot_cape.dp_guidance.checkpoint import write_guided_checkpoint

    suffix = _dp_suffix(config, chunk)
    guided = out / f"dp_guidance{suffix}"
    if (guided / "config.json").exists():
        print(f"[train_dp{suffix}] reusing {guided}")
        return guided, False
    dp_dataset = _dp_dataset(out, dataset_root)
    train_dir = out / f"train_dp{suffix}"
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    if trained_steps(train_dir) == config["train_dp"]["steps"] or resume_training(
            train_dir, config["train_dp"]["steps"], out / f"train_dp{suffix}.log", f"[train_dp{suffix}]", dp_dataset):
        write_guided_checkpoint(checkpoint, guided)
        return guided, True
    train_config = out / f"train_dp{suffix}.json"
    settings = {**config["train_dp"], "dataset": {"repo_id": DP_DATASET_REPO_ID}}
    if suffix:
        check_dp_chunk(config, chunk)
        settings["policy"] = {**settings.get("policy", {}), **dict(zip(DP_CHUNK, chunk, strict=True))}
    train_config.write_text(json.dumps(settings, indent=2))
    _run([sys.executable, "-m", "lerobot.scripts.lerobot_train", f"--config_path={train_config}",
          f"--dataset.root={dp_dataset}", f"--output_dir={train_dir}"], out / f"train_dp{suffix}.log")
    write_guided_checkpoint(train_dir / "checkpoints" / "last" / "pretrained_model", guided)
    return guided, True


def train_all(config: dict, out: Path, dataset_root: Path, clock: StageClock, cape: bool,
              dp_chunks: list[tuple[int, int] | None]) -> tuple[Path | None, dict]:
    """CAPE's training (if `cape`) and one Diffusion Policy training per chunk of `dp_chunks` (None: the table's),
    two at a time: each runs one torch thread, so on two or more cores a pair takes about as long as the
    slower one instead of their sum. Returns CAPE's checkpoint and {chunk: cape_dp_guidance checkpoint}."""

    def timed(stage: str, run, *args) -> Path:
        started = time.perf_counter()
        path, trained = run(config, out, dataset_root, *args)
        if trained:
            clock.record(stage, started)
        return path

    side_by_side = (os.cpu_count() or 1) >= 2
    with ThreadPoolExecutor(max_workers=2 if side_by_side else 1) as pool:
        cape_future = pool.submit(timed, "train_s", train) if cape else None
        dp_futures = {chunk: pool.submit(timed, f"train_dp{_dp_suffix(config, chunk)}_s", train_dp, chunk)
                      for chunk in dp_chunks}
        return (cape_future.result() if cape_future else None), {c: f.result() for c, f in dp_futures.items()}


def _job_worker(policy_path: str, job: Job, out: str, env_kwargs: dict,
                done_episodes) -> tuple[str, int, float]:
    from lerobot_cape.evaluation.runner import run_job

    started = time.perf_counter()
    # The main process draws one bar over every job's episodes; per-job bars from two workers would clash.
    records = run_job(policy_path, job, Path(out), env_kwargs, show_progress=False,
                      on_episode=lambda record: done_episodes.put(record.seed))
    return job.name, len(records), time.perf_counter() - started


def evaluate(jobs: list[Job], config: dict, out: Path, policy_path: Path | None, workers: int,
             dp_policy_path: Path | dict | None = None) -> None:
    """Runs `jobs`; the DP rows' on `dp_policy_path` (a `cape_dp_guidance` checkpoint, or {chunk: checkpoint}
    with None the table's: each job on its chunk's, `job_dp_chunk`), the rest on `policy_path` (None: no
    job needs a checkpoint, e.g. only the OMPL rows)."""
    dp_paths = dp_policy_path if isinstance(dp_policy_path, dict) else {None: dp_policy_path}
    jobs = [j for j in jobs if not _job_done(out, j)]
    total = sum(len(j.episodes) for j in jobs)
    print(f"[eval] {len(jobs)} jobs, {total} episodes, {workers} worker(s)", flush=True)
    if not jobs:
        return
    env_kwargs = config.get("env", {})
    # Longest jobs first so the two workers finish together; spawn keeps EGL and torch state per process.
    jobs.sort(key=lambda j: (-len(j.episodes), j.method != "DP+Guidance"))
    context = mp.get_context("spawn")
    with (context.Manager() as manager, ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool,
          tqdm(total=total, desc="[eval]", unit="episode") as progress):
        done_episodes = manager.Queue()
        pending = {pool.submit(_job_worker, str(dp_paths[job_dp_chunk(job)] if job.overrides.get("planner") in
                                                DIFFUSION_POLICY_PLANNERS else policy_path),
                               job, str(out), env_kwargs, done_episodes)
                   for job in jobs}
        while pending:
            finished, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            while not done_episodes.empty():
                done_episodes.get()
                progress.update()
            for future in finished:
                name, n, seconds = future.result()
                progress.write(f"[eval] {name}: {n} episodes in {seconds:.0f} s")


def _job_done(out: Path, job: Job) -> bool:
    path = out / "episodes" / f"{job.name}.jsonl"
    return path.exists() and len(path.read_text().splitlines()) == len(job.episodes)


def _guided_checkpoint(path: Path, out: Path, config: dict) -> Path:
    """`path` when it is a `cape_dp_guidance` checkpoint; a `diffusion` one gets its own under `out`:
    `dp_guidance` for the chunk of the config's `train_dp`, `dp_guidance_h16_a8` for (16, 8), and so on."""
    if not (path / "config.json").is_file():
        raise SystemExit(f"--dp-policy-path: expected a checkpoint folder with a config.json, got {str(path)!r}")
    if json.loads((path / "config.json").read_text()).get("type") != "diffusion":
        return path
    from lerobot_cape.dp_guidance.checkpoint import write_guided_checkpoint

    chunk = checkpoint_dp_chunk(path)
    suffix = "" if "train_dp" not in config else _dp_suffix(config, chunk)
    return write_guided_checkpoint(path, out / f"dp_guidance{suffix}")


def given_dp_checkpoints(paths: Path | list[Path] | None, out: Path, config: dict) -> dict:
    """{(horizon, n_action_steps): cape_dp_guidance checkpoint} of the checkpoints given (--dp-policy-path, once
    per chunk), with None (the table's, for a job that names no chunk) the only one given, or the one of the
    config's training's chunk. Two of one chunk are refused: which one a row ran on would be a guess."""
    paths = [] if paths is None else [paths] if isinstance(paths, str | Path) else list(paths)
    given: dict = {}
    for path in paths:
        guided = _guided_checkpoint(Path(path), out, config)
        chunk = checkpoint_dp_chunk(guided)
        if chunk in given and given[chunk] != guided:
            raise SystemExit(f"--dp-policy-path: expected one checkpoint per (horizon, n_action_steps), got "
                             f"{given[chunk]} and {guided}, both {chunk}")
        given[chunk] = guided
    if len(given) == 1:
        given[None] = next(iter(given.values()))
    elif "train_dp" in config and trained_dp_chunk(config) in given:
        given[None] = given[trained_dp_chunk(config)]
    return given


def prepare_checkpoints(config: dict, out: Path, jobs: list[Job], clock: StageClock, policy_path: Path | None = None,
                        dp_policy_path: Path | list[Path] | None = None,
                        figure: bool = False) -> tuple[Path | None, dict, list[Job]]:
    """(CAPE's checkpoint, {DP chunk: cape_dp_guidance checkpoint}, the jobs that have their checkpoint),
    training here what is not given and some job needs.

    CAPE's (the cape rows and the figure) is `policy_path`, else trained from `config["train"]`. Each DP job
    runs on the checkpoint of its (horizon, n_action_steps) (`job_dp_chunk`: its row's, or its sweep point's):
    the one of `dp_policy_path` (one checkpoint per chunk) with that chunk, else `config["train_dp"]` trained
    with that chunk. The rows' DP trainings are made only without `policy_path` (with it, a row whose chunk is
    not given is left out); a sweep's also with it (a sweep adds trainings beside a run's checkpoints).
    Nothing is trained, not even the data made, when no job needs it (a sweep of the OMPL rows).
    """
    dp_jobs = [j for j in jobs if j.overrides.get("planner") in DIFFUSION_POLICY_PLANNERS]
    cape_jobs = [j for j in jobs if j not in dp_jobs and j.overrides.get("planner") not in CLASSICAL_PLANNERS]
    dp_paths = given_dp_checkpoints(dp_policy_path, out, config)
    trainable = "data" in config and "train_dp" in config
    table_chunk = trained_dp_chunk(config) if trainable else None

    def training(chunk):  # the config's own chunk, asked for by name or not, is the config's training (train_dp)
        return None if chunk == table_chunk else chunk

    to_train: list = []
    for job in dp_jobs:
        chunk = job_dp_chunk(job)
        if chunk in dp_paths or not trainable or (policy_path is not None and not job.study.startswith(SWEEP_PREFIX)):
            continue
        if training(chunk) not in to_train:
            if chunk is not None:
                check_dp_chunk(config, chunk)  # a chunk LeRobot refuses fails before any training
            to_train.append(training(chunk))
    train_cape = policy_path is None and bool(cape_jobs or figure)
    if train_cape or to_train:
        stage_started = time.perf_counter()
        dataset_root, made = make_data(config, out)
        if made:
            clock.record("data_s", stage_started)
        cape_path, trained = train_all(config, out, dataset_root, clock, train_cape, to_train)
        policy_path = policy_path or cape_path
        for job in dp_jobs:
            chunk = job_dp_chunk(job)
            if chunk not in dp_paths and training(chunk) in trained:
                dp_paths[chunk] = trained[training(chunk)]
    for job in dp_jobs:
        chunk = job_dp_chunk(job)
        if chunk is not None and chunk in dp_paths and checkpoint_dp_chunk(dp_paths[chunk]) != chunk:
            raise SystemExit(f"{dp_paths[chunk]}: expected a checkpoint with (horizon, n_action_steps) {chunk} for "
                             f"{job.name}, got {checkpoint_dp_chunk(dp_paths[chunk])}")
    missing = sorted({job.method if job_dp_chunk(job) is None else f"{job.method} {job_dp_chunk(job)}"
                      for job in dp_jobs if job_dp_chunk(job) not in dp_paths})
    if missing:
        print(f"[eval] no DP checkpoint (--dp-policy-path, or data and train_dp in the config) for {missing}: "
              "left out", flush=True)
    return policy_path, dp_paths, [j for j in jobs if j not in dp_jobs or job_dp_chunk(j) in dp_paths]


# The packages an episode's floating point depends on: a rerun on another machine or after an upgrade may end an
# episode a step apart (the same commit, 16 of 20 crossing (Limited) episodes identical on a new machine),
# so each invocation names what it ran on.
RUN_PACKAGES: tuple[str, ...] = ("lerobot_policy_cape", "lerobot", "torch", "mujoco", "mink", "ompl", "numpy")


def software_and_machine() -> dict:
    """The versions of `RUN_PACKAGES` and the machine this process runs on, for the run's records."""
    from importlib.metadata import PackageNotFoundError, version

    def installed(name: str) -> str | None:
        try:
            return version(name)
        except PackageNotFoundError:
            return None

    return {"packages": {name: installed(name) for name in RUN_PACKAGES},
            "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, {_cpu_model()}, "
                       f"Python {platform.python_version()}"}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "CPU model unknown"


def log_invocation(out: Path, command: str) -> list[dict]:
    """Appends this invocation (its command, commit, start, packages and machine) to `out`/invocations.jsonl;
    returns them all."""
    path = out / INVOCATIONS
    with path.open("a") as log:
        log.write(json.dumps({"command": command, "commit": source_commit(),
                              "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                              **software_and_machine()}) + "\n")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def source_commit() -> str | None:
    """The git commit the package runs from ("+changes" when the tree differs from it), None outside a
    checkout (an installed wheel)."""
    source = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=source, capture_output=True,
                                text=True, check=True).stdout.strip()
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=source,
                                 capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return f"{commit}+changes" if changed else commit


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="reproduce_default",
                        help="a JSON file, or a bundled config by name (default: reproduce_default)")
    parser.add_argument("--full", action="store_true", help="shorthand for --config reproduce_full")
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--policy-path", type=Path, help="evaluate this checkpoint instead of training one")
    parser.add_argument("--dp-policy-path", type=Path, action="append",
                        help="a DP checkpoint (type diffusion or cape_dp_guidance), once per (horizon, "
                             "n_action_steps): each DP row runs on the one of its chunk; with --policy-path a row "
                             "whose chunk is not given is left out, a sweep's other chunks are trained")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--train-only", nargs="?", const="all", choices=("all", "cape"),
                        help="make the data and train the checkpoints the config's jobs need, then stop (e.g. the "
                             "full run's, before the baseline sweeps that choose its rows); `--train-only cape`: "
                             "CAPE's alone (what the MPD sweep needs), not Diffusion Policy's")
    parser.add_argument("--adopt-cape-training", type=Path, metavar="DIR",
                        help="a CAPE training's checkpoint folder made elsewhere (pretrained_model/, training_state/) "
                             "with this config's train settings: used as this run's training unless --out has one")
    parser.add_argument("--adopt-records", type=Path, metavar="DIR",
                        help="episode records made elsewhere (DIR/episodes/*.jsonl and the DIR/network.json their run "
                             "wrote): reused as this run's finished episodes when it evaluates the same network")
    args = parser.parse_args(argv)
    config_path = resolve_config("reproduce_full" if args.full else args.config)
    config = json.loads(config_path.read_text())
    os.environ.setdefault("MUJOCO_GL", "egl")
    args.out.mkdir(parents=True, exist_ok=True)
    from lerobot_cape.envs.scenes import layout_split

    # The config's env.layout_split, else $CAPE_LAYOUT_SPLIT, else "eval"; every env gets it explicitly.
    split = layout_split(config.get("env", {}).get("layout_split"))
    config = {**config, "env": {**config.get("env", {}), "layout_split": split}}
    print(f"[cape-reproduce] config {config_path.name}, {split} layouts: {config.get('description', '')}", flush=True)

    command = " ".join(["cape-reproduce", *(argv if argv is not None else sys.argv[1:])])
    invocations = log_invocation(args.out, command)
    if args.adopt_cape_training is not None:
        adopt_training(args.adopt_cape_training, args.out, config)
    clock = StageClock(args.out)
    started = time.perf_counter()
    jobs = plan_jobs(config, args.out)  # a bad config fails here, before any training
    figure = config.get("trajectory_figure")
    if args.train_only == "cape":
        jobs = [j for j in jobs if j.overrides.get("planner") not in DIFFUSION_POLICY_PLANNERS]
    policy_path, dp_paths, jobs = prepare_checkpoints(config, args.out, jobs, clock, args.policy_path,
                                                      args.dp_policy_path, figure=bool(figure))
    if args.train_only:
        print(f"[cape-reproduce] --train-only: checkpoints in {args.out.resolve()}: {policy_path}, "
              f"{', '.join(str(p) for p in dict.fromkeys(dp_paths.values()))}", flush=True)
        return
    if args.adopt_records is not None:
        adopt_records(args.adopt_records, args.out, policy_path)
        invocations = [json.loads(line) for line in (args.out / INVOCATIONS).read_text().splitlines() if line.strip()]
    record_network(args.out, policy_path)
    stage_started = time.perf_counter()
    calibration, calibrated = calibrate_latency_stage(config, args.out, jobs, policy_path, dp_paths)
    if calibrated:
        clock.record("calibrate_s", stage_started)
    if calibration is not None:
        auto = [j for j in jobs if j.latency.get("calibration") == str(calibration)]
        require_latency_costs(auto[0].latency, auto)  # the calibration has every row's unit costs
    stage_started = time.perf_counter()
    evaluate(jobs, config, args.out, policy_path, args.workers, dp_paths)
    # This run's jobs only: the folder may keep an earlier run's files with other settings (to resume them).
    job_names = [job.name for job in jobs]
    if figure:
        figure_seed, why = figure["seed"], "set in the config"
        if figure_seed == FIGURE_AUTO:
            from lerobot_cape.evaluation.report import load_records

            records = load_records(args.out, job_names)
            figure_seed, why = choose_figure_episode(records, figure["task"])
        print(f"[eval] trajectory figure: {figure['task']} episode {figure_seed}, {why}", flush=True)
        figure_runs = figure_jobs(config, figure_seed)
        evaluate(figure_runs, config, args.out, policy_path, args.workers)
        job_names += [job.name for job in figure_runs]
    clock.record("eval_s", stage_started, accumulate=True)

    from lerobot_cape.evaluation.report import write_report

    # With --policy-path nothing of the table's was trained; a sweep's DP trainings (and their data) may have been.
    stages = {k: v for k, v in clock.times.items()
              if not args.policy_path or k in ("eval_s", "data_s", "calibrate_s") or k.startswith("train_dp")}
    run_info = {
        "command": command,
        # A run resumed over several invocations may span commits: each one's, in order.
        "invocations": invocations,
        "config": config_path.name,
        "layout_split": split,
        "settings": config,
        "policy_path": None if policy_path is None else str(policy_path),
        "dp_policy_path": None if dp_paths.get(None) is None else str(dp_paths[None]),
        # Every DP checkpoint a job ran on, by its chunk (a sweep's trainings).
        "dp_policy_paths": {f"horizon {c[0]}, n_action_steps {c[1]}": str(p) for c, p in dp_paths.items() if c},
        "commit": source_commit(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.platform()}",
        "packages": software_and_machine()["packages"],  # this invocation's; earlier ones' are in `invocations`
        # Every stage's own time, summed over the invocations that ran it (a resumed run reuses stages).
        **stages,
        # The stages' times summed (the key's name kept for older results): more than the clock showed where
        # stages ran side by side (the DP trainings beside CAPE's); `this_invocation_s` is the wall clock.
        "wall_time_s": round(sum(stages.values()), 1),
        "this_invocation_s": round(time.perf_counter() - started, 1),
    }
    from lerobot_cape.evaluation.realtime import LatencySettings

    if config.get("latency"):
        run_info["latency"] = LatencySettings.from_config(config["latency"]).describe()  # the calibration used
    realtime_latency = next((j.latency for j in jobs if j.study == "realtime" and j.latency), None)
    if realtime_latency:
        run_info["realtime_latency"] = LatencySettings.from_config(realtime_latency).describe()
    if figure:
        run_info["trajectory_figure"] = {"task": figure["task"], "seed": figure_seed}
    print(write_report(args.out, run_info, job_names))
    print(f"[cape-reproduce] results in {args.out.resolve()} (results.md, results.json, *.png, videos/)")


if __name__ == "__main__":
    main()
