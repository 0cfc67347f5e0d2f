"""Mission analysis for `gcs report` and `gcs trials`: the run data every analyser receives, and the registry.

An analyser for mission kind K is a function ``analyse(run: RunData, out_dir: Path) -> (metrics,
figures)``: metrics is a JSON-ready dict merged into metrics.json, figures a list of
``(file name, caption)`` of PNGs it wrote into out_dir. Register it in ANALYSERS as
"module:function"; the module's KEY_METRICS tuple names its key metrics (report.md's table). A module
that cannot be imported falls back to the generic analysis. A run's kind comes from its recorded world
kind (sim_metrics.json / the batch metrics.json ``world_kind``, else the scenario's ``[world] kind``)
through WORLD_KINDS.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# mission kind -> "module:function"
ANALYSERS: dict[str, str] = {
    "flock": "gcs.analysis.flocking:analyse",
    "race": "gcs.analysis.racing:analyse",
    "formation": "gcs.analysis.formation:analyse",
    "generic": "gcs.analysis.common:analyse",
}
# world kind (simulator/worlds, World.kind) -> mission kind; any other world is "generic"
WORLD_KINDS: dict[str, str] = {"leader": "flock", "rings": "race", "grid": "formation"}


def mission_kind(world_kind: str | None) -> str:
    """The mission kind (an ANALYSERS key) of a run or scenario with this world kind."""
    return WORLD_KINDS.get(world_kind or "", "generic")


@dataclass
class RunData:
    """One run, SITL or batch, on a common time grid (sim seconds, NED metres, m/s)."""

    run_dir: Path
    source: str  # "sitl" | "batch"
    kind: str  # "flock" | "race" | "formation" | "generic"
    scenario: str  # scenario name ("" unknown)
    times: np.ndarray  # (k,)
    pos: np.ndarray  # (k, n, 3) true positions (telemetry when no truth was recorded)
    vel: np.ndarray  # (k, n, 3)
    world: dict[str, np.ndarray] = field(default_factory=dict)  # world truth, e.g. leader_state (k, 9)
    ctrl: dict[str, np.ndarray] = field(default_factory=dict)  # controller metric -> (k, n), NaN = missing
    meta: dict[str, Any] = field(default_factory=dict)  # n_drones, dropout, range_m, params, sim_metrics, bus
    t0: float = 0.0  # mission start (sim s)
    notes: list[str] = field(default_factory=list)  # what was missing / degraded
    flown: Any = None  # the fleet.scenario.Scenario the run flew (None: unknown)

    @property
    def n_drones(self) -> int:
        return int(self.pos.shape[1])
