"""The main job: RRT data -> `lerobot-train` -> the four methods on identical episodes -> Table I.

    cape-reproduce                      # default size (configs/reproduce_default.json), CPU
    cape-reproduce --config configs/reproduce_full.json   # the whole table and the ablations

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
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from lerobot_cape.evaluation.methods import METHODS, TABLE_CELLS, Job

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
DATASET_REPO_ID = "local/cape_rrt"
FIGURE_AUTO = "auto"  # trajectory_figure.seed: chosen from Table I's outcomes by `choose_figure_episode`
STAGE_TIMES = "stage_times.json"  # wall time of each stage, kept across resumed invocations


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
    """
    inference = config.get("inference", {})
    return [dataclasses.replace(job, inference=dict(inference)) for job in _study_jobs(config)]


def _study_jobs(config: dict) -> list[Job]:
    jobs = []
    table_episodes = spread_episodes(config["table"]["episodes"])
    tasks = config["table"].get("tasks", [c.task for c in TABLE_CELLS])
    for cell in (c for c in TABLE_CELLS if c.task in tasks):
        for method, overrides in METHODS.items():
            jobs.append(Job(method, cell.task, table_episodes, dict(overrides), "table",
                            videos=config["table"].get("videos", 0)))
    sweeps = config.get("ablations", {})
    if "lambda" in sweeps:
        sweep = sweeps["lambda"]
        for task in sweep["tasks"]:
            for value in sweep["values"]:
                for method in ("CAPE", "MPD+Refine", "MPD"):
                    jobs.append(Job(method, task, spread_episodes(sweep["episodes"]),
                                    {**METHODS[method], "guidance_scale": value}, "lambda"))
    if "m_delta" in sweeps:
        sweep = sweeps["m_delta"]
        for m in sweep["m"]:
            for delta in sweep["delta"]:
                jobs.append(Job("CAPE", sweep["task"], spread_episodes(sweep["episodes"]),
                                {**METHODS["CAPE"], "m": m, "delta": delta}, "m_delta"))
            jobs.append(Job("MPD+Refine", sweep["task"], spread_episodes(sweep["episodes"]),
                            {**METHODS["MPD+Refine"], "m": m}, "m_delta"))
    if "chi" in sweeps:
        sweep = sweeps["chi"]
        for chi in sweep["values"]:
            jobs.append(Job("CAPE", sweep["task"], spread_episodes(sweep["episodes"]),
                            {**METHODS["CAPE"], "chi": chi}, "chi"))
    return jobs


def figure_jobs(config: dict, seed: int) -> list[Job]:
    """The 3-D figure's two episodes (CAPE and MPD, every plan recorded) on benchmark episode `seed`."""
    task, inference = config["trajectory_figure"]["task"], config.get("inference", {})
    return [Job(method, task, (seed,), dict(METHODS[method]), "trajectories", videos=1, record_plans=True,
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

    def record(self, stage: str, started: float, accumulate: bool = False) -> None:
        """Stores the time since `started`; `accumulate` adds it to earlier invocations' (evaluation resumes)."""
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
    # The CLI by module path, so a venv that is not activated still finds it.
    _run([sys.executable, "-m", "lerobot.scripts.lerobot_train", "--policy.type=cape", "--policy.device=cpu", "--policy.push_to_hub=false",
          f"--dataset.repo_id={DATASET_REPO_ID}", f"--dataset.root={dataset_root}", f"--steps={t['steps']}",
          f"--batch_size={t['batch_size']}", f"--seed={t['seed']}", f"--num_workers={t.get('num_workers', 1)}",
          "--wandb.enable=false", f"--log_freq={t.get('log_freq', 100)}", f"--save_freq={t['steps']}",
          f"--output_dir={train_dir}", *flags], out / "train.log")
    return checkpoint, True


def _job_worker(policy_path: str, job: Job, out: str, env_kwargs: dict) -> tuple[str, int, float]:
    from lerobot_cape.evaluation.runner import run_job

    started = time.perf_counter()
    records = run_job(policy_path, job, Path(out), env_kwargs)
    return job.name, len(records), time.perf_counter() - started


def evaluate(jobs: list[Job], config: dict, out: Path, policy_path: Path, workers: int) -> None:
    jobs = [j for j in jobs if not _job_done(out, j)]
    total = sum(len(j.episodes) for j in jobs)
    print(f"[eval] {len(jobs)} jobs, {total} episodes, {workers} worker(s)", flush=True)
    if not jobs:
        return
    started, finished = time.perf_counter(), 0
    env_kwargs = config.get("env", {})
    # Longest jobs first so the two workers finish together; spawn keeps EGL and torch state per process.
    jobs.sort(key=lambda j: (-len(j.episodes), j.method != "DP+Guidance"))
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_job_worker, str(policy_path), job, str(out), env_kwargs) for job in jobs]
        for future in as_completed(futures):
            name, n, seconds = future.result()
            finished += n
            elapsed = time.perf_counter() - started
            eta = elapsed / finished * (total - finished) if finished else 0.0
            print(f"[eval] {finished}/{total} episodes ({name}: {n} in {seconds:.0f} s); "
                  f"elapsed {elapsed / 60:.1f} min, about {eta / 60:.1f} min left", flush=True)


def _job_done(out: Path, job: Job) -> bool:
    path = out / "episodes" / f"{job.name}.jsonl"
    return path.exists() and len(path.read_text().splitlines()) == len(job.episodes)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=CONFIG_DIR / "reproduce_default.json")
    parser.add_argument("--full", action="store_true", help="shorthand for --config configs/reproduce_full.json")
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--policy-path", type=Path, help="evaluate this checkpoint instead of training one")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    args = parser.parse_args(argv)
    config_path = CONFIG_DIR / "reproduce_full.json" if args.full else args.config
    config = json.loads(config_path.read_text())
    os.environ.setdefault("MUJOCO_GL", "egl")
    args.out.mkdir(parents=True, exist_ok=True)
    from lerobot_cape.envs.scenes import layout_split

    split = layout_split()
    print(f"[cape-reproduce] config {config_path.name}, {split} layouts: {config.get('description', '')}", flush=True)

    clock = StageClock(args.out)
    started = time.perf_counter()
    if args.policy_path:
        policy_path = args.policy_path
    else:
        stage_started = time.perf_counter()
        dataset_root, made = make_data(config, args.out)
        if made:
            clock.record("data_s", stage_started)
        stage_started = time.perf_counter()
        policy_path, trained = train(config, args.out, dataset_root)
        if trained:
            clock.record("train_s", stage_started)
    stage_started = time.perf_counter()
    evaluate(plan_jobs(config), config, args.out, policy_path, args.workers)
    figure = config.get("trajectory_figure")
    if figure:
        figure_seed, why = figure["seed"], "set in the config"
        if figure_seed == FIGURE_AUTO:
            from lerobot_cape.evaluation.report import load_records

            records = load_records(args.out, config.get("inference", {}))
            figure_seed, why = choose_figure_episode(records, figure["task"])
        print(f"[eval] trajectory figure: {figure['task']} episode {figure_seed}, {why}", flush=True)
        evaluate(figure_jobs(config, figure_seed), config, args.out, policy_path, args.workers)
    clock.record("eval_s", stage_started, accumulate=True)

    from lerobot_cape.evaluation.report import write_report

    stages = {"eval_s": clock.times["eval_s"]} if args.policy_path else dict(clock.times)
    run_info = {
        "command": " ".join(["cape-reproduce", *(argv if argv is not None else sys.argv[1:])]),
        "config": config_path.name,
        "layout_split": split,
        "settings": config,
        "policy_path": str(policy_path),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.platform()}",
        # Every stage's own time, summed over the invocations that ran it (a resumed run reuses stages).
        **stages,
        "wall_time_s": round(sum(stages.values()), 1),
        "this_invocation_s": round(time.perf_counter() - started, 1),
    }
    if figure:
        run_info["trajectory_figure"] = {"task": figure["task"], "seed": figure_seed}
    print(write_report(args.out, run_info))
    print(f"[cape-reproduce] results in {args.out.resolve()} (results.md, results.json, *.png, videos/)")


if __name__ == "__main__":
    main()
