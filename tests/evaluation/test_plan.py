"""The comparison runs every method on identical episodes, and the report accounts for all of them."""

import json

import pytest

from lerobot_cape.evaluation.methods import METHODS, TABLE_CELLS
from lerobot_cape.evaluation.report import summarise, table_one
from lerobot_cape.evaluation.reproduce import (
    choose_figure_episode,
    figure_jobs,
    plan_jobs,
    resolve_config,
    spread_episodes,
)


def test_a_full_cell_covers_every_benchmark_episode_once():
    assert sorted(spread_episodes(100)) == list(range(100))


def test_fewer_episodes_spread_over_layouts_and_initial_poses():
    episodes = spread_episodes(10)
    assert len(set(episodes)) == 10
    assert len({e // 5 for e in episodes}) == 10  # ten different layouts
    assert {e % 5 for e in episodes} == set(range(5))  # every initial pose


def test_episode_count_outside_the_benchmark_is_rejected():
    with pytest.raises(ValueError, match="episodes"):
        spread_episodes(101)


def test_every_method_gets_the_same_episodes_in_every_cell():
    jobs = plan_jobs({"table": {"episodes": 7}})
    assert len(jobs) == len(METHODS) * len(TABLE_CELLS)
    for cell in TABLE_CELLS:
        episode_sets = {job.episodes for job in jobs if job.task == cell.task}
        assert len(episode_sets) == 1


def test_ablations_sweep_the_requested_settings():
    config = {
        "table": {"episodes": 1, "tasks": []},
        "ablations": {
            "lambda": {"tasks": ["medium_full"], "values": [0.05, 1.0], "episodes": 2},
            "m_delta": {"task": "medium_wrist", "m": [2, 3], "delta": [2, 4], "episodes": 2},
            "chi": {"task": "medium_wrist", "values": [2, 5, 9], "episodes": 2},
        },
    }
    jobs = plan_jobs(config)
    assert {j.overrides["guidance_scale"] for j in jobs if j.study == "lambda"} == {0.05, 1.0}
    assert len([j for j in jobs if j.study == "m_delta"]) == 2 * 2 + 2  # + the "Noise" column per m
    assert sorted(j.overrides["chi"] for j in jobs if j.study == "chi") == [2, 5, 9]
    assert len({j.name for j in jobs}) == len(jobs)  # no two jobs write the same file


def _record(method, outcome, refinement_s=(0.01,)):
    return {"study": "table", "method": method, "task": "easy_full", "seed": 0, "overrides": {},
            "outcome": outcome, "steps": 10, "hand_collision": outcome == "collision", "min_clearance": 0.1,
            "first_plan_s": [0.05], "refinement_s": list(refinement_s)}


def test_rates_sum_to_one_and_frequency_is_inverse_mean_refinement_time():
    records = [_record("CAPE", "success"), _record("CAPE", "collision", (0.03,)), _record("CAPE", "not_completed")]
    s = summarise(records)
    assert s["SR"] + s["CR"] + s["NCR"] == pytest.approx(1.0)
    assert s["SR"] == pytest.approx(1 / 3)
    assert s["refinement_hz"] == pytest.approx(1 / 0.016666666)
    assert s["hand_collision_share"] == 1.0
    assert table_one(records)["CAPE"]["cells"]["easy_full"]["episodes"] == 3


def test_shared_inference_settings_reach_every_job_and_a_sweep_keeps_its_own_value():
    config = {
        "table": {"episodes": 1, "tasks": ["medium_full"]},
        "ablations": {"lambda": {"tasks": ["medium_full"], "values": [0.5], "episodes": 1}},
        "inference": {"guidance_space": "metric", "guidance_scale": 0.05},
    }
    jobs = plan_jobs(config)
    assert all(j.settings["guidance_space"] == "metric" for j in jobs)
    # A row naming its own strength keeps it (DP+Guidance's 0.2, its sweep's); every other row takes the run's.
    assert {j.settings["guidance_scale"] for j in jobs if j.study == "table" and j.method != "DP+Guidance"} == {0.05}
    assert {j.settings["guidance_scale"] for j in jobs if j.method == "DP+Guidance"} == {0.2}
    assert {j.settings["guidance_scale"] for j in jobs if j.study == "lambda"} == {0.5}
    plain = {j.name for j in plan_jobs({k: v for k, v in config.items() if k != "inference"})}
    assert not plain & {j.name for j in jobs}  # other shared settings never reuse these results


def _outcomes(task, **by_method):
    return [{"study": "table", "method": method, "task": task, "seed": seed, "outcome": outcome}
            for method, outcomes in by_method.items() for seed, outcome in outcomes.items()]


def test_the_auto_figure_episode_is_the_first_where_cape_succeeds_and_mpd_collides():
    records = _outcomes("hard_full", CAPE={0: "collision", 5: "success", 9: "success"},
                        MPD={0: "collision", 5: "success", 9: "collision"})
    records += _outcomes("easy_full", CAPE={1: "success"}, MPD={1: "collision"})  # another cell: ignored
    assert choose_figure_episode(records, "hard_full")[0] == 9
    no_contrast = _outcomes("hard_full", CAPE={0: "collision", 5: "success"}, MPD={0: "collision", 5: "success"})
    assert choose_figure_episode(no_contrast, "hard_full")[0] == 5
    assert choose_figure_episode(_outcomes("hard_full", CAPE={3: "collision"}), "hard_full")[0] == 3
    with pytest.raises(ValueError, match="trajectory_figure"):
        choose_figure_episode(records, "medium_wrist")


def test_an_auto_figure_waits_for_the_table_and_then_records_both_methods_plans():
    config = {"table": {"episodes": 2, "tasks": ["hard_full"]}, "inference": {"guidance_scale": 0.05},
              "trajectory_figure": {"task": "hard_full", "seed": "auto"}}
    assert not [j for j in plan_jobs(config) if j.study == "trajectories"]
    jobs = figure_jobs(config, 9)
    assert {j.method for j in jobs} == {"CAPE", "MPD"}
    assert all(j.episodes == (9,) and j.record_plans and j.settings["guidance_scale"] == 0.05 for j in jobs)


def test_extended_rows_use_the_limited_regime_geometry_on_wrist_cells_and_the_paper_row_never_does():
    config = {"table": {"episodes": 2, "tasks": ["medium_full", "medium_wrist"]}}
    settings = {(j.method, j.task): j.settings for j in plan_jobs(config)}
    for method in ("CAPE", "MPD+Refine"):
        assert settings[(method, "medium_full")]["collision_geometry"] == "hand_wrist"
        assert settings[(method, "medium_wrist")]["collision_geometry"] == "hand_wrist_sphere"
        assert settings[(method, "medium_wrist")]["safety_margin"] == 0.06
        # The arm's links guide the full regime only (the wrist regime's settings leave them out).
        assert settings[(method, "medium_full")]["arm_links"] is True
        assert "arm_links" not in settings[(method, "medium_wrist")]
        assert "arm_margin" not in settings[(method, "medium_wrist")]
    for task in ("medium_full", "medium_wrist"):
        assert settings[("CAPE (paper)", task)] == METHODS["CAPE (paper)"]


def test_every_job_of_the_full_run_has_a_distinct_name_short_enough_for_a_file():
    jobs = plan_jobs(json.loads(resolve_config("reproduce_full").read_text()))
    names = [job.name for job in jobs]
    assert len(set(names)) == len({(j.study, j.method, j.task, tuple(sorted(j.settings.items())), j.tag,
                                     tuple(sorted(j.latency.items()))) for j in jobs})
    assert max(len(name) for name in names) <= 200  # + ".jsonl" or a video's suffix stays under 255 bytes
    long = next(job for job in jobs if len(job.name) == 200)
    assert long.name.startswith(f"{long.study}-{long.method}-{long.task}-")  # still readable
