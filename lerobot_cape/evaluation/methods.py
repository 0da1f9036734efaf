"""The methods and the table cells of the paper's simulated comparison (Table I).

Every method is the same `cape` checkpoint with a different `planner` (and, for ablations, other
inference-time settings): the comparison isolates the sampling procedure, as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# Table I's rows, in the paper's order (weakest first).
METHODS: dict[str, dict] = {
    "DP+Guidance": {"planner": "dp_guidance"},
    "MPD": {"planner": "mpd"},
    "MPD+Refine": {"planner": "mpd_refine"},
    "CAPE": {"planner": "cape"},
}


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

# The paper's Table I, SR/CR/NCR per cell in TABLE_CELLS order, and refinement frequency (Hz).
PAPER_TABLE: dict[str, dict] = {
    "DP+Guidance": {"cells": ["0.00/0.00/1.00", "0.11/0.00/0.89", "0.00/0.12/0.88", "0.00/0.19/0.81", "0.00/0.21/0.79"], "hz": None},
    "MPD": {"cells": ["0.38/0.60/0.02", "0.96/0.02/0.02", "0.66/0.33/0.01", "0.59/0.39/0.02", "0.36/0.64/0.00"], "hz": None},
    "MPD+Refine": {"cells": ["0.54/0.40/0.06", "0.97/0.01/0.02", "0.67/0.32/0.01", "0.63/0.34/0.03", "0.50/0.50/0.00"], "hz": 4.35},
    "CAPE": {"cells": ["0.94/0.02/0.04", "0.98/0.02/0.00", "0.82/0.17/0.01", "0.75/0.21/0.04", "0.76/0.24/0.00"], "hz": 16.67},
}


@dataclass(frozen=True)
class Job:
    """A batch of benchmark episodes of one method (with overrides) on one cell."""

    method: str
    task: str
    episodes: tuple[int, ...]
    overrides: dict = field(default_factory=dict)
    study: str = "table"  # "table", "lambda", "m_delta", "chi"
    videos: int = 0  # how many of these episodes to render to mp4
    record_plans: bool = False  # keep every planned trajectory (for the 3-D figure)
    inference: dict = field(default_factory=dict)  # settings shared by every job of the run
    tag: str = ""  # tells apart jobs that differ in nothing above but their episodes (the figure's)

    @property
    def settings(self) -> dict:
        """What the policy runs with: the run's shared settings, then this job's own."""
        return {**self.inference, **self.overrides}

    @property
    def name(self) -> str:
        settings = "_".join(f"{k}{v}" for k, v in sorted(self.settings.items()) if k != "planner")
        return "-".join(p for p in (self.study, self.method.replace("+", "_"), self.task, settings, self.tag) if p)
