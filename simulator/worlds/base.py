"""World interface: what a world adds to the bare physics (leader, rings, obstacles, wind).

A world is ground truth: it lives in the simulator and reaches companions only through sensor
readings that the MAVLink adapter encodes. Frames: world NED, metres, simulation seconds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from swarm_wire.schema import Field, ScenarioError, validate_section


def check_wind(config: Mapping[str, Any], where: str = "world") -> None:
    """A world table's optional [wind] table, checked as Simulation will read it (WindConfig)."""
    from simulator.physics.wind import WindConfig

    wind = config.get("wind")
    if wind is None:
        return
    try:
        WindConfig.from_dict(dict(wind))
    except (TypeError, ValueError) as e:
        raise ScenarioError(f"{where}.wind: {e}") from None


def validate_empty_config(config: Mapping[str, Any], where: str = "world") -> dict[str, Any]:
    """The empty world has no keys but `kind` and an optional wind table."""
    out = validate_section(config, {"kind": Field("str", "empty", choices=("empty",)),
                                    "wind": Field("table", None)}, where)
    if out["wind"] is None:
        del out["wind"]
    check_wind(out, where)
    return out


@dataclass
class Spawn:
    pos_ned_m: np.ndarray  # (n, 3)
    yaw_rad: np.ndarray  # (n,)
    vel_ned_mps: np.ndarray  # (n, 3); non-zero only for worlds that start drones in flight


@dataclass
class WorldHits:
    """Drones that touched world geometry this step, with a reason per hit drone."""

    hit: np.ndarray  # (n,) bool
    reasons: dict[int, str] = field(default_factory=dict)


class World:
    """Base world: open sky over flat ground at z_ned = 0, no sensors."""

    kind: ClassVar[str] = "empty"

    def __init__(self, config: Mapping[str, Any], n: int, seed: int) -> None:
        self.config = dict(config)
        self.n = n
        self.seed = seed

    def spawn(self, rng: np.random.Generator) -> Spawn:
        """Default: a grid on the ground, 3 m apart."""
        side = int(np.ceil(np.sqrt(self.n)))
        idx = np.arange(self.n)
        pos = np.stack([(idx // side) * 3.0, (idx % side) * 3.0, np.zeros(self.n)], axis=1)
        return Spawn(pos, np.zeros(self.n), np.zeros((self.n, 3)))

    def step(self, t_s: float, dt_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray) -> None:
        """Advance world state (leader, race progress) to t_s, given the drones' true state."""

    def sensors(
        self, t_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, rng: np.random.Generator
    ) -> dict[str, dict[int, np.ndarray]]:
        """Sensor readings by kind and drone index (kinds listed in fleet/controllers/base.py)."""
        return {}

    def on_mission_start(self, t_s: float) -> None:
        """The runner calls this once when the mission starts (all drones entering OFFBOARD), with
        the sim time; e.g. the ring world starts its race clock. Default: nothing."""

    def hits(self, pos_ned_m: np.ndarray, prev_pos_ned_m: np.ndarray, radius_m: float) -> WorldHits:
        """Drones whose body touched world geometry (obstacles, ring frames) during the last step."""
        return WorldHits(np.zeros(self.n, dtype=bool))

    def truth(self) -> dict[str, np.ndarray]:
        """Ground truth for recording and metrics (leader state, ring progress, ...)."""
        return {}

    def metrics(self) -> dict[str, Any]:
        return {}
