"""The methods and the table cells of the paper's simulated comparison (Table I).

Every method is the same `cape` checkpoint with a different `planner` (and, for ablations, other
inference-time settings): the comparison isolates the sampling procedure, as in the paper. The two
OMPL rows are classical anchors beside them (`classical.py`), run through the same env and episodes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig

from lerobot_cape.dp_guidance.configuration_cape_dp_guidance import CapeDPGuidanceConfig
from lerobot_cape.policy.configuration_cape import CapeConfig

# What a row takes from its checkpoint: the network, its diffusion schedule, its normalisation and how it
# was trained. Every other field a policy type declares is an inference setting, which a row sets
# itself (the paper's default unless the row names it), so a checkpoint trained with the CAPE row's
# settings does not carry them into the rows that leave them out.
CHECKPOINT_FIELDS: dict[type, frozenset[str]] = {
    CapeConfig: frozenset({
        "horizon", "pose_dim", "history_length", "max_demonstration_length", "starts_per_sample",
        "num_diffusion_steps", "beta_start", "beta_end", "max_beta",
        "unet_base_dim", "unet_dim_mults", "unet_kernel_size", "context_dim", "attention_heads", "time_embed_dim",
        "optimizer_lr", "optimizer_betas", "optimizer_eps", "optimizer_weight_decay", "optimizer_grad_clip_norm",
        "scheduler_warmup_steps", "normalization_mapping",
    }),
    # LeRobot's DiffusionConfig fields all come from the checkpoint; the guidance fields added on top do not.
    CapeDPGuidanceConfig: frozenset(),
}
# Checkpoint fields a record still spells out, because a sweep compares checkpoints that differ in them:
# Diffusion Policy's chunk, each (horizon, n_action_steps) a training of its own (the DP sweeps of issue 24).
RECORDED_CHECKPOINT_FIELDS: dict[type, tuple[str, ...]] = {
    CapeDPGuidanceConfig: ("horizon", "n_obs_steps", "n_action_steps"),
}

# The paper's inference (its single end-effector sphere, one plan from noise, no prior-quality check).
# Every inference field a row leaves out is the paper's default anyway (`runner.load_policy`); these are
# spelled out so that the row reads as what it is.
PAPER_INFERENCE: dict = {"collision_geometry": "sphere", "safety_margin": 0.06, "plan_candidates": 1,
                         "prior_check": False}
# Beyond the paper, for every planner where it applies: the spheres of the hand and link 7 (which already
# enclose the hand, so the margin only absorbs tracking error and the cloud's sampling), best of 4 plans
# from noise, the prior-quality check with its escalation ladder (CapeConfig's defaults), and the arm's
# links 2-6 (full-body guidance), whose collisions no end-effector geometry sees. Each was chosen on
# validation layouts: docs/beyond_the_paper.md has the tables.
EXTENDED_INFERENCE: dict = {"collision_geometry": "hand_wrist", "safety_margin": 0.03, "plan_candidates": 4,
                            "prior_check": True, "arm_links": True, "arm_margin": 0.015}
# Under a wrist camera the cloud shows only what was seen so far, and the tight hand spheres let plans fly
# low over obstacles seen late: the paper's sphere at the TCP with its margin joins them there. In the full
# regime it would close Env1's hand-sized gaps, so it applies to the limited regime only.
LIMITED_REGIME_INFERENCE: dict = {"collision_geometry": "hand_wrist_sphere", "safety_margin": 0.06}
# Beyond the paper, for every guided row (not CAPE (paper)): time-indexed guidance on moving obstacles
# (`policy.motion`), each cloud row's velocity read from the previous cloud's same row, each waypoint checked
# against where the points will be then. A no-op where nothing moves (Env1-4 plan exactly as without it).
# Chosen on validation layouts: docs/beyond_the_paper.md, "Moving obstacles".
MOVING_OBSTACLE_INFERENCE: dict = {"obstacle_motion": "point_identity", "motion_horizon_s": 1.0}
# The links stay out of the limited regime's cost: the wrist camera rarely sees where they pass, and on
# validation they changed no outcome there, at a cost in time. So does the obstacles' motion: a camera's
# cloud has no rows that stay the same point (the voxel window's), so point identity would read noise.
FULL_REGIME_ONLY: tuple[str, ...] = ("arm_links", "arm_margin", *MOVING_OBSTACLE_INFERENCE)
# CAPE's own schedule in the full regime, following the cloud: the paper's m 2, delta 2 while it is still, a
# refinement every waypoint (m 1) with four denoising steps (delta 4) while points move, which moving obstacles
# need (validation: crossing and late 0.81 -> 0.94 mean SR with time-indexed guidance, m 1, delta 4 against
# 2, 2 throughout). Against m 1, delta 4 throughout (`validate_moving_schedule`, the full run's training, 80
# validation episodes) it ended 78 of 80 episodes the same (late swapped one success for one collision) in 34 %
# less planning time per episode and a shorter median time to goal on the static scenes (Env4 2.85 against
# 3.60 s). Under the wrist camera m 1, delta 4 bought nothing (Env3 wrist 45 -> 43 of 50) and most of its
# refinements escalated (median 202 ms against 12 ms, `cape-benchmark-policy`), so the limited regime keeps the
# paper's throughout (docs/beyond_the_paper.md, "Moving obstacles").
CAPE_SCHEDULE: dict = {"m": 2, "delta": 2, "moving_m": 1, "moving_delta": 4}
# While points move CAPE keeps each refinement as denoised: the check's escalation ladder, whose climb takes
# several refinements' time (0.29-0.67 s against 0.085 s), stays off. Under real-time chunking one such call
# raises the latency tracker's delay, the committed prefix of every later call, for the rest of the episode.
# Validation (the full run's training, at its own modelled latency / with none): crossing 37 -> 42 / 46 -> 50 of
# 60 (paired at its latency: 7 episodes only without the ladder succeeded, 2 only with it), late 74 -> 82 /
# 92 -> 90 of 100 (docs/beyond_the_paper.md, "Moving obstacles"). A no-op where nothing moves, so it is set
# on the moving scenes only and the static scenes' jobs keep their names (`MOVING_SCENES_ONLY`).
CAPE_MOVING_LADDER: dict = {"moving_escalation": False}
# And it keeps 0.04 m more clearance to the points that move than to the still ones: the 5 collisions of 30
# crossing validation episodes without latency were all the hand's or fingers' with a moving obstacle (an arm
# slowed by its limits meets a waypoint later than the extrapolation assumes, and an obstacle that turns back
# is not predicted at all). Validation (the full run's training, at its own modelled
# latency / with none, paired): crossing (60 episodes) 43 -> 49 / 50 -> 51, late (100) 82 -> 92 / 90 -> 95 (13
# episodes only with it succeeded, 3 only without); 0.02 m gave 47 / 51 and 91 / 94, 0.06 m stalled on crossing
# (39 of 60 with no latency, 14 not completed). The other guided rows, given 0.04 m on the same episodes, lost
# (MPD+Refine, late at its latency 19 -> 14 of 100) or moved within chance or not at all (DP+Guidance, MPD):
# theirs stay 0.
CAPE_MOVING_MARGIN: dict = {"moving_margin": 0.04}
# And on the moving scenes its cost samples each segment at 2 poses, not only the waypoints
# (`guidance_points_per_segment`, as MPD's guide interpolates trajectories for collision): the guidance throws a
# waypoint an obstacle moved onto far away, and the arm takes the straight line to it. Validation (the full run's
# training, 100 episodes per cell, paired, episodes only with it / only without), at its own modelled latency /
# with none: crossing (Full) 82 -> 88 (12 / 6) / 77 -> 79 (9 / 7), late (Full) 91 -> 94 (5 / 2) / 96 -> 98
# (2 / 0), crossing (Limited) 69 -> 67 (4 / 6) / 72 -> 77 (6 / 1), late (Limited) 75 -> 80 (9 / 4) / 82 -> 86
# (7 / 3): over the eight cells 54 episodes gained, 29 lost (one-sided sign test p = 0.004), no cell beyond chance
# alone. Mean latency +1-2 ms. The static scenes keep the paper's waypoints alone (Env3 (Full) 100 -> 100 with
# it): Table I's cells and names are unchanged. MPD+Refine and MPD, given it on the same episodes at their own
# latency, moved within chance (MPD+Refine crossing (Full) 24 -> 26, late (Full) 19 -> 17; MPD crossing (Full)
# 37 -> 35): theirs stay without (docs/beyond_the_paper.md, "The full regime's moving-scene collisions").
CAPE_MOVING_SEGMENTS: dict = {"guidance_points_per_segment": 2}
MOVING_SCENES_ONLY: tuple[str, ...] = (*CAPE_MOVING_LADDER, *CAPE_MOVING_MARGIN, *CAPE_MOVING_SEGMENTS)
# Under real-time chunking and a wrist camera's cloud CAPE keeps every plan as denoised, without the ladder: there
# newly seen points make the check fire often (at its own modelled latency a re-plan slower than 0.15 s came in
# 17-53 % of the episodes), one climb sets the latency tracker's delay, the committed prefix, for the rest of the
# episode, and a first plan that climbs holds the arm still twice as long (0.52 s against 0.26 s). Validation at
# its own modelled latency (the full run's training, 100 episodes per cell, paired): Env3 wrist 83 -> 86,
# crossing wrist 37 -> 42, late wrist 35 -> 57 (33 episodes only without it succeeded, 3 only with it); keeping
# the ladder at the first plan gave 86, 42, 51. With the full cloud (re-plans only) it changed nothing on Env3,
# Env4 and crossing (30 episodes) and cost late 82 -> 79 (3 and 0), so the full regime keeps the ladder
# (docs/beyond_the_paper.md, "No escalation under real-time chunking"). It acts only in `predict_action_chunk`,
# so the jobs without latency leave it out and keep their names (`LATENCY_ONLY`).
# MPD+Refine has the same check and ladder after each plan from noise; given the same switch on the same validation
# episodes (at its own modelled latency, paired) it went Env3 wrist 50 -> 54 (4 only with it, none only without),
# crossing wrist 9 -> 9 (1 / 1), late wrist 12 -> 12 (no episode changed), so its row takes it too.
RTC_WITHOUT_LADDER: dict = {"rtc_escalation": False}
# And under the wrist camera it makes its first plan alone, not best of 4: that plan is made while the arm holds
# still (0.26 s modelled for 4, 0.12 s for one) and the obstacles move on, and every later plan refines it.
# Validation at its own modelled latency (the full run's training, 100 episodes per cell, paired, with the rows'
# other settings): crossing wrist 57 -> 69 (15 episodes only with it succeeded, 3 only without), late wrist
# 69 -> 75 (9 / 3), Env3 wrist 86 -> 87 (3 / 2) (docs/beyond_the_paper.md, "One first plan under real-time
# chunking"). Like the switch above it acts only in `predict_action_chunk`.
RTC_ONE_FIRST_PLAN: dict = {"rtc_plan_candidates": 1}
# MPD+Refine plans every call from noise, so its K is its search at every re-plan: best of 16 (its sweep's, without
# latency) takes 0.52 s a call modelled under the wrist camera, best of 4 0.26 s. Given the option on the same
# validation episodes at its own latency, paired: Env3 wrist 54 -> 73 (20 only with 4, 1 only with 16), crossing
# wrist 9 -> 27 (20 / 2), late wrist 12 -> 27 (16 / 1); with the full cloud crossing 24 -> 9 (4 / 19) and late
# 19 -> 37 (21 / 3), mixed (best of 8 there: 14 (5 / 15), 19 (5 / 5)), so only its wrist latency jobs take it
# (under the wrist camera no K other than 4 was tried).
MPD_REFINE_RTC_SEARCH: dict = {"rtc_plan_candidates": 4}
LATENCY_ONLY: tuple[str, ...] = (*RTC_WITHOUT_LADDER, *RTC_ONE_FIRST_PLAN)
# Only its switch is: its still-cloud m 2, delta 2 are the paper's, which the limited regime keeps anyway (and
# another row's m, OMPL's below, holds in both regimes).
FULL_REGIME_ONLY = (*FULL_REGIME_ONLY, "moving_m", "moving_delta", *CAPE_MOVING_LADDER, *CAPE_MOVING_MARGIN)

# LeRobot's own Diffusion Policy (`lerobot-train --policy.type=diffusion`, its own checkpoint), run as policy
# type `cape_dp_guidance`: with the collision guidance (the paper's DP+Guidance) and without it (plain DP).
DIFFUSION_POLICY_PLANNERS: dict[str, bool] = {"lerobot_dp_guidance": True, "lerobot_dp": False}
# Diffusion Policy's chunk: each (horizon, n_action_steps) is a training of its own, which a DP row names.
DP_CHUNK: tuple[str, str] = ("horizon", "n_action_steps")
DP_ROW_CHUNK: dict = {"horizon": 16, "n_action_steps": 8}
DP_GUIDANCE_ROW_CHUNK: dict = {"horizon": 32, "n_action_steps": 16}

# Table I's rows, in the paper's order (weakest first). The `cape` planner `dp_guidance` (the CAPE network
# re-planned from noise without the goal clamp) is not the paper's DP+Guidance and is not a row: it tracked
# MPD+Refine in every column (docs/beyond_the_paper.md).
METHODS: dict[str, dict] = {
    # Each DP row on its own training's chunk (horizon, n_action_steps), the best of the DP sweep (validation,
    # 20 episodes per task on Env1, Env3 wrist and crossing; docs/sweeps.md): DP (16, 8), tied with (32, 16) at
    # 0.083 mean SR and the faster call; DP+Guidance (32, 16) at strength 0.2, 0.350 against 0.300 for LeRobot's
    # default chunk (64, 32) at its best strength. Demonstrations are about 24 frames: a 64-step chunk is padding.
    "DP": {"planner": "lerobot_dp", **DP_ROW_CHUNK},
    "DP+Guidance": {"planner": "lerobot_dp_guidance", **MOVING_OBSTACLE_INFERENCE, **DP_GUIDANCE_ROW_CHUNK,
                    "guidance_scale": 0.2},
    # MPD plans once, so its K is the whole of its search: best of 64 (validation, 60 episodes per K, mean SR
    # 0.383 against 0.367 for K 4 and 0.317 for 16; docs/sweeps.md), its 2.3 s call charged in real time.
    "MPD": {"planner": "mpd", **EXTENDED_INFERENCE, **MOVING_OBSTACLE_INFERENCE, "plan_candidates": 64},
    # Best of 16 at every re-plan, the paper's m 2 (validation, a coordinate search over m at K 4, then K at m 2:
    # 0.917 mean SR, tied with K 64 in 40 % of its time per call, against 0.900 for K 4; docs/sweeps.md).
    "MPD+Refine": {"planner": "mpd_refine", **EXTENDED_INFERENCE, **MOVING_OBSTACLE_INFERENCE, "plan_candidates": 16},
    "CAPE (paper)": {"planner": "cape", **PAPER_INFERENCE},
    "CAPE": {"planner": "cape", **EXTENDED_INFERENCE, **MOVING_OBSTACLE_INFERENCE, **CAPE_SCHEDULE,
             **CAPE_MOVING_LADDER, **CAPE_MOVING_MARGIN, **CAPE_MOVING_SEGMENTS},
    # Classical anchors (evaluation/classical.py): OMPL RRTConnect, no checkpoint; the first sees the
    # layout's true obstacles (an upper bound), the second only the point cloud the policies receive.
    "OMPL (true geometry)": {"planner": "ompl_true_geometry"},
    # Also re-plans every 8 waypoints, not only when newly seen points block the path (validation sweep, stage one
    # at 0.25 s: 0.533 mean SR against 0.467 for that alone; at its 1 s budget 0.633; docs/sweeps.md).
    "OMPL (observed cloud)": {"planner": "ompl_observed_cloud", "m": 8},
}


# The real-time table's anchor on the moving scenes: OMPL planning in space and time with the obstacles' motion
# known (`classical.OmplOraclePolicy`), as OMPL (true geometry) is on the static scenes. Its schedule is timed
# from t = 0, so it runs without latency. Not a Table I row: on a static scene it is OMPL (true geometry).
ORACLE = "OMPL oracle"
REALTIME_ANCHORS: dict[str, dict] = {ORACLE: {"planner": "ompl_oracle"}}
ROWS: dict[str, dict] = {**METHODS, **REALTIME_ANCHORS}  # every row any study may name
# What a row adds under the wrist camera (the limited regime) of its own, beyond `LIMITED_REGIME_INFERENCE`.
LIMITED_REGIME_ROW_SETTINGS: dict[str, dict] = {"CAPE": {**RTC_WITHOUT_LADDER, **RTC_ONE_FIRST_PLAN},
                                                "MPD+Refine": {**RTC_WITHOUT_LADDER, **MPD_REFINE_RTC_SEARCH}}
# Under the wrist camera on the moving scenes CAPE reads the obstacles' motion as the camera's frames show it
# (`perception.part_motion`: each frame's parts registered against the previous frame; the env's
# `point_cloud_velocity`), with the full regime's moving-point options. Validation (the full run's training, 100
# episodes per cell, paired; docs/beyond_the_paper.md, "Motion from the wrist camera"): at its own modelled latency
# crossing 41 -> 58, late 57 -> 68; with none 51 -> 71, 64 -> 82. MPD+Refine and DP+Guidance, given the same
# reading on the same episodes at their own latency, moved within chance or not at all (MPD+Refine crossing 9 -> 7,
# late 12 -> 13; DP+Guidance 5 -> 5, 10 -> 10, no episode changed), and MPD plans once, from the first frame, where
# no velocity is known yet: theirs stay without it. The static scenes have no time window, so no estimate: Table I
# is unchanged.
OBSERVED_MOTION: dict = {"obstacle_motion": "observed", "motion_horizon_s": 1.0}
LIMITED_REGIME_MOVING_ROW_SETTINGS: dict[str, dict] = {
    "CAPE": {**OBSERVED_MOTION, **CAPE_SCHEDULE, **CAPE_MOVING_LADDER, **CAPE_MOVING_MARGIN},
}


def inference_fields(config_class: type[PreTrainedConfig]) -> tuple[str, ...]:
    """The inference settings of a policy type: the fields it declares beyond its parent config, less
    those its checkpoint owns."""
    inherited = {f.name for f in dataclasses.fields(config_class.__mro__[1])}
    return tuple(f.name for f in dataclasses.fields(config_class)
                 if f.name not in inherited and f.name not in CHECKPOINT_FIELDS[config_class])


def inference_defaults(config_class: type[PreTrainedConfig]) -> dict:
    """Every inference setting of a policy type at its default (for `cape`: the paper's inference)."""
    fields = {f.name: f for f in dataclasses.fields(config_class)}
    return {name: fields[name].default if fields[name].default is not dataclasses.MISSING
            else fields[name].default_factory() for name in inference_fields(config_class)}


def effective_settings(config: PreTrainedConfig) -> dict:
    """The inference settings a loaded policy actually runs with, as JSON values (for the records)."""
    if type(config) not in CHECKPOINT_FIELDS:
        return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    names = (*inference_fields(type(config)), *RECORDED_CHECKPOINT_FIELDS.get(type(config), ()))
    settings = {name: getattr(config, name) for name in names}
    return {k: list(v) if isinstance(v, tuple) else v for k, v in settings.items()}


def method_settings(method: str, task: str, under_latency: bool = False) -> dict:
    """A row's settings on one env task (every inference field it leaves out runs at the paper's default):
    on wrist tasks the extended rows use the limited regime's geometry, a row adds its own
    `LIMITED_REGIME_ROW_SETTINGS`, and no row the arm links or the obstacles' motion; settings chosen for the
    moving scenes (`MOVING_SCENES_ONLY`: most no-ops on a static scene) only there, and those that
    act only under real-time chunking (`LATENCY_ONLY`) only `under_latency` (a job that charges planning time)."""
    settings = dict(ROWS[method])
    if task not in MOVING_TASKS:
        for key in MOVING_SCENES_ONLY:
            settings.pop(key, None)
    if task.endswith("_wrist"):
        if settings.get("collision_geometry") == EXTENDED_INFERENCE["collision_geometry"]:
            settings.update(LIMITED_REGIME_INFERENCE)
        settings.update(LIMITED_REGIME_ROW_SETTINGS.get(method, {}))
        for key in FULL_REGIME_ONLY:
            settings.pop(key, None)
        if task in MOVING_TASKS:
            settings.update(LIMITED_REGIME_MOVING_ROW_SETTINGS.get(method, {}))
    if not under_latency:
        for key in LATENCY_ONLY:
            settings.pop(key, None)
    return settings


@dataclass(frozen=True)
class Cell:
    """One column of Table I: a scene under one observation regime."""

    task: str  # the `panda_clutter` env task, e.g. "medium_wrist"
    title: str  # the paper's column heading
    regime: str  # "Full" or "Limited"


TABLE_CELLS: tuple[Cell, ...] = (
    Cell("concept_full", "Env1: Concept", "Full"),
    Cell("easy_full", "Env2: Easy", "Full"),
    Cell("medium_full", "Env3: Medium", "Full"),
    Cell("hard_full", "Env4: Hard", "Full"),
    Cell("medium_wrist", "Env3: Medium", "Limited"),
)

# The real-time table's columns (issue 21): the static scenes where the rows still differ and the moving ones,
# under both observation regimes.
REALTIME_CELLS: tuple[Cell, ...] = (
    Cell("medium_full", "Env3: Medium", "Full"),
    Cell("hard_full", "Env4: Hard", "Full"),
    Cell("crossing_full", "Crossing", "Full"),
    Cell("late_full", "Late", "Full"),
    Cell("medium_wrist", "Env3: Medium", "Limited"),
    Cell("crossing_wrist", "Crossing", "Limited"),
    Cell("late_wrist", "Late", "Limited"),
)
MOVING_TASKS: tuple[str, ...] = ("crossing_full", "late_full", "crossing_wrist", "late_wrist")

# The paper's Table I, SR/CR/NCR per cell in TABLE_CELLS order, and refinement frequency (Hz).
PAPER_TABLE: dict[str, dict] = {
    "DP+Guidance": {"cells": ["0.00/0.00/1.00", "0.11/0.00/0.89", "0.00/0.12/0.88", "0.00/0.19/0.81", "0.00/0.21/0.79"], "hz": None},
    "MPD": {"cells": ["0.38/0.60/0.02", "0.96/0.02/0.02", "0.66/0.33/0.01", "0.59/0.39/0.02", "0.36/0.64/0.00"], "hz": None},
    "MPD+Refine": {"cells": ["0.54/0.40/0.06", "0.97/0.01/0.02", "0.67/0.32/0.01", "0.63/0.34/0.03", "0.50/0.50/0.00"], "hz": 4.35},
    "CAPE (paper)": {"cells": ["0.94/0.02/0.04", "0.98/0.02/0.00", "0.82/0.17/0.01", "0.75/0.21/0.04", "0.76/0.24/0.00"], "hz": 16.67},
}


MAX_JOB_NAME = 200  # characters of a job's name, its episodes' file name


@dataclass(frozen=True)
class Job:
    """A batch of benchmark episodes of one method (with overrides) on one cell."""

    method: str
    task: str
    episodes: tuple[int, ...]
    overrides: dict = field(default_factory=dict)
    study: str = "table"  # "table", "lambda", "m_delta", "chi", or a validation sweep's "sweep_<name>"
    videos: int = 0  # how many of these episodes to render to mp4
    record_plans: bool = False  # keep every planned trajectory (for the 3-D figure)
    inference: dict = field(default_factory=dict)  # settings shared by every job of the run
    tag: str = ""  # tells apart jobs that differ in nothing above but their episodes (the figure's)
    latency: dict = field(default_factory=dict)  # planning time charged (`realtime.LatencySettings`); {}: none

    @property
    def settings(self) -> dict:
        """What the policy runs with: the run's shared settings, then this job's own."""
        return {**self.inference, **self.overrides}

    @property
    def name(self) -> str:
        settings = "_".join(f"{k}{v}" for k, v in sorted(self.settings.items()) if k != "planner")
        method = re.sub(r"[^A-Za-z0-9]+", "_", self.method).strip("_")  # a file name: "OMPL (true geometry)"
        periods = self.latency.get("periods")
        latency = f"latency_{self.latency['mode']}{'' if periods is None else periods}" if self.latency else ""
        name = "-".join(p for p in (self.study, method, self.task, settings, self.tag, latency) if p)
        if len(name) <= MAX_JOB_NAME:
            return name
        # Too long for a file name (255 bytes, with ".jsonl" or a video's "-seed..-collision.mp4" added): the
        # readable start and a digest of the whole; every setting is in the records anyway.
        return f"{name[: MAX_JOB_NAME - 13]}-{hashlib.sha1(name.encode()).hexdigest()[:12]}"
