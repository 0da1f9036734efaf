"""Every Table I row runs exactly the settings it names: nothing but the weights and the normalisation
comes from the checkpoint, even one trained with the main job's flags (the CAPE row's settings)."""

import dataclasses
import json

import pytest
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.factory import make_env_config

from lerobot_cape.evaluation.calibrate_latency import dp_checkpoint_of
from lerobot_cape.evaluation.methods import (
    METHODS,
    MOVING_OBSTACLE_INFERENCE,
    MOVING_TASKS,
    PAPER_INFERENCE,
    REALTIME_CELLS,
    TABLE_CELLS,
    effective_settings,
    inference_defaults,
    method_settings,
)
from lerobot_cape.evaluation.reproduce import (
    StageClock,
    checkpoint_inference,
    job_dp_chunk,
    plan_jobs,
    prepare_checkpoints,
    resolve_config,
)
from lerobot_cape.evaluation.runner import ENV_TYPE, load_policy, run_job
from lerobot_cape.policy.configuration_cape import CapeConfig

CAPE_ROWS = [m for m, s in METHODS.items() if s["planner"] in ("cape", "mpd", "mpd_refine")]


@pytest.fixture(scope="module")
def main_job_config():
    return json.loads(resolve_config("reproduce_default").read_text())


@pytest.fixture(scope="module")
def main_job_checkpoint(tiny_cape_checkpoint, main_job_config, tmp_path_factory):
    """The tiny checkpoint saved with the inference flags the main job trains its checkpoint with."""
    directory = tmp_path_factory.mktemp("main_job_checkpoint")
    for path in tiny_cape_checkpoint.iterdir():
        (directory / path.name).write_bytes(path.read_bytes())
    config = PreTrainedConfig.from_pretrained(tiny_cape_checkpoint)
    config = dataclasses.replace(config, **checkpoint_inference(main_job_config))
    config._save_pretrained(directory)
    saved = json.loads((directory / "config.json").read_text())
    assert saved["arm_links"] is True and saved["plan_candidates"] == 4  # the leak this file guards against
    # It plans a static scene as the table's CAPE does: nothing the row sets on the moving scenes alone.
    assert saved["guidance_points_per_segment"] == 1 and saved["moving_margin"] == 0
    return directory


def _effective(checkpoint, job) -> dict:
    policy, _, _ = load_policy(checkpoint, make_env_config(ENV_TYPE, task=job.task), job.settings)
    return effective_settings(policy.config)


def test_every_row_runs_the_paper_defaults_plus_its_own_settings_on_every_cell(main_job_checkpoint,
                                                                                main_job_config):
    jobs = [j for j in plan_jobs(main_job_config) if j.study == "table" and j.method in CAPE_ROWS]
    assert {(j.method, j.task) for j in jobs} == {(m, c.task) for m in CAPE_ROWS for c in TABLE_CELLS}
    for job in jobs:
        expected = {**inference_defaults(CapeConfig), **job.settings}
        expected = {k: list(v) if isinstance(v, tuple) else v for k, v in expected.items()}
        assert _effective(main_job_checkpoint, job) == expected, (job.method, job.task)


def test_cape_paper_is_the_papers_inference_on_every_cell(main_job_checkpoint, main_job_config):
    shared = main_job_config["inference"]
    paper = {k: list(v) if isinstance(v, tuple) else v for k, v in inference_defaults(CapeConfig).items()}
    for job in plan_jobs(main_job_config):
        if job.study == "table" and job.method == "CAPE (paper)":
            effective = _effective(main_job_checkpoint, job)
            assert effective == {**paper, **shared, **PAPER_INFERENCE, "planner": "cape"}
            assert effective["arm_links"] is False and effective["collision_geometry"] == "sphere"
            assert effective["plan_candidates"] == 1 and effective["prior_check"] is False


def test_wrist_rows_plan_without_the_arm_links_and_full_rows_with_them(main_job_checkpoint, main_job_config):
    for job in plan_jobs(main_job_config):
        if job.study != "table" or job.method not in CAPE_ROWS:
            continue
        effective = _effective(main_job_checkpoint, job)
        extended = job.method != "CAPE (paper)"
        assert effective["arm_links"] is (extended and not job.task.endswith("_wrist")), (job.method, job.task)
        # A camera's cloud has no rows that stay the same point: the wrist rows read no motion from it.
        full = extended and not job.task.endswith("_wrist")
        assert effective["obstacle_motion"] == (MOVING_OBSTACLE_INFERENCE["obstacle_motion"] if full else "none")
        if extended:  # the extended rows keep their own K on every cell, the wrist ones included
            swept = {"MPD": 64, "MPD+Refine": 16}  # their validation sweeps' best K (docs/sweeps.md)
            assert effective["plan_candidates"] == swept.get(job.method, 4), (job.method, job.task)
        if extended and job.task.endswith("_wrist"):
            assert effective["collision_geometry"] == "hand_wrist_sphere", (job.method, job.task)


def test_every_inference_field_is_a_row_setting_or_the_checkpoints():
    inference = set(inference_defaults(CapeConfig))
    assert {"planner", "arm_links", "collision_geometry", "plan_candidates", "prior_check", "delta", "m",
            "guidance_scale", "chi"} <= inference
    assert not inference & {"horizon", "num_diffusion_steps", "unet_base_dim", "history_length"}


def test_the_episode_record_holds_the_settings_that_ran(main_job_checkpoint, tmp_path):
    job = next(j for j in plan_jobs({"table": {"episodes": 1}, "inference": {"guidance_scale": 0.05}})
               if j.method == "CAPE (paper)" and j.task == "medium_wrist")
    run_job(main_job_checkpoint, job, tmp_path, {"max_episode_steps": 2, "point_cloud_size": 128},
            show_progress=False)
    (line,) = (tmp_path / "episodes" / f"{job.name}.jsonl").read_text().splitlines()
    effective = json.loads(line)["effective"]
    assert effective["arm_links"] is False and effective["plan_candidates"] == 1
    assert effective["guidance_scale"] == 0.05 and effective["collision_geometry"] == "sphere"


def test_a_record_without_the_settings_that_ran_is_run_again(main_job_checkpoint, tmp_path):
    job = next(j for j in plan_jobs({"table": {"episodes": 1}}) if j.method == "CAPE" and j.task == "easy_full")
    env = {"max_episode_steps": 2, "point_cloud_size": 128}
    (record,) = run_job(main_job_checkpoint, job, tmp_path, env, show_progress=False)
    path = tmp_path / "episodes" / f"{job.name}.jsonl"
    old = json.loads(path.read_text())
    del old["effective"]  # a record written before the settings were recorded, possibly with leaked ones
    path.write_text(json.dumps(old) + "\n")
    (rerun,) = run_job(main_job_checkpoint, job, tmp_path, env, show_progress=False)
    assert json.loads(path.read_text())["effective"] == rerun.effective == record.effective


def test_a_rows_own_replan_period_holds_in_both_regimes_and_only_capes_moving_schedule_is_full_regime_only():
    for cell in TABLE_CELLS:
        assert method_settings("OMPL (observed cloud)", cell.task)["m"] == 8, cell.task  # its sweep's rule
        cape = method_settings("CAPE", cell.task)
        assert (cape["m"], cape["delta"]) == (2, 2), cell.task
        wrist = cell.task.endswith("_wrist")
        assert ("moving_m" in cape) is not wrist and ("arm_links" in cape) is not wrist, cell.task
        assert "moving_escalation" not in cape, cell.task  # a no-op where nothing moves: names kept


def test_cape_keeps_its_plans_without_the_ladder_and_a_wider_berth_while_points_move_on_the_moving_scenes_only():
    for task in MOVING_TASKS:
        cape = method_settings("CAPE", task)
        assert cape["moving_escalation"] is False and cape["moving_margin"] == 0.04, task
        assert cape["guidance_points_per_segment"] == 2, task  # the segments costed where points move
        assert (cape["moving_m"], cape["moving_delta"]) == (1, 4), task
        # The motion: read from the full cloud's tracked rows, or as the wrist camera's frames show it.
        assert cape["obstacle_motion"] == ("observed" if task.endswith("_wrist") else "point_identity"), task
        for method in METHODS:
            if method != "CAPE":
                settings = method_settings(method, task)
                assert not {"moving_escalation", "moving_margin", "guidance_points_per_segment"} & set(settings), \
                    (method, task)
                assert settings.get("obstacle_motion") != "observed", (method, task)
    for cell in TABLE_CELLS:  # a no-op where nothing moves: Table I's names kept
        assert not ({"moving_margin", "moving_escalation", "guidance_points_per_segment"}
                    & set(method_settings("CAPE", cell.task))), cell.task
        assert method_settings("CAPE", cell.task).get("obstacle_motion") != "observed", cell.task


def test_under_the_wrist_camera_cape_and_mpd_refine_drop_the_ladder_only_in_jobs_that_charge_latency(
        main_job_config):
    full = json.loads(resolve_config("reproduce_full").read_text())
    jobs = plan_jobs(full)
    for job in jobs:
        expected = job.method in ("CAPE", "MPD+Refine") and bool(job.latency) and job.task.endswith("_wrist")
        assert (job.settings.get("rtc_escalation", True) is False) is expected, job.name
    # Every job that charges no latency keeps the name it had before the switch: it is not in the settings.
    assert not any("rtc_escalation" in j.name for j in jobs if not j.latency)
    assert {j.task for j in jobs if j.settings.get("rtc_escalation") is False} == {
        c.task for c in REALTIME_CELLS if c.task.endswith("_wrist")}
    # The checkpoint carries the full regime's row, which keeps the ladder.
    assert "rtc_escalation" not in checkpoint_inference(main_job_config)


def test_under_the_wrist_camera_cape_makes_one_first_plan_and_mpd_refine_searches_4_only_in_jobs_that_charge_latency(
        main_job_config):
    jobs = plan_jobs(json.loads(resolve_config("reproduce_full").read_text()))
    for job in jobs:
        under = bool(job.latency) and job.task.endswith("_wrist")
        expected = {"CAPE": 1, "MPD+Refine": 4}.get(job.method) if under else None
        assert job.settings.get("rtc_plan_candidates") == expected, job.name
        # their own K everywhere else: the paused simulation's plans and the full regime's chunks
        if job.method in ("CAPE", "MPD+Refine"):
            assert job.settings["plan_candidates"] == {"CAPE": 4, "MPD+Refine": 16}[job.method], job.name
    assert not any("rtc_plan_candidates" in j.name for j in jobs if not j.latency)
    assert "rtc_plan_candidates" not in checkpoint_inference(main_job_config)


def test_each_dp_row_runs_its_sweeps_chunk_and_strength_on_its_own_training(main_job_config, tiny_dp_row_checkpoints,
                                                                             tiny_dp_checkpoint, tmp_path):
    # docs/sweeps.md, the DP sweep: DP (16, 8); DP+Guidance (32, 16) at strength 0.2, above the run's shared 0.05.
    jobs = {j.method: j for j in plan_jobs(main_job_config) if j.study == "table" and j.task == "concept_full"}
    assert job_dp_chunk(jobs["DP"]) == (16, 8) and job_dp_chunk(jobs["DP+Guidance"]) == (32, 16)
    assert main_job_config["inference"]["guidance_scale"] == 0.05
    assert jobs["DP+Guidance"].settings["guidance_scale"] == 0.2
    for method in ("DP", "DP+Guidance"):
        effective = _effective(tiny_dp_row_checkpoints[method], jobs[method])
        assert (effective["horizon"], effective["n_action_steps"]) == job_dp_chunk(jobs[method])
        assert effective["guidance_scale"] == (0.2 if method == "DP+Guidance" else 0.0)
    # Each row takes the given checkpoint of its own chunk; a third of neither chunk runs neither row.
    given = [tiny_dp_row_checkpoints["DP+Guidance"], tiny_dp_row_checkpoints["DP"], tiny_dp_checkpoint]
    _, dp_paths, kept = prepare_checkpoints(main_job_config, tmp_path, list(jobs.values()), StageClock(tmp_path),
                                            tmp_path, given)
    assert {job.method for job in kept} == set(jobs)
    for method in ("DP", "DP+Guidance"):
        assert dp_paths[job_dp_chunk(jobs[method])] == tiny_dp_row_checkpoints[method]
    # With the CAPE checkpoint alone, the DP rows are left out (not trained beside a given checkpoint).
    _, _, kept = prepare_checkpoints(main_job_config, tmp_path, list(jobs.values()), StageClock(tmp_path), tmp_path)
    assert not {"DP", "DP+Guidance"} & {job.method for job in kept}
    assert not (tmp_path / "train_dp_h16_a8").exists()
    with pytest.raises(SystemExit, match=r"--dp-policy-path: expected one checkpoint per \(horizon, n_action_steps\)"):
        prepare_checkpoints(main_job_config, tmp_path, [], StageClock(tmp_path), tmp_path,
                            [tiny_dp_checkpoint, _copy(tiny_dp_checkpoint, tmp_path / "copy")])
    # A checkpoint of another chunk is refused by name, not run at a horizon it was not trained for.
    with pytest.raises(ValueError, match=r"policy_path: expected a Diffusion Policy checkpoint trained with "
                                         r"\{'horizon': 32, 'n_action_steps': 16\} .*got one with \{'horizon': 16, "
                                         r"'n_action_steps': 4\}"):
        _effective(tiny_dp_checkpoint, jobs["DP+Guidance"])
    with pytest.raises(ValueError, match=r"dp_policy_path: expected a checkpoint with \(horizon, n_action_steps\) "
                                         r"\(32, 16\) for 'DP\+Guidance'"):
        dp_checkpoint_of("DP+Guidance", [tiny_dp_row_checkpoints["DP"], tiny_dp_checkpoint])
    assert dp_checkpoint_of("DP+Guidance", given) == tiny_dp_row_checkpoints["DP+Guidance"]


def _copy(source, target):
    target.mkdir()
    for path in source.iterdir():
        (target / path.name).write_bytes(path.read_bytes())
    return target
