"""An interrupted evaluation job resumes from its episode file without losing or duplicating a record."""

import json

from lerobot_cape.evaluation.methods import Job
from lerobot_cape.evaluation.runner import run_job

ENV = {"max_episode_steps": 3, "point_cloud_size": 256}
TIMINGS = ("wall_s", "first_plan_s", "refinement_s")  # wall times: the only fields a rerun may change


def _without_timings(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in TIMINGS}


def test_an_interrupted_job_keeps_its_complete_lines_drops_the_cut_one_and_runs_the_rest(
        tiny_cape_checkpoint, tmp_path):
    job = Job("CAPE", "concept_full", (0, 1, 2), {"planner": "cape"})
    uninterrupted = run_job(tiny_cape_checkpoint, job, tmp_path / "fresh", ENV, show_progress=False)
    lines = (tmp_path / "fresh" / "episodes" / f"{job.name}.jsonl").read_text().splitlines()
    assert [json.loads(line)["seed"] for line in lines] == [0, 1, 2]

    # Killed while writing seed 1's line: seed 0's line is whole, seed 1's cut short, seed 2 never ran.
    interrupted = tmp_path / "interrupted" / "episodes" / f"{job.name}.jsonl"
    interrupted.parent.mkdir(parents=True)
    interrupted.write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])
    announced = []
    resumed = run_job(tiny_cape_checkpoint, job, tmp_path / "interrupted", ENV, show_progress=False,
                      on_episode=lambda record: announced.append(record.seed))

    after = interrupted.read_text().splitlines()
    assert [json.loads(line)["seed"] for line in after] == [0, 1, 2] == [r.seed for r in resumed]
    assert announced == [0, 1, 2]  # each episode reported once, the resumed one first
    assert after[0] == lines[0]  # the finished episode was kept as written, not run again
    # The cut and the missing episode ran again, identically.
    for line, fresh in zip(after[1:], lines[1:], strict=True):
        assert _without_timings(json.loads(line)) == _without_timings(json.loads(fresh))
    assert all(r.outcome in ("success", "collision", "not_completed") and r.steps >= 1 for r in uninterrupted)
