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


def spread_episodes(count: int) -> tuple[int, ...]:
    """`count` benchmark episodes spread over the 20 layouts and 5 initial poses (all 100 at 100)."""
    if not 1 <= count <= 100:
        raise ValueError(f"episodes: expected 1..100 per cell, got {count}")
    return tuple(5 * ((i * 20) // count) + i % 5 for i in range(count))


def plan_jobs(config: dict) -> list[Job]:
    """Every evaluation job the config asks for; identical episodes for every method of a study.

    `config["inference"]` (optional) holds policy settings every job shares, e.g. the guidance space and
    strength chosen on validation layouts; a study's own settings (the swept lambda, m, delta, chi) win.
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
    figure = config.get("trajectory_figure")
    if figure:
        for method in ("CAPE", "MPD"):
            jobs.append(Job(method, figure["task"], (figure["seed"],), dict(METHODS[method]), "trajectories",
                            videos=1, record_plans=True))
    return jobs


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


def make_data(config: dict, out: Path) -> Path:
    root = out / "dataset"
    if (root / "meta" / "info.json").exists():
        print(f"[data] reusing {root}")
        return root
    data = config["data"]
    _run([sys.executable, "-m", "lerobot_cape.data.make_dataset", "--num-trajectories", str(data["num_trajectories"]),
          "--root", str(root), "--seed", str(data["seed"])], out / "make_dataset.log")
    return root


def train(config: dict, out: Path, dataset_root: Path) -> Path:
    train_dir = out / "train"
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    if checkpoint.exists():
        print(f"[train] reusing {checkpoint}")
        return checkpoint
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
    return checkpoint


def _job_worker(policy_path: str, job: Job, out: str, env_kwargs: dict) -> tuple[str, int, float]:
    from lerobot_cape.evaluation.runner import run_job

    started = time.perf_counter()
    records = run_job(policy_path, job, Path(out), env_kwargs)
    return job.name, len(records), time.perf_counter() - started


def evaluate(config: dict, out: Path, policy_path: Path, workers: int) -> None:
    jobs = [j for j in plan_jobs(config) if not _job_done(out, j)]
    total = sum(len(j.episodes) for j in jobs)
    print(f"[eval] {len(jobs)} jobs, {total} episodes, {workers} worker(s)", flush=True)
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

    stage_times = {}
    started = time.perf_counter()
    if args.policy_path:
        policy_path = args.policy_path
    else:
        dataset_root = make_data(config, args.out)
        stage_times["data_s"] = round(time.perf_counter() - started, 1)
        policy_path = train(config, args.out, dataset_root)
        stage_times["train_s"] = round(time.perf_counter() - started - stage_times["data_s"], 1)
    eval_started = time.perf_counter()
    evaluate(config, args.out, policy_path, args.workers)
    stage_times["eval_s"] = round(time.perf_counter() - eval_started, 1)

    from lerobot_cape.evaluation.report import write_report

    run_info = {
        "command": " ".join(["cape-reproduce", *(argv if argv is not None else sys.argv[1:])]),
        "config": config_path.name,
        "layout_split": split,
        "settings": config,
        "policy_path": str(policy_path),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.platform()}",
        "wall_time_s": round(time.perf_counter() - started, 1),
        **stage_times,
    }
    print(write_report(args.out, run_info))
    print(f"[cape-reproduce] results in {args.out.resolve()} (results.md, results.json, *.png, videos/)")


if __name__ == "__main__":
    main()
