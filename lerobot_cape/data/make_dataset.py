"""`cape-make-dataset`: obstacle-free RRT demonstrations as a LeRobotDataset, in one command.

    cape-make-dataset --num-trajectories 1000 --root data/cape_rrt --seed 0

Plans in worker processes (`--workers`, default: all cores), writes episodes in index order in the
main process, so the files are identical for a seed whatever the number of workers. Writes
`<root>/trajectories.png` (a sample of TCP paths in 3-D) next to the dataset. See
`lerobot_cape.data.demonstrations` for how one demonstration is made and
`lerobot_cape.data.conversion` for the dataset layout.

Options: `--planner RRT|RRTConnect` (default RRT, the paper's), `--no-simplify` (keep RRT's raw
paths with their random detours; by default they are shortcut, see `lerobot_cape.robot.planning`),
`--workers`, `--repo-id`, `--no-plot`, `--push-to-hub <owner>/<name>` (off by default: uploads the
finished dataset under that repo id with LeRobot's `push_to_hub`; checked before any planning, so it
fails at once under `HF_HUB_OFFLINE=1` or without a token instead of after the work).

API: ``make_dataset(num_trajectories, root, seed=0, workers=None, planner="RRT", simplify=True,
repo_id=..., show_progress=True, plot=True, push_to_hub=None) -> LeRobotDataset``;
``check_hub_push(repo_id)``; ``plot_trajectories(poses_list, path)``; ``main(argv=None)``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from lerobot_cape.data.conversion import DEFAULT_REPO_ID, write_dataset
from lerobot_cape.data.demonstrations import (
    Demonstration,
    DemonstrationGenerator,
    generate_in_worker,
    start_worker,
)
from lerobot_cape.robot.workspace import MAX_TCP_HEIGHT, TASK_X_RANGE, TASK_Y_RANGE

PLOT_NAME = "trajectories.png"
PLOTTED_TRAJECTORIES = 40


def check_hub_push(repo_id: str) -> None:
    """Refuses a push that cannot succeed, before any work: a bad repo id, offline mode, no token."""
    from huggingface_hub import constants, get_token
    from huggingface_hub.errors import HFValidationError
    from huggingface_hub.utils import validate_repo_id

    try:
        validate_repo_id(repo_id)
    except HFValidationError as error:
        raise ValueError(
            f"push_to_hub: expected a Hub repo id '<owner>/<name>', got {repo_id!r} ({error})"
        ) from None
    if repo_id.count("/") != 1:
        raise ValueError(f"push_to_hub: expected a Hub repo id '<owner>/<name>', got {repo_id!r}")
    if constants.HF_HUB_OFFLINE:
        raise ValueError(
            "push_to_hub: expected access to the Hub, got HF_HUB_OFFLINE=1; unset it to push, or "
            "push the finished folder later with LeRobotDataset(repo_id, root=...).push_to_hub()"
        )
    if get_token() is None:
        raise ValueError(
            "push_to_hub: expected a Hugging Face token (`huggingface-cli login` or HF_TOKEN), got none"
        )


def _demonstrations(
    num_trajectories: int, seed: int, workers: int, planner: str, simplify: bool
) -> Iterator[Demonstration]:
    jobs = [(seed, index) for index in range(num_trajectories)]
    if workers <= 1:
        generator = DemonstrationGenerator(planner, simplify)
        yield from (generator.generate(*job) for job in jobs)
        return
    # A fork server started from a fresh interpreter: forking this (multi-threaded, LeRobot-laden)
    # process could deadlock, and spawning would re-import LeRobot in every worker.
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["lerobot_cape.data.demonstrations"])
    with context.Pool(workers, initializer=start_worker, initargs=(planner, simplify)) as pool:
        yield from pool.imap(generate_in_worker, jobs, chunksize=4)


def plot_trajectories(poses_list: list[np.ndarray], path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure = plt.figure(figsize=(7, 6))
    axes = figure.add_subplot(projection="3d")
    for poses in poses_list:
        axes.plot(*poses[:, :3].T, lw=1, alpha=0.7)
        axes.scatter(*poses[0, :3], color="tab:green", s=12)
        axes.scatter(*poses[-1, :3], color="tab:red", marker="*", s=30)
    x, y = np.meshgrid(TASK_X_RANGE, TASK_Y_RANGE)
    axes.plot_surface(x, y, np.zeros_like(x), color="tan", alpha=0.3)
    axes.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]", zlim=(0, MAX_TCP_HEIGHT + 0.05))
    axes.set_title(f"{len(poses_list)} demonstrations (green: start, red: goal)")
    figure.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(figure)


def make_dataset(
    num_trajectories: int,
    root: str | Path,
    seed: int = 0,
    workers: int | None = None,
    planner: str = "RRT",
    simplify: bool = True,
    repo_id: str = DEFAULT_REPO_ID,
    show_progress: bool = True,
    plot: bool = True,
    push_to_hub: str | None = None,
):
    """Plans and writes the dataset; `push_to_hub` (a repo id, replacing `repo_id`) uploads it after."""
    if num_trajectories < 1:
        raise ValueError(f"num_trajectories: expected a positive integer, got {num_trajectories}")
    if push_to_hub is not None:
        check_hub_push(push_to_hub)
        repo_id = push_to_hub
    root = Path(root)
    if root.exists():
        raise ValueError(f"root: expected a path that does not exist yet, got existing {root}")
    workers = workers or os.cpu_count() or 1
    plotted: list[np.ndarray] = []

    def episodes() -> Iterator[np.ndarray]:
        for demonstration in _demonstrations(num_trajectories, seed, workers, planner, simplify):
            if len(plotted) < PLOTTED_TRAJECTORIES:
                plotted.append(demonstration.poses)
            yield demonstration.poses

    dataset = write_dataset(
        episodes(), root, repo_id=repo_id, show_progress=show_progress, total=num_trajectories
    )
    if plot:
        plot_trajectories(plotted, root / PLOT_NAME)
    if push_to_hub is not None:
        dataset.push_to_hub()
    return dataset


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num-trajectories", type=int, default=1000)
    parser.add_argument("--root", type=Path, required=True, help="output folder (must not exist)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=None, help="planning processes (default: all cores)")
    parser.add_argument("--planner", choices=["RRT", "RRTConnect"], default="RRT")
    parser.add_argument(
        "--no-simplify",
        action="store_true",
        help="keep RRT's raw paths (random detours) instead of shortcutting them",
    )
    parser.add_argument("--repo-id", default=DEFAULT_REPO_ID)
    parser.add_argument("--no-plot", action="store_true")
    parser.add_argument(
        "--push-to-hub",
        metavar="REPO_ID",
        default=None,
        help="upload the finished dataset to this Hub repo (<owner>/<name>; used as its repo id)",
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    dataset = make_dataset(
        args.num_trajectories,
        args.root,
        seed=args.seed,
        workers=args.workers,
        planner=args.planner,
        simplify=not args.no_simplify,
        repo_id=args.repo_id,
        plot=not args.no_plot,
        push_to_hub=args.push_to_hub,
    )
    print(
        f"{dataset.meta.total_episodes} episodes, {dataset.meta.total_frames} frames in {args.root} "
        f"({time.perf_counter() - start:.1f} s)"
    )


if __name__ == "__main__":
    main()
