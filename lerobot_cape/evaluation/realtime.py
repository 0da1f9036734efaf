"""Latency-charged execution: the arm keeps moving on its committed plan while the planner thinks.

The synchronous rollout (`lerobot_eval.rollout`) stops the simulation while a policy plans. Here simulated
time runs on, at the physics step's resolution (2 ms), as LeRobot's real-time chunking engine
(`lerobot.rollout.inference.rtc`) runs a robot:

- A planner call made at the start of control period k (t = k * 0.1 s) sees the observation of time t
  and returns a chunk of targets, one per control period from period k on. Its chunk takes over at
  t + L, L the call's latency, rounded up to the next physics step; until then the arm executes what is
  committed, the previous chunk. Before the first chunk nothing is committed: the arm holds still
  (`PandaClutterEnv.take_over_at`), and the first chunk, planned from where the arm stands, starts at
  its arrival.
- The planner is told the committed prefix, with LeRobot's RTC call: `policy.predict_action_chunk(batch,
  inference_delay=d, prev_chunk_left_over=left_over)`, `left_over` the not yet executed rest of the
  previous chunk (normalised, as LeRobot's action queue keeps it) and d the control periods that pass
  whole before the chunk arrives. The period in which it arrives switches to the new chunk's own target
  at the arrival's physics step, so a 16 ms and a 90 ms planner do not look alike; for a latency of
  whole periods, d is RTC's delay ceil(L / period).
- A policy whose `predict_action_chunk` takes `executed_states` (CAPE's: its context is a history of one
  state per control period) is also given the normalised states observed at the periods between its
  previous call and this one, which a robot loop logs and RTC does not pass on; with a latency of 0 the
  episode is then the synchronous rollout's.
- A chunk that runs out before the next one arrives leaves its last target in force (as LeRobot's robot
  keeps its last action); that time counts as held, like the time before the first chunk.
- One call at a time. Observations come once per control period, so the next call starts at the first
  period boundary at which the policy's schedule asks for one (after m periods of its chunk; "mpd" plans
  once) and the previous call has arrived.

Policies without LeRobot's RTC interface run through an adapter, with the same clock:

- Chunked policies (LeRobot's `DiffusionPolicy`, so DP and DP+Guidance, `cape_dp_guidance`): each period's
  observation joins the policy's observation queues, as its `select_action` does; a call returns
  `predict_action_chunk(batch)`, its `n_action_steps` actions from the call's period on. It cannot be told
  a delay, so what LeRobot's RTC action queue does with a chunk that arrives d periods late
  (`ActionQueue._replace_actions_queue` drops its first d actions, which belong to periods already
  executed) happens here by time: target j is period k + j's, and the arm takes the chunk over at its
  arrival's physics step, at the target of that period. It re-plans once `n_action_steps` periods of the
  chunk have passed, as its schedule asks; a chunk that has run out by then (a latency of d periods leaves
  n_action_steps - d of it) holds its last target, counted.
- Waypoint planners (the OMPL rows, `evaluation.classical`): each period's observation is shown to the
  planner (the observed-cloud planner's map grows with it), which says when a plan is due (`replan_due`:
  the true-geometry planner once, the observed-cloud planner when there is no path or newly seen points
  touch the rest of the committed one); a call returns the committed prefix (the first d targets, what the
  arm executes until the plan takes effect) followed by a plan from where that prefix leaves the arm
  (`plan_chunk`), one target per period.

L comes from `LatencySettings`: "fixed" (given in control periods, for sweeps), "modelled" (the call's
counted work, `policy.work`, at unit costs calibrated on the machine by `cape-calibrate-latency`:
deterministic, for the tables) or "measured" (the call's wall time, for demonstrations). In the last two
the delay d handed to the planner is estimated before the call, as LeRobot's latency tracker does, from
the episode's earlier calls: the slowest re-plan so far, else the first plan. Each kind of planner has its
own unit costs (`ROW_UNIT_COSTS`): CAPE's network passes and cost evaluations, Diffusion Policy's network
passes (a different U-Net) and cost evaluations, OMPL's validity checks, point distances and IK solves.
OMPL's wall-clock budget per plan (`plan_time_limit_s`) is counted on the modelled clock in "modelled"
mode and not at all in "fixed" mode (its validity-check budget alone bounds the search), so that its plans,
too, are the same on every rerun in both.
"""

from __future__ import annotations

import functools
import inspect
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from lerobot.envs.utils import NEW_ROLLOUT_OPTION, preprocess_observation
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import OBS_IMAGES

from lerobot_cape.constants import ACTION, OBS_STATE
from lerobot_cape.envs.panda_clutter_env import CONTROL_PERIOD
from lerobot_cape.policy import work

LATENCY_MODES = ("fixed", "modelled", "measured")
# 2: the denoising network's passes priced per batch size from a measured table (`network_pass_s`), not linearly.
CALIBRATION_VERSION = 2
# The kinds of planner the executor runs: LeRobot's RTC interface (the cape rows), chunked policies
# without it (DP, DP+Guidance) and waypoint planners (the OMPL rows).
RTC, CHUNKED, WAYPOINT = "rtc", "chunked", "waypoint"
# The unit cost every call pays once, whatever it computes (processors, Python, tensor set-up), per kind.
CALL_OVERHEAD = "call"
CALL_OVERHEADS = {RTC: CALL_OVERHEAD, CHUNKED: "dp_call", WAYPOINT: "ompl_call"}
_SHARED_COST_ITEMS = ("cost_gradients", "nearest_queries", "nearest_points")
# The unit costs of the cape rows (CAPE, MPD, MPD+Refine, CAPE (paper)). Their network passes are priced by the
# calibration's `network_pass_s` table, the measured seconds of one pass at each batch size: on a CPU a pass of
# 64 trajectories costs about 12 times one of 1, not 64 times, so no cost per pass plus cost per row fits both.
UNIT_COSTS = (CALL_OVERHEAD, *_SHARED_COST_ITEMS, "arm_predictions")
NETWORK_PASS_TABLE = "network_pass_s"
_TABLE_PRICED = ("network_calls", "network_rows")  # counted for the reports; priced per batch size instead
# Every row's: a calibration holds those of the kinds it timed, and a row runs only with all of its kind's.
ROW_UNIT_COSTS: dict[str, tuple[str, ...]] = {
    RTC: UNIT_COSTS,
    CHUNKED: (CALL_OVERHEADS[CHUNKED], "dp_network_calls", "dp_network_waypoints", *_SHARED_COST_ITEMS),
    WAYPOINT: (CALL_OVERHEADS[WAYPOINT], "geometry_checks", "cloud_checks", "point_distances", "ik_solves"),
}
ALL_UNIT_COSTS = tuple(dict.fromkeys(item for costs in ROW_UNIT_COSTS.values() for item in costs))
_LATENCY_KEYS = ("mode", "periods", "calibration")


def _require_finite_non_negative(name: str, value) -> float:
    valid = isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)
    if not (valid and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class LatencyModel:
    """Seconds a planning call takes on the calibrated machine: `call` + sum over work items of count * unit cost.

    `calibration` is the file's content (unit costs, the fit's quality, the machine), written into results.
    """

    unit_costs: dict[str, float]
    calibration: dict = field(default_factory=dict)
    network_pass_s: dict[int, float] = field(default_factory=dict)  # batch size -> seconds of one pass

    def seconds(self, counts: dict[str, int], kind: str = RTC) -> float:
        """A call's seconds: its kind's overhead and its counted work (every counted item needs a unit cost,
        every batch size of the network's passes the table)."""
        priced = {item: n for item, n in counts.items()
                  if n and item not in _TABLE_PRICED and not item.startswith(work.NETWORK_PASSES_AT)}
        uncosted = [item for item in priced if item not in self.unit_costs]
        if uncosted:
            raise ValueError(f"latency.calibration: unit_costs: expected a unit cost for every counted work "
                             f"item, got none for {uncosted} (recalibrate with cape-calibrate-latency)")
        return self.unit_costs[CALL_OVERHEADS[kind]] + self.network_seconds(counts) + sum(
            self.unit_costs[item] * n for item, n in priced.items())

    def network_seconds(self, counts: dict[str, int]) -> float:
        """The seconds of the network's passes among `counts`, each at its batch size's."""
        passes = {int(item[len(work.NETWORK_PASSES_AT):]): n for item, n in counts.items()
                  if item.startswith(work.NETWORK_PASSES_AT) and n}
        if counts.get("network_calls") and sum(passes.values()) != counts["network_calls"]:
            raise ValueError(f"counts: expected the network's passes by batch size ({work.NETWORK_PASSES_AT}<B>) "
                             f"for its {counts['network_calls']} passes, got {passes} (work counted before they "
                             f"were kept)")
        return sum(n * self.pass_seconds(batch) for batch, n in passes.items())

    def pass_seconds(self, batch: int) -> float:
        """One network pass at `batch`: the table's, linear between its measured sizes and past the largest."""
        table = self.network_pass_s
        if not table:
            raise ValueError(f"latency.calibration: {NETWORK_PASS_TABLE}: expected the network's seconds per pass "
                             f"by batch size, got none (recalibrate with cape-calibrate-latency)")
        sizes = sorted(table)
        if batch < sizes[0] or len(sizes) == 1:
            return table[sizes[0]] * batch / sizes[0]
        if batch > sizes[-1]:
            below, above = sizes[-2:]
            return table[above] + (table[above] - table[below]) / (above - below) * (batch - above)
        return float(np.interp(batch, sizes, [table[size] for size in sizes]))

    def missing(self, kind: str) -> list[str]:
        """The unit costs of `kind`'s planners this calibration lacks (for the cape rows, also the pass table)."""
        missing = [item for item in ROW_UNIT_COSTS[kind] if item not in self.unit_costs]
        return missing + [NETWORK_PASS_TABLE] if kind == RTC and not self.network_pass_s else missing

    def require(self, kind: str, row: str) -> None:
        """Refuses a calibration without every unit cost of `row`'s kind of planner."""
        missing = self.missing(kind)
        if missing:
            raise ValueError(f"latency.calibration: unit_costs: expected every unit cost of {row} "
                             f"{list(ROW_UNIT_COSTS[kind])}, got none for {missing} (time that row with "
                             f"cape-calibrate-latency --methods)")

    @classmethod
    def from_calibration(cls, data: dict, source: str = "calibration") -> LatencyModel:
        """From a calibration's content; a file of another version, or one missing a unit cost, is refused."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: expected a JSON object, got {type(data).__name__}")
        if data.get("version") != CALIBRATION_VERSION:
            raise ValueError(f"{source}: version: expected {CALIBRATION_VERSION}, got {data.get('version')!r} "
                             f"(recalibrate with cape-calibrate-latency)")
        costs = data.get("unit_costs")
        if not isinstance(costs, dict):
            raise ValueError(f"{source}: unit_costs: expected an object of seconds per unit, got {costs!r}")
        # Each kind's costs are all there or none are (a calibration times some rows, not necessarily all).
        partial = {kind: [item for item in items if item not in costs] for kind, items in ROW_UNIT_COSTS.items()}
        if all(partial.values()):
            raise ValueError(f"{source}: unit_costs: expected every unit cost of at least one kind of planner "
                             f"(cape rows: {list(UNIT_COSTS)}), got none for {partial[RTC]}")
        incomplete = {kind: missing for kind, missing in partial.items()
                      if missing and len(missing) < len(ROW_UNIT_COSTS[kind])
                      and set(ROW_UNIT_COSTS[kind]) - set(missing) - set(_SHARED_COST_ITEMS)}
        if incomplete:
            kind, missing = next(iter(incomplete.items()))
            raise ValueError(f"{source}: unit_costs: expected every unit cost {list(ROW_UNIT_COSTS[kind])} of the "
                             f"{kind} planners it times, got none for {missing}")
        unknown = sorted(set(costs) - set(ALL_UNIT_COSTS))
        if unknown:
            raise ValueError(f"{source}: unit_costs: expected only {list(ALL_UNIT_COSTS)}, got {unknown}")
        unit_costs = {item: _require_finite_non_negative(f"{source}: unit_costs.{item}", costs[item])
                      for item in ALL_UNIT_COSTS if item in costs}
        return cls(unit_costs, data, _pass_table(data, source, required=not partial[RTC]))

    @classmethod
    def load(cls, path: str | Path) -> LatencyModel:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"latency.calibration: expected a calibration file (cape-calibrate-latency), got "
                             f"{str(path)!r}, no such file")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: expected a JSON calibration, got unreadable JSON ({error})") from error
        return cls.from_calibration(data, str(path))


def _pass_table(data: dict, source: str, required: bool) -> dict[int, float]:
    """The calibration's `network_pass_s` ({"<batch size>": seconds}) as {int: float}; required with the cape rows'
    unit costs."""
    table = data.get(NETWORK_PASS_TABLE)
    if table is None and not required:
        return {}
    if not isinstance(table, dict) or not table:
        raise ValueError(f"{source}: {NETWORK_PASS_TABLE}: expected the network's seconds per pass by batch size "
                         f"({{\"1\": 0.005, ...}}), got {table!r}")
    parsed = {}
    for size, seconds in table.items():
        if not str(size).isdigit() or int(size) < 1:
            raise ValueError(f"{source}: {NETWORK_PASS_TABLE}: expected batch sizes >= 1, got {size!r}")
        parsed[int(size)] = _require_finite_non_negative(f"{source}: {NETWORK_PASS_TABLE}.{size}", seconds)
    return parsed


@dataclass(frozen=True)
class LatencySettings:
    """How long a planning call takes in simulated time (the `latency` field of cape-reproduce's config).

    mode: "fixed" (`periods` control periods, 0.1 s each; fractions allowed), "modelled" (the call's work at
        the unit costs of the `calibration` file) or "measured" (wall clock).
    """

    mode: str
    periods: float | None = None
    calibration: str | None = None
    model: LatencyModel | None = field(default=None, compare=False, repr=False)

    @classmethod
    def from_config(cls, config: dict) -> LatencySettings:
        if not isinstance(config, dict):
            raise ValueError(f"latency: expected an object {{mode, periods, calibration}}, got {config!r}")
        unknown = sorted(set(config) - set(_LATENCY_KEYS))
        if unknown:
            raise ValueError(f"latency: expected keys among {list(_LATENCY_KEYS)}, got {unknown}")
        mode = config.get("mode")
        if mode not in LATENCY_MODES:
            raise ValueError(f"latency.mode: expected one of {list(LATENCY_MODES)}, got {mode!r}")
        periods, calibration = config.get("periods"), config.get("calibration")
        if mode == "fixed":
            if periods is None:
                raise ValueError("latency.periods: expected a number of control periods >= 0 for mode 'fixed', "
                                 "got none")
            periods = _require_finite_non_negative("latency.periods", periods)
        elif periods is not None:
            raise ValueError(f"latency.periods: expected none for mode {mode!r} (only 'fixed' takes it), got "
                             f"{periods!r}")
        model = None
        if mode == "modelled":
            if calibration is None:
                raise ValueError("latency.calibration: expected a calibration file for mode 'modelled', got none")
            model = LatencyModel.load(calibration)
        elif calibration is not None:
            raise ValueError(f"latency.calibration: expected none for mode {mode!r} (only 'modelled' takes it), "
                             f"got {calibration!r}")
        return cls(mode, periods, None if calibration is None else str(calibration), model)

    def require_planners(self, planners) -> None:
        """Refuses, before anything runs, a calibration without every unit cost of one of these rows'
        planners (`planner` settings; what `planner_kind` finds on their loaded policies)."""
        if self.model is None:
            return
        for planner in dict.fromkeys(planners):
            self.model.require(planner_kind_of(planner), f"planner {planner!r}")

    def describe(self) -> dict:
        """What ran, for results: the settings and, when modelled, the calibration used."""
        described = {"mode": self.mode, "periods": self.periods, "calibration": self.calibration}
        if self.model is not None:
            described["calibration_content"] = self.model.calibration
        return described


@dataclass(frozen=True)
class PlannerCall:
    """One planning call: made at the start of `period`, taking over at physics step `takeover_step`
    (counted from the episode's start), `latency_s` after it was made; `targets` its chunk (T, 9) in world
    units, target j for control period `origin` + j. `delay`: the periods the planner was told pass before
    its plan takes effect (RTC's inference_delay; the committed prefix of a waypoint planner); a chunked
    policy is told nothing, and its `delay` is the whole periods of its chunk dropped, as LeRobot's action
    queue drops them. `kind`: the planner's kind (RTC, CHUNKED, WAYPOINT), whose unit costs it is charged."""

    period: int
    delay: int
    latency_s: float
    takeover_step: int
    work: dict[str, int]
    origin: int
    targets: np.ndarray = field(repr=False)
    kind: str = RTC


@dataclass
class RealTimeEpisode:
    """What the executor did in one episode.

    `segments`: per executed control period, the targets it tracked as (first physics step, 9-D target or
    None for a hold). `held_s`: seconds with no new target (before the first chunk, after a chunk ran out).
    `time_to_goal_s`: simulated seconds to success, None when the episode did not succeed. `rewards`,
    `successes`, `dones`: per period, what the env reported (for `lerobot-eval`'s rollout data).
    """

    calls: list[PlannerCall] = field(default_factory=list)
    segments: list[list[tuple[int, np.ndarray | None]]] = field(default_factory=list)
    held_s: float = 0.0
    outcome: str = "running"
    time_to_goal_s: float | None = None
    rewards: list[float] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)  # per period, the target its env step ended on

    @property
    def mean_latency_s(self) -> float | None:
        return float(np.mean([c.latency_s for c in self.calls])) if self.calls else None

    def rollout_data(self) -> dict:
        """What `lerobot_eval.rollout` returns for a one-env batch: (1, periods, ...) actions, rewards, successes
        and cumulative dones (the last period's done: the episode ended there, or at the horizon)."""
        periods = len(self.actions)
        return {ACTION: torch.as_tensor(np.array(self.actions, dtype=np.float32))[None],
                "reward": torch.as_tensor(np.array(self.rewards, dtype=np.float32))[None],
                "success": torch.as_tensor(self.successes, dtype=torch.bool)[None],
                "done": (torch.arange(periods) == periods - 1)[None]}

    def record_fields(self, settings: LatencySettings) -> dict:
        """The latency fields of an episode record (`runner.EpisodeRecord`)."""
        return {"latency_mode": settings.mode, "latency_s": [c.latency_s for c in self.calls],
                "mean_latency_s": self.mean_latency_s, "held_s": self.held_s, "latency_periods": settings.periods}


def planner_kind_of(planner: str) -> str:
    """The kind of planner (whose unit costs it is charged) of a row's `planner` setting."""
    from lerobot_cape.evaluation.classical import CLASSICAL_PLANNERS
    from lerobot_cape.evaluation.methods import DIFFUSION_POLICY_PLANNERS

    return WAYPOINT if planner in CLASSICAL_PLANNERS else CHUNKED if planner in DIFFUSION_POLICY_PLANNERS else RTC


def replan_interval(policy) -> int | None:
    """Control periods of a chunk executed before the policy asks for the next (None: it plans once): the
    policy's own `replan_period()` where it has one (CAPE's schedule can follow the cloud), else its m or
    n_action_steps."""
    config = policy.config
    if getattr(config, "planner", None) == "mpd":
        return None
    if callable(getattr(policy, "replan_period", None)):
        return int(policy.replan_period())
    for name in ("m", "n_action_steps"):
        value = getattr(config, name, None)
        if value is not None:
            return int(value)
    raise ValueError(f"policy: expected a config with a re-planning schedule (m or n_action_steps), got "
                     f"{type(config).__name__}")


def _supports_rtc(policy) -> bool:
    supports = getattr(policy, "supports_rtc", None)
    try:
        inspect.signature(policy.predict_action_chunk).bind({}, inference_delay=0, prev_chunk_left_over=None)
        return bool(callable(supports) and supports())
    except (AttributeError, TypeError, ValueError):
        return False


def require_rtc_policy(policy) -> None:
    """The call shape of LeRobot's `supports_rtc_inference`, which the executor relies on."""
    if not _supports_rtc(policy):
        raise ValueError(f"policy: expected a policy with LeRobot's real-time chunking interface (supports_rtc() "
                         f"and predict_action_chunk(batch, inference_delay, prev_chunk_left_over)), got "
                         f"{type(policy).__name__}")


def planner_kind(policy) -> str:
    """How the executor runs `policy` (see the module docstring); a policy it cannot run is refused."""
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    if _supports_rtc(policy):
        return RTC
    if isinstance(policy, DiffusionPolicy):
        return CHUNKED
    if all(callable(getattr(policy, name, None)) for name in ("observe", "replan_due", "plan_chunk")):
        return WAYPOINT
    raise ValueError(f"policy: expected a policy with LeRobot's real-time chunking interface (supports_rtc() "
                     f"and predict_action_chunk(batch, inference_delay, prev_chunk_left_over)), LeRobot's "
                     f"DiffusionPolicy, or a waypoint planner (observe, replan_due, plan_chunk), got "
                     f"{type(policy).__name__}")


@dataclass
class _Chunk:
    """A planner's chunk: its targets in world units and as the policy returned them, target j for period
    `origin` + j."""

    origin: int
    targets: np.ndarray  # (T, 9) world
    normalised: torch.Tensor  # (T, 9)

    def target(self, period: int) -> tuple[np.ndarray, bool]:
        """The target of `period` and whether the chunk has run out there (its last target held)."""
        index = period - self.origin
        return self.targets[min(index, len(self.targets) - 1)], index >= len(self.targets)

    def left_over(self, period: int) -> torch.Tensor:
        """The not yet executed rest from `period` on; past its end, its last target (which the arm holds)."""
        return self.normalised[min(period - self.origin, len(self.normalised) - 1):]


class RealTimeExecutor:
    """Runs episodes of a policy on a `panda_clutter` env (a one-env vector env, as `lerobot_eval.rollout`
    gets) with planning time charged as `settings` says (see the module docstring)."""

    def __init__(self, settings: LatencySettings):
        self.settings = settings

    def run_episode(
        self, env, policy, env_preprocessor, env_postprocessor, preprocessor, postprocessor, seed: int,
        on_reset: Callable | None = None, after_env_update: Callable | None = None,
        after_plan: Callable | None = None,
    ) -> RealTimeEpisode:
        """One episode from `env.reset(seed=[seed])` until it terminates, truncates or reaches the env's
        horizon. `on_reset(env, observation, info)`, `after_env_update(env)` and `after_plan(policy)` are
        the runner's hooks (scene set-up, video frames, recorded plans)."""
        kind = planner_kind(policy)
        if self.settings.model is not None:
            self.settings.model.require(kind, type(policy).__name__)
        logs_states = kind == RTC and "executed_states" in inspect.signature(policy.predict_action_chunk).parameters
        policy.reset()
        observation, info = env.reset(seed=[seed], options={NEW_ROLLOUT_OPTION: True})
        if on_reset is not None:
            on_reset(env, observation, info)
        if after_env_update is not None:
            after_env_update(env)
        substeps = int(round(CONTROL_PERIOD / float(env.call("model")[0].opt.timestep)))
        max_periods = int(env.call("_max_episode_steps")[0])
        episode = RealTimeEpisode()
        committed: _Chunk | None = None
        pending: tuple[int, _Chunk] | None = None  # (takeover physics step, chunk)
        next_call: int | None = 0
        processors = (env_preprocessor, env_postprocessor, preprocessor, postprocessor)
        observed: list[torch.Tensor] = []  # normalised states of the periods since the last call, this one last
        for period in range(max_periods):
            start = period * substeps
            batch = None
            if kind != RTC:  # the adapters see every period's observation (observation queues, the map)
                batch = _policy_batch(env, observation, env_preprocessor, preprocessor)
                index = None if committed is None else period - committed.origin
                # While a call is in flight the planner's own chunk is already the pending one.
                _observe(policy, kind, batch, None if pending is not None else index)
                if kind == WAYPOINT:
                    next_call = period if pending is None and policy.replan_due(index) else period + 1
            if pending is None and next_call is not None and period >= next_call:
                executed = torch.cat(observed, dim=1)[:, :-1] if episode.calls and observed else None
                pending = self._plan(env, policy, kind, observation, batch, period, committed, substeps, episode,
                                     processors, executed)
                observed = []
                if after_plan is not None:
                    after_plan(policy)
            # (first physics step, target or None to hold, whether that target is a run-out chunk's last)
            segments = [(0, *committed.target(period)) if committed is not None else (0, None, False)]
            if pending is not None and pending[0] < start + substeps:
                takeover, committed = pending
                pending = None
                arrival_period = -(-takeover // substeps)  # the first boundary at or after the arrival
                if kind != WAYPOINT:  # the interval the policy asks for after this plan
                    interval = replan_interval(policy)
                    next_call = None if interval is None else max(committed.origin + interval, arrival_period)
                segments.append((takeover - start, *committed.target(period)))
                if takeover == start:
                    segments = segments[1:]
            observation, info = self._execute(env, segments, substeps, episode)
            if logs_states:
                observed.append(_policy_batch(env, observation, env_preprocessor, preprocessor)[OBS_STATE][:, None])
            if after_env_update is not None:
                after_env_update(env)
            outcome = info["final_info"]["outcome"][0] if "final_info" in info else info["outcome"][0]
            if outcome != "running":
                episode.outcome = str(outcome)
                if outcome == "success":
                    episode.time_to_goal_s = (period + 1) * CONTROL_PERIOD
                break
        return episode

    def _plan(self, env, policy, kind: str, observation, batch: dict | None, period: int, committed: _Chunk | None,
              substeps: int, episode: RealTimeEpisode, processors: tuple, executed_states: torch.Tensor | None):
        """One planner call at the start of `period`: (its takeover physics step, its chunk).

        `batch`: the period's observation as the policy takes it, None to build it here (inside the call,
        as RTC's engine preprocesses in its inference thread). `executed_states` (1, k, 9): the normalised
        states of the k periods between the previous call and this one, passed on where not None."""
        env_preprocessor, env_postprocessor, preprocessor, postprocessor = processors
        if committed is None:
            delay, left_over = 0, None
        else:
            # A chunk of T targets takes a delay below T (the contract of `predict_action_chunk`).
            delay = min(self._expected_delay(episode, substeps), len(committed.targets) - 1)
            left_over = committed.left_over(period)
        history = {} if executed_states is None else {"executed_states": executed_states}
        began, counted = time.perf_counter(), work.snapshot()
        if kind == WAYPOINT:
            policy.planning_clock = self._planning_clock(counted, kind)
        if batch is None:
            batch = _policy_batch(env, observation, env_preprocessor, preprocessor)
        with torch.inference_mode():
            if kind == RTC:
                normalised = policy.predict_action_chunk(batch, inference_delay=delay, prev_chunk_left_over=left_over,
                                                         **history)
            elif kind == CHUNKED:  # as select_action calls it: without the batch's (empty) action
                normalised = policy.predict_action_chunk({k: v for k, v in batch.items() if k != ACTION})
            else:
                index = None if committed is None else period - committed.origin
                normalised = torch.as_tensor(policy.plan_chunk(batch, index, delay), dtype=torch.float32)[None]
            world = env_postprocessor({ACTION: postprocessor(normalised)})[ACTION]
        wall, counts = time.perf_counter() - began, work.since(counted)
        latency = self._latency(wall, counts, kind)
        takeover = period * substeps + _physics_steps(latency, substeps)
        # Nothing was committed: the arm held where the plan starts, so the plan starts when it arrives.
        origin = period if committed is not None else takeover // substeps
        if kind == CHUNKED:
            delay = takeover // substeps - origin  # the chunk's targets whose periods pass before it arrives
        chunk = _Chunk(origin, world[0].detach().cpu().numpy().astype(np.float64), normalised[0].detach().clone())
        episode.calls.append(PlannerCall(period, delay, latency, takeover, counts, origin, chunk.targets, kind))
        return takeover, chunk

    def _planning_clock(self, counted: dict[str, int], kind: str) -> Callable[[], float]:
        """What a waypoint planner's time budget counts on: the modelled seconds of the call so far ("modelled"),
        a clock that stands still ("fixed": the call takes the given latency whatever it does, so its search is
        bounded by its count budget alone, not by the machine), or the wall ("measured")."""
        if self.settings.mode == "fixed":
            return lambda: 0.0
        if self.settings.mode != "modelled":
            return time.perf_counter
        model = self.settings.model
        return lambda: model.seconds(work.since(counted), kind)

    def _expected_delay(self, episode: RealTimeEpisode, substeps: int) -> int:
        if self.settings.mode == "fixed":
            return _physics_steps(self.settings.periods * CONTROL_PERIOD, substeps) // substeps
        replans = [c.latency_s for c in episode.calls[1:]] or [c.latency_s for c in episode.calls]
        return _physics_steps(max(replans), substeps) // substeps if replans else 0

    def _latency(self, wall: float, counts: dict[str, int], kind: str = RTC) -> float:
        if self.settings.mode == "fixed":
            return self.settings.periods * CONTROL_PERIOD
        if self.settings.mode == "modelled":
            return self.settings.model.seconds(counts, kind)
        return wall

    @staticmethod
    def _execute(env, segments: list, substeps: int, episode: RealTimeEpisode):
        """Steps the env through one control period of `segments`; holds (None) the env counts itself."""
        timestep = CONTROL_PERIOD / substeps
        ends = [begin for begin, _, _ in segments[1:]] + [substeps]
        for (begin, _, ran_out), end in zip(segments, ends, strict=True):
            episode.held_s += (end - begin) * timestep if ran_out else 0.0
        episode.segments.append([(begin, None if target is None else target.copy()) for begin, target, _ in segments])
        final = segments[-1][1]
        if len(segments) == 2:
            env.call("take_over_at", segments[1][0], segments[0][1])
        elif final is None:
            env.call("take_over_at", substeps, None)
            final = np.asarray(env.call("_tcp_pose")[0], dtype=np.float32)  # held all period: any valid pose
        action = np.asarray(final, dtype=np.float32)[None]
        observation, reward, _, _, info = env.step(action)
        if "held_s" in info:
            episode.held_s += float(np.asarray(info["held_s"]).reshape(-1)[0])
        episode.actions.append(action[0])
        episode.rewards.append(float(np.asarray(reward).reshape(-1)[0]))
        final_info = info.get("final_info", info)
        episode.successes.append(bool(np.asarray(final_info.get("is_success", False)).reshape(-1)[0]))
        return observation, info


def _observe(policy, kind: str, batch: dict, index: int | None) -> None:
    """Shows a chunked policy or a waypoint planner one period's observation (`index`: the committed chunk's
    target the arm tracks now, None before the first)."""
    if kind == WAYPOINT:
        policy.observe(batch, index)
        return
    # As DiffusionPolicy.select_action fills its observation queues (its chunk is sampled from them).
    batch = {key: value for key, value in batch.items() if key != ACTION}
    if hasattr(policy, "observe_obstacles"):  # DP+Guidance reads each period's cloud for moving points
        policy.observe_obstacles(batch)
    if policy.config.image_features:
        batch[OBS_IMAGES] = torch.stack([batch[key] for key in policy.config.image_features], dim=-4)
    policy._queues = populate_queues(policy._queues, batch)


def _policy_batch(env, observation, env_preprocessor, preprocessor) -> dict:
    """An env observation as the policy takes it, through the processors as `lerobot_eval.rollout` runs them."""
    batch = preprocess_observation(observation)
    batch["task"] = list(env.call("task_description"))
    return preprocessor(env_preprocessor(batch))


def _physics_steps(seconds: float, substeps: int) -> int:
    """Physics steps from a call's start to its takeover: the first step at or after `seconds`."""
    timestep = CONTROL_PERIOD / substeps
    return max(0, math.ceil(seconds / timestep - 1e-9))



# `lerobot-eval --env.type=panda_clutter --env.latency_mode=...`: the env config marks its vector env with the
# settings (`ENV_ATTRIBUTE`) and replaces `lerobot_eval.rollout`, which `eval_policy` looks up at each call,
# by `latency_charged_rollout`: for a marked env it runs this executor's episode and returns the same rollout
# data; for any other env it is LeRobot's rollout, untouched.
ENV_ATTRIBUTE = "cape_latency"


def install_lerobot_eval_latency(env, settings: LatencySettings) -> None:
    """Marks `env` to be run by the executor under `settings` in `lerobot-eval` (see above)."""
    from lerobot.scripts import lerobot_eval

    if not getattr(lerobot_eval.rollout, "_cape_latency", False):
        lerobot_eval.rollout = latency_charged_rollout(lerobot_eval.rollout)
    setattr(env, ENV_ATTRIBUTE, settings)


def latency_charged_rollout(original: Callable) -> Callable:
    """`lerobot_eval.rollout` that runs an env marked by `install_lerobot_eval_latency` through the executor."""
    signature = inspect.signature(original)

    @functools.wraps(original)
    def rollout(*args, **kwargs):
        arguments = signature.bind(*args, **kwargs)
        arguments.apply_defaults()
        given = arguments.arguments
        env = given["env"]
        settings = getattr(env, ENV_ATTRIBUTE, None)
        if settings is None:
            return original(*args, **kwargs)
        if given["return_observations"] or given["recording_dir"] is not None:
            raise ValueError("env.latency_mode: expected an evaluation without recorded observations or "
                             "datasets (eval.recording false), got a request for them")
        if env.num_envs != 1:
            raise ValueError(f"eval.batch_size: expected 1 with env.latency_mode (one episode at a time), got "
                             f"{env.num_envs}")
        seeds = given["seeds"]
        episode = RealTimeExecutor(settings).run_episode(
            env, given["policy"], given["env_preprocessor"], given["env_postprocessor"], given["preprocessor"],
            given["postprocessor"], None if seeds is None else seeds[0],
            after_env_update=given["render_callback"], after_plan=given["predicted_latents_callback"])
        logging.info("latency-charged episode (seed %s, %s): %s, %d planner calls, mean latency %s s, held %.3f s",
                     None if seeds is None else seeds[0], settings.mode, episode.outcome, len(episode.calls),
                     episode.mean_latency_s, episode.held_s)
        return episode.rollout_data()

    rollout._cape_latency = True
    return rollout
