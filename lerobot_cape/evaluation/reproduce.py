"""The main job: RRT data -> `lerobot-train` -> the four methods on identical episodes -> Table I.

    cape-reproduce                      # default size (the bundled config reproduce_default), CPU
    cape-reproduce --full               # the whole table and the ablations (reproduce_full)
    cape-reproduce --config my_run.json # a config file of your own; a bundled one by name

The bundled configs are package data in `lerobot_cape/evaluation/configs/`, so a plain
`pip install` runs the same job as the source tree.

Each stage skips itself when its output already exists, so an interrupted run resumes; nothing
written is overwritten except the report. Episode seeds are benchmark episode indices (layout =
seed // 5, initial pose = seed % 5); the environment derives its layouts from its own evaluation
seed base, disjoint from the data seed.
"""

from __future__ import annotations

import argparse
import dataclasses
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

from lerobot_cape.evaluation.methods import (
    DIFFUSION_POLICY_PLANNERS,
    METHODS,
    TABLE_CELLS,
    Job,
    method_settings,
)

CONFIG_DIR = Path(__file__).resolve().parent / "configs"  # the bundled configs (package data)
DATASET_REPO_ID = "local/cape_rrt"
DP_DATASET_REPO_ID = "local/cape_rrt_dp"  # the same demonstrations, the goal as Diffusion Policy's env state
FIGURE_AUTO = "auto"  # trajectory_figure.seed: chosen from Table I's outcomes by `choose_figure_episode`
STAGE_TIMES = "stage_times.json"  # wall time of each stage, kept across resumed invocations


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


def plan_jobs(config: dict) -> list[Job]:
    """Every evaluation job the config asks for; identical episodes for every method of a study.

    `config["inference"]` (optional) holds policy settings every job shares, e.g. the guidance space and
    strength chosen on validation layouts; a study's own settings (the swept lambda, m, delta, chi) win.
    The trajectory figure is left out: `figure_jobs` plans it once Table I has run (its `"seed": "auto"`
    reads Table I's outcomes).
    `config["latency"]` (optional; none: the synchronous rollout, which charges no planning time) charges
    every job's planning time in simulated time (`realtime.LatencySettings`: {"mode": "fixed", "periods": 2},
    {"mode": "modelled", "calibration": "<cape-calibrate-latency file>"} or {"mode": "measured"}).
    """
    inference = config.get("inference", {})
    latency = config.get("latency") or {}
    if latency:
        from lerobot_cape.evaluation.realtime import LatencySettings

        LatencySettings.from_config(latency)  # a bad field fails before any job runs
    return [dataclasses.replace(job, inference=dict(inference), latency=dict(latency)) for job in _study_jobs(config)]


def _study_jobs(config: dict) -> list[Job]:
    jobs = []
    table_episodes = spread_episodes(config["table"]["episodes"])
    tasks = config["table"].get("tasks", [c.task for c in TABLE_CELLS])
    methods = config["table"].get("methods", list(METHODS))  # a validation run compares a few rows
    for cell in (c for c in TABLE_CELLS if c.task in tasks):
        for method in methods:
            jobs.append(Job(method, cell.task, table_episodes, method_settings(method, cell.task), "table",
                            videos=config["table"].get("videos", 0)))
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


def _run(command: list[str], log_path: Path) -> None:
    """Runs a stage's command, echoing its output live and keeping a log."""
    print("$ " + " ".join(command), flush=True)
    # One torch thread: on two cores a second thread slows the small network down (measured), and the
    # data-loading worker needs the other core.
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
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
    read them (`runner.load_policy` starts every row from the paper's defaults)."""
    return {**config.get("inference", {}), **METHODS["CAPE"]}


def train(config: dict, out: Path, dataset_root: Path) -> tuple[Path, bool]:
    """The checkpoint `lerobot-train` leaves under `out/train`, and whether it was trained now."""
    train_dir = out / "train"
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    if checkpoint.exists():
        print(f"[train] reusing {checkpoint}")
        return checkpoint, False
    if train_dir.exists():  # an interrupted run: lerobot-train refuses an existing output dir
        shutil.move(train_dir, out / f"train.interrupted.{int(time.time())}")
    t = config["train"]
    flags = [f"--{k}={v}" for k, v in t.get("policy", {}).items()]
    flags += [f"--policy.{k}={str(v).lower() if isinstance(v, bool) else v}"
              for k, v in checkpoint_inference(config).items()]
    # The CLI by module path, so a venv that is not activated still finds it.
    _run([sys.executable, "-m", "lerobot.scripts.lerobot_train", "--policy.type=cape", "--policy.device=cpu", "--policy.push_to_hub=false",
          f"--dataset.repo_id={DATASET_REPO_ID}", f"--dataset.root={dataset_root}", f"--steps={t['steps']}",
          f"--batch_size={t['batch_size']}", f"--seed={t['seed']}", f"--num_workers={t.get('num_workers', 1)}",
          "--wandb.enable=false", f"--log_freq={t.get('log_freq', 100)}", f"--save_freq={t['steps']}",
          f"--output_dir={train_dir}", *flags], out / "train.log")
    return checkpoint, True


def train_dp(config: dict, out: Path, dataset_root: Path) -> tuple[Path, bool]:
    """LeRobot's Diffusion Policy trained by `lerobot-train --policy.type=diffusion` on the same demonstrations
    (`config["train_dp"]` is that lerobot-train config), and its `cape_dp_guidance` checkpoint under
    `out/dp_guidance`; returns that and whether it was trained now."""
    from lerobot_cape.dp_guidance.checkpoint import write_guided_checkpoint
    from lerobot_cape.dp_guidance.dataset import goal_as_environment_state

    guided = out / "dp_guidance"
    if (guided / "config.json").exists():
        print(f"[train_dp] reusing {guided}")
        return guided, False
    dp_dataset = out / "dataset_dp"
    if not (dp_dataset / "meta" / "info.json").exists():
        shutil.rmtree(dp_dataset, ignore_errors=True)
        goal_as_environment_state(dataset_root, dp_dataset, DP_DATASET_REPO_ID)
    train_dir = out / "train_dp"
    if train_dir.exists():  # an interrupted run: lerobot-train refuses an existing output dir
        shutil.move(train_dir, out / f"train_dp.interrupted.{int(time.time())}")
    train_config = out / "train_dp.json"
    train_config.write_text(json.dumps({**config["train_dp"], "dataset": {"repo_id": DP_DATASET_REPO_ID}}, indent=2))
    _run([sys.executable, "-m", "lerobot.scripts.lerobot_train", f"--config_path={train_config}",
          f"--dataset.root={dp_dataset}", f"--output_dir={train_dir}"], out / "train_dp.log")
    write_guided_checkpoint(train_dir / "checkpoints" / "last" / "pretrained_model", guided)
    return guided, True


def train_both(config: dict, out: Path, dataset_root: Path, clock: StageClock) -> tuple[Path, Path]:
    """CAPE's and Diffusion Policy's trainings side by side: each runs one torch thread, so on two or
    more cores the pair takes about as long as the slower one instead of their sum."""

    def timed(stage: str, run) -> Path:
        started = time.perf_counter()
        path, trained = run(config, out, dataset_root)
        if trained:
            clock.record(stage, started)
        return path

    side_by_side = (os.cpu_count() or 1) >= 2
    with ThreadPoolExecutor(max_workers=2 if side_by_side else 1) as pool:
        cape = pool.submit(timed, "train_s", train)
        dp = pool.submit(timed, "train_dp_s", train_dp)
        return cape.result(), dp.result()


def _job_worker(policy_path: str, job: Job, out: str, env_kwargs: dict,
                done_episodes) -> tuple[str, int, float]:
    from lerobot_cape.evaluation.runner import run_job

    started = time.perf_counter()
    # The main process draws one bar over every job's episodes; per-job bars from two workers would clash.
    records = run_job(policy_path, job, Path(out), env_kwargs, show_progress=False,
                      on_episode=lambda record: done_episodes.put(record.seed))
    return job.name, len(records), time.perf_counter() - started


def evaluate(jobs: list[Job], config: dict, out: Path, policy_path: Path, workers: int,
             dp_policy_path: Path | None = None) -> None:
    """Runs `jobs`; the DP rows' on `dp_policy_path` (a `cape_dp_guidance` checkpoint), the rest on `policy_path`."""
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
        pending = {pool.submit(_job_worker, str(dp_policy_path if job.overrides.get("planner") in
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


def _guided_checkpoint(path: Path, out: Path) -> Path:
    """`path` when it is a `cape_dp_guidance` checkpoint; a `diffusion` one gets its own under `out`."""
    if json.loads((path / "config.json").read_text()).get("type") != "diffusion":
        return path
    from lerobot_cape.dp_guidance.checkpoint import write_guided_checkpoint

    return write_guided_checkpoint(path, out / "dp_guidance")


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
    parser.add_argument("--dp-policy-path", type=Path,
                        help="with --policy-path: the DP rows' checkpoint (type diffusion or cape_dp_guidance); "
                             "without it they are left out")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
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

    clock = StageClock(args.out)
    started = time.perf_counter()
    dp_policy_path = args.dp_policy_path
    if args.policy_path:
        policy_path = args.policy_path
    else:
        stage_started = time.perf_counter()
        dataset_root, made = make_data(config, args.out)
        if made:
            clock.record("data_s", stage_started)
        policy_path, dp_policy_path = train_both(config, args.out, dataset_root, clock)
    if dp_policy_path is not None:
        dp_policy_path = _guided_checkpoint(dp_policy_path, args.out)
    stage_started = time.perf_counter()
    jobs = plan_jobs(config)
    if dp_policy_path is None:
        print("[eval] no DP checkpoint (--dp-policy-path): the DP rows are left out", flush=True)
        jobs = [j for j in jobs if j.overrides.get("planner") not in DIFFUSION_POLICY_PLANNERS]
    evaluate(jobs, config, args.out, policy_path, args.workers, dp_policy_path)
    # This run's jobs only: the folder may keep an earlier run's files with other settings (to resume them).
    job_names = [job.name for job in jobs]
    figure = config.get("trajectory_figure")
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

    stages = {"eval_s": clock.times["eval_s"]} if args.policy_path else dict(clock.times)
    run_info = {
        "command": " ".join(["cape-reproduce", *(argv if argv is not None else sys.argv[1:])]),
        "config": config_path.name,
        "layout_split": split,
        "settings": config,
        "policy_path": str(policy_path),
        "dp_policy_path": None if dp_policy_path is None else str(dp_policy_path),
        "commit": source_commit(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.platform()}",
        # Every stage's own time, summed over the invocations that ran it (a resumed run reuses stages).
        **stages,
        "wall_time_s": round(sum(stages.values()), 1),
        "this_invocation_s": round(time.perf_counter() - started, 1),
    }
    if config.get("latency"):
        from lerobot_cape.evaluation.realtime import LatencySettings

        run_info["latency"] = LatencySettings.from_config(config["latency"]).describe()  # the calibration used
    if figure:
        run_info["trajectory_figure"] = {"task": figure["task"], "seed": figure_seed}
    print(write_report(args.out, run_info, job_names))
    print(f"[cape-reproduce] results in {args.out.resolve()} (results.md, results.json, *.png, videos/)")


if __name__ == "__main__":
    main()
