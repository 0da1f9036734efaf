"""The `cape` policy: CAPE and its baselines as a LeRobot policy (paper: CAPE-paper.tex)."""

from __future__ import annotations

import dataclasses
import json
import numbers
from collections import deque
from importlib.resources import files
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812
from huggingface_hub import ModelCard, ModelCardData
from huggingface_hub.constants import HF_HUB_OFFLINE
from lerobot.policies.pretrained import PreTrainedPolicy, _build_card_context
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor, nn

from lerobot_cape.constants import ACTION, OBS_GOAL, OBS_STATE
from lerobot_cape.policy.collision_cost import SphereCollisionCost
from lerobot_cape.policy.configuration_cape import CapeConfig, require_cape_checkpoint
from lerobot_cape.policy.diffusion import DiffusionSchedule, PointCloud, TaskContext
from lerobot_cape.policy.inputs import (
    validate_goal_differs_from_start,
    validate_goal_in_workspace,
    validate_goal_rotation,
    validate_joints,
    validate_observation,
)
from lerobot_cape.policy.motion import ObstacleMotion, PointIdentityMotion, moving_points, observed_velocities
from lerobot_cape.policy.planning import (
    EscalationLadder,
    GuidedDenoiser,
    PriorQualityCheck,
    RecedingHorizonPlanner,
    executed_before,
    without_padding,
)
from lerobot_cape.policy.trajectory import sample_start_points
from lerobot_cape.policy.unet import ContextEncoder, TemporalUNet, TracedUNet

# LeRobot's min-max normaliser replaces a zero range by this epsilon; the inverse here must match it.
_MIN_MAX_EPS = 1e-8


class CapePolicy(PreTrainedPolicy):
    """CAPE (Algorithm 2) or one of its baselines, chosen by `config.planner`, over one diffusion model.

    Rollout use (what the evaluation code reads):
      - `select_action(batch)` -> (B, 9) next end-effector target in the normalised space (the
        postprocessor unnormalises it).
      - `predict_action_chunk(batch, inference_delay, prev_chunk_left_over)` -> (B, N-1, 9) the next plan
        as a chunk under LeRobot's real-time chunking (its docstring has the contract); it shares the plan
        and the timing lists below with `select_action` (use one or the other in a rollout).
      - `reset()` forgets the plan (the CAPE prior) and the state history; `config.planner` and the other
        inference settings are read again at every reset.
      - `planned_trajectory()` -> the current plan (B, N, 9) in world units, or None before the first plan.
      - `first_plan_wall_times`, `refinement_wall_times`: seconds per planning call (one batched pass of
        Algorithm 1 over all environments, the prior-quality check and its escalations included).
        Re-plans of every planner count as refinements ("mpd" has none). They accumulate across
        resets; clear them yourself.
      - `first_plan_rungs`, `refinement_rungs`: escalation rungs climbed at each of those calls (0: the
        prior-quality check did not fire), with `config.prior_check` only; they accumulate likewise.
    """

    config_class = CapeConfig
    name = "cape"

    def __init__(self, config: CapeConfig, dataset_stats: dict[str, dict[str, Tensor]] | None = None, **kwargs):
        if not isinstance(config, CapeConfig):
            raise ValueError(
                f"config: expected a CapeConfig (policy type 'cape'), got {type(config).__name__} "
                f"(policy type {getattr(config, 'type', '?')!r}); this checkpoint is not a CAPE policy"
            )
        super().__init__(config)
        config.validate_features()
        _require_episodes_fit_window(kwargs.get("dataset_meta"), config.max_demonstration_length)
        self.model = CapeModel(config, dataset_stats)
        self.first_plan_wall_times: list[float] = []
        self.refinement_wall_times: list[float] = []
        self.first_plan_rungs: list[int] = []
        self.refinement_rungs: list[int] = []
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs) -> CapePolicy:
        """LeRobot's loader (config.json, model.safetensors), refusing a checkpoint of another policy type
        and, by one error naming the file, a missing, corrupt or non-finite weights file or a corrupt
        processor file (`make_pre_post_processors` would read it next)."""
        require_cape_checkpoint(pretrained_name_or_path)
        _require_readable_processor_files(Path(pretrained_name_or_path))
        return super().from_pretrained(pretrained_name_or_path, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """LeRobot's weight loading; a file it would fail on bare, or load with NaN weights, names itself."""
        path = Path(model_file)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: expected the policy's weights, got no such file")
        try:
            model = super()._load_as_safetensor(model, model_file, map_location, strict)
        except SafetensorError as error:
            raise ValueError(
                f"{path}: expected a safetensors file, got a truncated or corrupt one ({error})"
            ) from error
        for name, tensor in model.state_dict().items():
            # Infinite action statistics mean "saved without dataset statistics" (CapeModel); NaN never does.
            statistics = name.endswith(("action_min", "action_max"))
            bad = torch.isnan(tensor) if statistics else ~torch.isfinite(tensor)
            if bad.any():
                raise ValueError(f"{path}: expected finite weights, got NaN or inf in {name!r}")
        return model

    def get_optim_params(self):
        return self.parameters()

    def reset(self) -> None:
        self._history: deque[Tensor] = deque(maxlen=self.config.history_length)
        self._motion = PointIdentityMotion() if self.config.obstacle_motion.startswith("point_identity") else None
        check = self.model.prior_quality_check()
        self._planner = RecedingHorizonPlanner(
            method=self.config.planner,
            denoiser=self.model.denoiser(),
            horizon=self.config.horizon,
            m=self.config.m,
            delta=self.config.delta,
            moving_m=self.config.moving_m,
            moving_delta=self.config.moving_delta,
            moving_escalation=self.config.moving_escalation,
            rtc_escalation=self.config.rtc_escalation,
            prior_resampling=self.config.prior_resampling,
            plan_candidates=self.config.plan_candidates,
            rtc_plan_candidates=self.config.rtc_plan_candidates,
            check=check,
            ladder=self.model.escalation_ladder(check),
            first_plan_wall_times=self.first_plan_wall_times,
            refinement_wall_times=self.refinement_wall_times,
            first_plan_rungs=self.first_plan_rungs,
            refinement_rungs=self.refinement_rungs,
        )

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict | None]:
        loss = self.model.compute_loss(batch)
        if reduction == "none":
            return loss, None
        return loss.mean(), None

    def supports_rtc(self) -> bool:
        """LeRobot's real-time chunking engine (`lerobot-rollout --inference.type=rtc`) may drive this policy."""
        return True

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        inference_delay: int = 0,
        prev_chunk_left_over: Tensor | None = None,
        executed_states: Tensor | None = None,
        **kwargs,
    ) -> Tensor:
        """The next plan as an action chunk (B, N-1, 9), normalised: waypoints 1..N-1 (waypoint 0 is the
        observed state), one waypoint per control period (0.1 s for `panda_clutter`), the goal last.

        The contract of LeRobot's real-time chunking (`lerobot.rollout.inference.rtc`), which calls it with
        the latency tracker's delay and its action queue's `get_left_over()`:

        - `inference_delay` d (0 <= d < N-1): control periods this call is expected to take. The robot
          executes d waypoints meanwhile, so the chunk's first d waypoints are the committed prefix (the
          queue then drops them); the plan for waypoints d+1.. starts from the committed prefix's end.
        - `prev_chunk_left_over` (T, 9) or (B, T, 9), normalised (the space this method returns): the
          not yet executed rest of the previous chunk, waypoint 1 of the new plan first. Its first d rows
          are the committed prefix: returned unchanged as the chunk's first d waypoints. Trailing
          all-zero rows are LeRobot's padding (to `rtc.execution_horizon`), not waypoints; where the
          left-over runs out before d, the arm holds its last target, and so does the committed prefix.
          A left-over that is a slice of the last chunk this policy returned (LeRobot's queue keeps exact
          copies) continues along that chunk past the end of the left-over; any other is taken as it is.
        - None: nothing is committed (the arm holds still for the d periods). The first call after
          `reset()` plans from noise; a later call without a left-over is Algorithm 2's re-plan after m
          executed waypoints of the previous chunk (the plan `select_action` would make).

        How each planner plans (`config.planner`), always with best-of-K (`plan_candidates`) for plans
        from noise and, with `prior_check`, the prior-quality check and its escalation, as `select_action`:
        "cape" refines its previous plan (its last chunk, else a left-over of another origin): the
        committed prefix is clamped in the prior like the start (committed-prefix inpainting, Real-Time
        Chunking, Black et al. 2025), the previous plan's rest from the prefix's end to the goal is
        resampled (`prior_resampling`), re-noised to delta and denoised with guidance
        (`planning.refine_with_committed_prefix`); with no previous plan it plans from noise. "mpd",
        "mpd_refine" and "dp_guidance" plan from noise with the committed prefix clamped ("mpd" re-plans
        whenever called: its own schedule calls once per episode). The check starts after the committed
        prefix, which no plan can change.

        The state history (`history_length` H, the model's context) holds one state per control period,
        the current state last, as `select_action` fills it and as training sees consecutive frames; calls
        come every m periods or more, so a call adds the periods since the previous one:

        - `executed_states` (B, k, 9), normalised, optional: the states observed at the k control periods
          between the previous call and this one (the current state, `observation.state`, not included;
          k = 0: one period has passed). They are appended, then the current state: exact, for an executor
          that observes every period (`evaluation.realtime`). On the first call after `reset()` they are
          the states before it, the oldest repeated for the missing past (as training pads an episode).
        - otherwise, a left-over that is a slice of the last chunk this policy returned, starting at its
          waypoint k (k waypoints executed since that call, one per period): the executed targets stand
          for the states the robot passed through (RTC tells the policy nothing else), so the first k - 1
          of them are appended and the observed state takes the last one's place (k = 0: it replaces the
          newest entry). Periods in which the arm held because a queue ran out are not seen.
        - otherwise (the first call, no left-over, a left-over of another origin, or an environment whose
          left-over is none of the last chunk): one entry per call, the current state, as before.

        State: the returned plan becomes the current plan (`planned_trajectory()`, the next call's prior);
        `reset()` forgets it and the history. Bad input (a negative delay, d >= N-1, a left-over or
        executed states of another shape or with NaN/inf) raises a ValueError naming the argument.
        """
        delay = _require_inference_delay(inference_delay, self.config.horizon)
        state = batch.get(OBS_STATE)
        batch_size = len(state) if isinstance(state, Tensor) else None
        left_over = _require_left_over(prev_chunk_left_over, batch_size, self.config.pose_dim)
        executed = _require_executed_states(executed_states, batch_size, self.config.pose_dim)
        since_last_call = executed if executed is not None else self._executed_targets(left_over)
        context, point_cloud = self._observe(batch, history=self._history, since_last_call=since_last_call)
        if self._planner.needs_first_plan:
            validate_goal_differs_from_start(
                self.model.unnormalize(context.start), self.model.unnormalize(context.goal)
            )
        if left_over is not None:
            left_over = left_over.to(device=context.start.device, dtype=context.start.dtype)
        return self._planner.next_chunk(context, point_cloud, delay, left_over)[:, 1:].clone()

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The next end-effector target (B, 9), normalised; plans or refines when the prefix is used up.

        `batch` (after the preprocessor): `observation.state` (B, 9), `observation.goal` (B, 9),
        `observation.point_cloud` (B, P, 3) metres world frame, optional `observation.point_cloud_mask`
        (B, P) (1 real, 0 padding; missing = all real; all zero = no guidance). Bad input raises a
        ValueError; a goal equal to the start is checked when a task starts (the first plan after reset),
        since a rollout that has reached its goal legitimately has state == goal.
        """
        context, point_cloud = self._observe(batch, history=self._history)
        if self._planner.needs_first_plan:
            validate_goal_differs_from_start(
                self.model.unnormalize(context.start), self.model.unnormalize(context.goal)
            )
        return self._planner.next_target(context, point_cloud)

    def replan_period(self) -> int:
        """Waypoints of the current plan to execute before the next call: m, or `moving_m` while the last
        observed cloud showed moving points (what an executor that schedules the calls asks, e.g.
        `evaluation.realtime`; `select_action` keeps this schedule itself)."""
        return self.config.m if self._planner.current_m is None else self._planner.current_m

    def planned_trajectory(self) -> Tensor | None:
        """The current plan (B, N, 9) in world units (metres + 6-D rotation), None before the first plan."""
        if self._planner.tau_0 is None:
            return None
        return self.model.unnormalize(self._planner.tau_0)

    def _executed_targets(self, left_over: Tensor | None) -> list[Tensor | None] | None:
        """Per environment, the entries to append before the current state, inferred from the left-over (see
        `predict_action_chunk`): the first k - 1 of the k targets executed since the last chunk (the observed
        state stands for the last), no rows where nothing can be inferred, None for k = 0 (the current state
        replaces the newest entry). None when no environment adds more than the current state."""
        plan = self._planner.tau_0
        if left_over is None or plan is None or not self._history or len(plan) != len(left_over):
            return None
        entries = []
        for b in range(len(plan)):
            chunk = plan[b, 1:]
            executed = executed_before(chunk, without_padding(left_over[b]))
            if executed is None:
                entries.append(chunk[:0])
            else:
                entries.append(chunk[: executed - 1] if executed else None)
        return None if all(e is not None and not len(e) for e in entries) else entries

    def _observe(
        self, batch: dict[str, Tensor], history: deque | None, since_last_call: Tensor | list | None = None
    ) -> tuple[TaskContext, PointCloud]:
        state, goal, cloud, mask = validate_observation(batch, self.config.pose_dim)
        if history is not None and self._planner.tau_0 is not None and len(state) != len(self._planner.tau_0):
            raise ValueError(
                f"{OBS_STATE}: expected batch size {len(self._planner.tau_0)} (the current plan's), got "
                f"{len(state)}; call reset() between rollouts of different batch sizes"
            )
        dtype = self.model.action_min.dtype
        state, goal, cloud = state.to(dtype), goal.to(dtype), cloud.to(dtype)
        self.model.require_stats()
        validate_goal_in_workspace(
            self.model.unnormalize(goal), self.model.position_low, self.model.position_high,
            self.config.workspace_margin,
        )
        validate_goal_rotation(self.model.unnormalize(goal))
        if history is None:
            history = deque([state] * self.config.history_length, maxlen=self.config.history_length)
        elif since_last_call is not None:
            _advance_history(history, state, since_last_call)
        elif not history:
            # As in training, where LeRobot repeats the first frame of an episode for the missing past.
            history.extend([state] * self.config.history_length)
        else:
            history.append(state)
        context = TaskContext(start=state, goal=goal, history=torch.stack(list(history), dim=1))
        joints = validate_joints(batch, len(state)).to(dtype) if self.config.arm_links else None
        return context, PointCloud(points=cloud, mask=mask, arm_joints=joints,
                                   motion=self._obstacle_motion(batch, cloud, mask, since_last_call))

    def _obstacle_motion(self, batch: dict[str, Tensor], cloud: Tensor, mask: Tensor,
                         since_last_call: Tensor | list | None) -> ObstacleMotion | None:
        """The cloud's moving points and velocities (`obstacle_motion`), None when off or nothing moves. The
        time since the previous observation is a control period per state the history gained."""
        if self.config.obstacle_motion == "observed":
            return moving_points(self.config, mask, observed_velocities(batch, mask).to(cloud))
        if self._motion is None:
            return None
        if since_last_call is None:
            periods = [1.0] * len(cloud)
        elif isinstance(since_last_call, Tensor):
            periods = [since_last_call.shape[1] + 1.0] * len(cloud)
        else:  # None: no period passed (the state replaces the newest entry)
            periods = [0.0 if e is None else len(e) + 1.0 for e in since_last_call]
        elapsed = torch.tensor(periods, dtype=cloud.dtype, device=cloud.device) * self.config.control_period_s
        return moving_points(self.config, mask, self._motion.update(cloud, mask, elapsed))

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg=None,
        dataset_meta=None,
    ) -> ModelCard:
        """LeRobot's model card plus a section naming the planner settings; validated online only."""
        card_data = ModelCardData(
            license=license or "apache-2.0",
            library_name="lerobot",
            pipeline_tag="robotics",
            tags=sorted(set(tags or []).union({"robotics", "lerobot", model_type, "motion-planning"})),
            model_name=model_type,
            datasets=dataset_repo_id,
        )
        context = _build_card_context(cfg, dataset_meta, self.config.input_features, self.config.output_features)
        context["policy_repo_id"] = self.config.repo_id
        context["base_model"] = None
        template = files("lerobot.templates").joinpath("lerobot_modelcard_template.md").read_text(encoding="utf-8")
        card = ModelCard.from_template(card_data, template_str=template + self.planner_card_section(), **context)
        if not HF_HUB_OFFLINE:
            card.validate()
        return card

    def planner_card_section(self) -> str:
        c = self.config
        return (
            "\n## CAPE planner settings\n\n"
            "CAPE (context-aware diffusion policy via proximal mode expansion): a trajectory diffusion model "
            "with collision-cost guidance and prior-seeded iterative refinement. One checkpoint runs four "
            "planners, selected with `--policy.planner` (cape, mpd, mpd_refine, dp_guidance).\n\n"
            f"| setting | value |\n|---|---|\n"
            f"| planner | `{c.planner}` |\n"
            f"| trajectory length N | {c.horizon} |\n"
            f"| history length H | {c.history_length} |\n"
            f"| diffusion steps T | {c.num_diffusion_steps} (exponential variance schedule, epsilon prediction) |\n"
            f"| intermediate noise level delta | {c.delta} |\n"
            f"| prior resampling | `{c.prior_resampling}` |\n"
            f"| prefix length m | {c.m} |\n"
            f"| guidance scale lambda | {c.guidance_scale} |\n"
            f"| guidance space | `{c.guidance_space}` |\n"
            f"| guidance start step chi | {c.chi} |\n"
            f"| cost samples per segment | {c.guidance_points_per_segment} |\n"
            f"| collision sphere radius | {c.sphere_radius} m |\n"
            f"| safety margin | {c.safety_margin} m |\n"
            f"| collision geometry | `{c.collision_geometry}` |\n"
            f"| arm links in the cost | {c.arm_links} (margin {c.arm_margin} m) |\n"
            f"| plans from noise, best of K | {c.plan_candidates}"
            f"{'' if c.rtc_plan_candidates is None else f' ({c.rtc_plan_candidates} under real-time chunking)'} |\n"
            f"| prior-quality check | {_check_summary(c)} |\n"
            f"| obstacle motion | `{c.obstacle_motion}` (extrapolated up to {c.motion_horizon_s} s, "
            f"{c.control_period_s} s per waypoint) |\n"
            f"| m, delta while points move | {_moving_schedule(c)} |\n"
            f"\nGuidance convention: {_guidance_convention(c)}\n"
        )


def _guidance_convention(c: CapeConfig) -> str:
    if c.guidance_space == "metric":
        return (f"metric: each guided step moves a waypoint by -{c.guidance_scale} * grad_p L metres, the same "
                "along every axis.")
    return (f"normalized (the paper's and MPD's): the step -{c.guidance_scale} * grad L is taken on the "
            "min-max-normalised trajectory, so its size in metres depends on the dataset's workspace box.")


def _moving_schedule(c: CapeConfig) -> str:
    ladder = "" if c.moving_escalation else ", no escalation"
    if c.moving_m is None and c.moving_delta is None:
        return "as above" + ladder
    m = c.m if c.moving_m is None else c.moving_m
    delta = c.delta if c.moving_delta is None else c.moving_delta
    return f"m {m}, delta {delta}{ladder}"


def _check_summary(c: CapeConfig) -> str:
    if not c.prior_check:
        return "off (the paper's planners)"
    rungs = [f"re-noise to delta {d}" for d in c.escalation_deltas if c.delta < d < c.num_diffusion_steps]
    rungs += ["fresh plans from noise"] if c.escalation_fresh else []
    return (f"next {c.prior_check_waypoints} segments, {c.prior_check_points_per_segment} samples each, margin "
            f"{c.prior_check_margin} m; escalation: {', then '.join(rungs) or 'none'}, "
            f"{c.escalation_candidates} candidates per rung"
            + ("" if c.rtc_escalation else "; none under real-time chunking"))


def _require_inference_delay(inference_delay, horizon: int) -> int:
    """RTC's delay d: an integer 0 <= d < N - 1, so that the chunk (N - 1 waypoints) plans at least one."""
    if isinstance(inference_delay, bool) or not isinstance(inference_delay, numbers.Integral) or not (
        0 <= inference_delay < horizon - 1
    ):
        raise ValueError(
            f"inference_delay: expected an integer 0 <= d < {horizon - 1} (the chunk's length, horizon - 1), "
            f"got {inference_delay!r}"
        )
    return int(inference_delay)


def _require_left_over(left_over, batch_size: int | None, pose_dim: int) -> Tensor | None:
    """RTC's prev_chunk_left_over as (B, T, pose_dim): a (T, pose_dim) one is a batch of one."""
    if left_over is None:
        return None
    if not isinstance(left_over, Tensor):
        raise ValueError(f"prev_chunk_left_over: expected a tensor (T, {pose_dim}) or None, got "
                         f"{type(left_over).__name__}")
    given = tuple(left_over.shape)
    if left_over.dim() == 2 and batch_size in (1, None):
        left_over = left_over.unsqueeze(0)
    expected_batch = left_over.shape[0] if batch_size is None else batch_size
    if left_over.dim() != 3 or left_over.shape[0] != expected_batch or left_over.shape[-1] != pose_dim:
        raise ValueError(
            f"prev_chunk_left_over: expected shape (T, {pose_dim}) or ({expected_batch}, T, {pose_dim}) (the "
            f"batch's size), got {given}"
        )
    return _require_finite_poses("prev_chunk_left_over", left_over, "waypoints")


def _require_executed_states(states, batch_size: int | None, pose_dim: int) -> Tensor | None:
    """The states observed since the last call, (B, k, pose_dim) normalised, or None."""
    if states is None:
        return None
    if not isinstance(states, Tensor):
        raise ValueError(f"executed_states: expected a tensor (B, k, {pose_dim}) or None, got "
                         f"{type(states).__name__}")
    expected_batch = batch_size if batch_size is not None else (states.shape[0] if states.dim() else "B")
    if states.dim() != 3 or states.shape[0] != expected_batch or states.shape[-1] != pose_dim:
        raise ValueError(f"executed_states: expected shape ({expected_batch}, k, {pose_dim}) (the batch's size), "
                         f"got {tuple(states.shape)}")
    return _require_finite_poses("executed_states", states, "states")


def _require_finite_poses(name: str, poses: Tensor, what: str) -> Tensor:
    """`poses` itself when it holds finite floating-point values; a ValueError naming `name` otherwise."""
    if not poses.is_floating_point():
        raise ValueError(f"{name}: expected floating-point {what}, got dtype {poses.dtype}")
    if not torch.isfinite(poses).all():
        raise ValueError(f"{name}: expected finite {what}, got NaN or inf")
    return poses


def _advance_history(history: deque, state: Tensor, since_last_call: Tensor | list) -> None:
    """Appends, per environment, its entries since the last call and then the current state (B, d).

    `since_last_call`: (B, k, d) or a list of one (k_b, d) tensor per environment, None meaning "replace
    the newest entry". Environments may add different numbers of entries, so the deque of (B, d) states is
    rebuilt from each environment's last H. An empty history (the first call) is padded with the oldest.
    """
    length = history.maxlen
    past = torch.stack(list(history), dim=1) if history else None
    rows = []
    for b, before in enumerate(since_last_call):
        newest = state[b : b + 1]
        entries = newest if before is None else torch.cat([before.to(state), newest])
        if past is None:
            kept = entries[:1].expand(length, -1)
        else:
            kept = past[b, : length - 1] if before is None else past[b]
        rows.append(torch.cat([kept, entries])[-length:])
    history.clear()
    history.extend(torch.stack(rows).unbind(dim=1))


def _require_readable_processor_files(directory: Path) -> None:
    """Each saved processor file of a local checkpoint (policy_preprocessor.json and its state files) parses."""
    for path in sorted(directory.glob("policy_*processor*")) if directory.is_dir() else []:
        try:
            json.loads(path.read_text()) if path.suffix == ".json" else load_file(path)
        except (json.JSONDecodeError, UnicodeDecodeError, SafetensorError) as error:
            raise ValueError(
                f"{path}: expected a readable {path.suffix[1:]} processor file, got a corrupt one ({error})"
            ) from error


def _require_episodes_fit_window(dataset_meta, max_demonstration_length: int) -> None:
    """A training window shorter than an episode would cut the goal off its trajectories."""
    episodes = getattr(dataset_meta, "episodes", None)
    if episodes is None or "length" not in episodes.column_names:
        return
    longest = max(episodes["length"])
    if longest > max_demonstration_length:
        raise ValueError(
            f"max_demonstration_length: expected at least the longest episode of the dataset ({longest} "
            f"frames), got {max_demonstration_length}; pass --policy.max_demonstration_length={longest}"
        )


class CapeModel(nn.Module):
    """epsilon_theta with its diffusion schedule, the DDPM loss, and the normalisation it needs for the cost.

    The action statistics (min, max) are persistent buffers so a checkpoint carries what the collision cost
    needs to work in metres; they are infinite until dataset statistics or a checkpoint provide them.
    """

    def __init__(self, config: CapeConfig, dataset_stats: dict[str, dict[str, Tensor]] | None = None):
        super().__init__()
        self.config = config
        self.context_encoder = ContextEncoder(config.pose_dim, config.history_length, config.context_dim)
        self.unet = TemporalUNet(
            pose_dim=config.pose_dim,
            base_dim=config.unet_base_dim,
            dim_mults=config.unet_dim_mults,
            kernel_size=config.unet_kernel_size,
            context_dim=config.context_dim,
            heads=config.attention_heads,
            step_dim=config.time_embed_dim,
        )
        self.traced_unet = TracedUNet(self.unet)  # a plain attribute: not a module, not in the state dict
        self.schedule = DiffusionSchedule(
            config.num_diffusion_steps, config.beta_start, config.beta_end, config.max_beta
        )
        self.register_buffer("action_min", torch.full((config.pose_dim,), torch.inf))
        self.register_buffer("action_max", torch.full((config.pose_dim,), torch.inf))
        if dataset_stats is not None and ACTION in dataset_stats:
            self.action_min.copy_(torch.as_tensor(dataset_stats[ACTION]["min"], dtype=torch.float32).flatten())
            self.action_max.copy_(torch.as_tensor(dataset_stats[ACTION]["max"], dtype=torch.float32).flatten())
        self.collision_cost = SphereCollisionCost(
            config.sphere_radius, config.safety_margin, positions_in_metres=self.positions_in_metres,
            poses_in_world=self.unnormalize, geometry=config.collision_geometry, arm_links=config.arm_links,
            arm_margin=config.arm_margin, points_per_segment=config.guidance_points_per_segment,
        )

    @property
    def position_low(self) -> Tensor:
        return self.action_min[:3]

    @property
    def position_high(self) -> Tensor:
        return self.action_max[:3]

    def require_stats(self) -> None:
        if not (torch.isfinite(self.action_min).all() and torch.isfinite(self.action_max).all()):
            raise ValueError(
                "action_min/action_max: expected the dataset's action statistics (from dataset_stats or a "
                "checkpoint), got none: build the policy with dataset_stats or load it with from_pretrained"
            )

    def _span(self) -> Tensor:
        """max - min of the action statistics, as LeRobot's MIN_MAX normalisation guards a zero span."""
        span = self.action_max - self.action_min
        return torch.where(span == 0, torch.full_like(span, _MIN_MAX_EPS), span)

    def unnormalize(self, tau: Tensor) -> Tensor:
        """Inverse of LeRobot's MIN_MAX normalisation with the action statistics, differentiable."""
        return (tau + 1.0) / 2.0 * self._span() + self.action_min

    def positions_in_metres(self, tau: Tensor) -> Tensor:
        return self.unnormalize(tau)[..., :3]

    def eps(self, tau: Tensor, t: int | Tensor, context: TaskContext) -> Tensor:
        """epsilon_theta(tau_t | t, O), from O's `network_context` where `condition` computed it."""
        if tau.shape[0] != context.start.shape[0]:
            # The cached keys and values would broadcast a batch-1 context silently; say it instead.
            raise ValueError(f"tau: expected a batch of {context.start.shape[0]} trajectories (the context's), got "
                             f"{tau.shape[0]}")
        if isinstance(t, int):
            t = torch.full((tau.shape[0],), t, device=tau.device, dtype=torch.long)
        if context.network_context is not None:
            # The trace for planning (no autograd through the network), the module itself otherwise.
            traced = self.config.trace_network and not torch.is_grad_enabled()
            return (self.traced_unet if traced else self.unet)(tau, t, context.network_context)
        return self.unet(tau, t, self.context_encoder(context.start, context.goal, context.history))

    def condition(self, context: TaskContext) -> TaskContext:
        """O with its `network_context`: O's tokens and every cross-attention's keys and values, which
        depend on neither tau_t nor t, computed once for a denoising call's steps (the same values `eps`
        computes at every evaluation without it, so the plans are bit for bit the same)."""
        tokens = self.context_encoder(context.start, context.goal, context.history)
        return dataclasses.replace(context, network_context=self.unet.condition(tokens))

    def denoiser(self) -> GuidedDenoiser:
        c = self.config
        return GuidedDenoiser(
            eps_model=self.eps, cost=self.collision_cost, schedule=self.schedule, chi=c.chi,
            guidance_scale=c.guidance_scale, clip_denoised=c.clip_denoised,
            gradient_preconditioner=self.gradient_preconditioner(), condition=self.condition,
        )

    def gradient_preconditioner(self) -> Tensor | None:
        """Per pose dimension: the metric step's scaling, and zero on the rotation without `guide_rotation`."""
        c = self.config
        preconditioner = self.metric_preconditioner() if c.guidance_space == "metric" else None
        if c.collision_geometry != "sphere" and not c.guide_rotation:
            preconditioner = torch.ones_like(self.action_max) if preconditioner is None else preconditioner.clone()
            preconditioner[3:] = 0.0
        return preconditioner

    def prior_quality_check(self) -> PriorQualityCheck:
        """The check after each plan; its `plan_cost` also ranks best-of-K candidates."""
        c = self.config
        return PriorQualityCheck(
            cost=self.collision_cost, poses_in_world=self.unnormalize, waypoints=c.prior_check_waypoints,
            points_per_segment=c.prior_check_points_per_segment, margin=c.prior_check_margin,
        )

    def escalation_ladder(self, check: PriorQualityCheck | None = None) -> EscalationLadder | None:
        """The rungs climbed when `check` (a new one if None) fires (None without `prior_check`)."""
        c = self.config
        if not c.prior_check:
            return None
        levels = tuple(d for d in c.escalation_deltas if d > c.delta and d < c.num_diffusion_steps)
        levels += (c.num_diffusion_steps,) if c.escalation_fresh else ()
        return EscalationLadder(check or self.prior_quality_check(), levels, c.escalation_candidates)

    def metric_preconditioner(self) -> Tensor:
        """(2 / span)^2 per dimension: turns the gradient w.r.t. the normalised trajectory into the step
        that moves each waypoint by -lambda * grad_p L in metres (grad_norm = grad_p * span / 2, and a
        metric step dp maps to dp * 2 / span in the normalised space)."""
        preconditioner = torch.ones_like(self.action_max)  # the cost does not depend on the rotation
        preconditioner[:3] = (2.0 / self._span()[:3]) ** 2
        return preconditioner

    def compute_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """Per-sample DDPM epsilon loss ||eps - eps_theta(tau_t, t, O)||^2 on the normalised trajectory."""
        for key in (OBS_STATE, OBS_GOAL):
            if batch[key].dim() != 3:
                raise ValueError(
                    f"{key}: expected a history (B, H, {self.config.pose_dim}) from observation_delta_indices, "
                    f"got shape {tuple(batch[key].shape)}"
                )
        action_is_pad = batch.get(f"{ACTION}_is_pad", torch.zeros(batch[ACTION].shape[:2], dtype=torch.bool))
        k = self.config.starts_per_sample
        start, history, tau_0 = sample_start_points(
            batch[OBS_STATE], batch[ACTION], action_is_pad.to(batch[ACTION].device), k, self.config.horizon
        )
        goal = batch[OBS_GOAL][:, -1].repeat_interleave(k, dim=0)
        t = torch.randint(1, self.config.num_diffusion_steps + 1, (tau_0.shape[0],), device=tau_0.device)
        noise = torch.randn_like(tau_0)
        tau_t = self.schedule.q_sample(tau_0, t, noise)
        predicted = self.eps(tau_t, t, TaskContext(start=start, goal=goal, history=history))
        return F.mse_loss(predicted, noise, reduction="none").mean(dim=(1, 2)).view(-1, k).mean(dim=1)
