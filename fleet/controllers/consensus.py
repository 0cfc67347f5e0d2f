"""`consensus`: formation offsets around the swarm centroid, agreed over the neighbour bus.

Each drone estimates the centroid from itself and its fresh neighbours (positions minus their
slots), then flies to centroid + its own slot with a PD law. The slot of drone i is on a ring
of radius `radius_m`, or on a grid of that spacing (`layout = "grid"`, the default world's
spawn pattern scaled, so drones spreading from the spawn grid never cross), or on a line. The
centroid estimate is the consensus quantity; with all-to-all links it is exact, with partial
links it converges as the graph allows.
World NED.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from fleet.controllers.base import Controller, Neighbour, Observation, Setpoint, VehicleInfo, register
from fleet.controllers.hover import pd_setpoint
from fleet.scenario import Field, register_controller_schema

SCENARIO_SCHEMA = {
    "radius_m": Field("float", 4.0, 0.5, 500.0, doc="ring radius / line spacing of the slots (m)"),
    "layout": Field("str", "ring", choices=("ring", "grid", "line")),
    "kp": Field("float", 1.2, 0.0, 50.0),
    "kd": Field("float", 2.0, 0.0, 50.0),
    "max_tilt_deg": Field("float", 25.0, 1.0, 80.0),
    "altitude_m": Field("float", None, 0.5, 500.0, doc="fixed altitude; default: consensus on altitude too"),
}
register_controller_schema("consensus", SCENARIO_SCHEMA)


def slot_offsets(n: int, radius_m: float, layout: str = "ring") -> np.ndarray:
    """(n, 3) NED offsets of the formation slots, centred on zero, level."""
    if layout == "grid":  # the default world's spawn pattern, scaled: slots never cross on the way
        side = int(np.ceil(np.sqrt(n)))
        idx = np.arange(n)
        g = np.stack([(idx // side) * radius_m, (idx % side) * radius_m, np.zeros(n)], axis=1)
        return g - g.mean(axis=0)
    if layout == "line":
        east = (np.arange(n) - (n - 1) / 2.0) * radius_m
        return np.stack([np.zeros(n), east, np.zeros(n)], axis=1)
    if layout != "ring":
        raise ValueError(f"consensus: layout must be 'ring', 'grid' or 'line', got {layout!r}")
    ang = 2 * np.pi * np.arange(n) / n
    return np.stack([radius_m * np.cos(ang), radius_m * np.sin(ang), np.zeros(n)], axis=1)


@register
class ConsensusController(Controller):
    name = "consensus"
    block_size = 3  # this drone's centroid estimate (NED m)

    def __init__(self, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo) -> None:
        super().__init__(drone_id, n_drones, params, vehicle)
        p = {k: f.default for k, f in SCENARIO_SCHEMA.items()} | {k: v for k, v in params.items() if v is not None}
        self.slots = slot_offsets(n_drones, float(p["radius_m"]), str(p["layout"]))
        self.kp = float(p["kp"])
        self.kd = float(p["kd"])
        self.max_tilt_rad = math.radians(float(p["max_tilt_deg"]))
        self.altitude_m = p["altitude_m"]
        self.centroid = np.full(3, np.nan)

    def update(self, obs: Observation, neighbours: list[Neighbour]) -> Setpoint:
        own = obs.pos_ned_m - self.slots[self.drone_id]
        ests = [own] + [nb.pos_ned_m - self.slots[nb.drone_id] for nb in neighbours
                        if 0 <= nb.drone_id < self.n_drones and np.all(np.isfinite(nb.pos_ned_m))]
        self.centroid = np.mean(ests, axis=0)
        if self.altitude_m is not None:
            self.centroid[2] = -float(self.altitude_m)
        target = self.centroid + self.slots[self.drone_id]
        return pd_setpoint(obs, target, np.zeros(3), self.kp, self.kd, np.zeros(3), 0.0, self.vehicle,
                           self.max_tilt_rad)

    def block(self) -> np.ndarray:
        return self.centroid.copy()

    def metrics(self) -> dict[str, float]:
        return {"centroid_n_m": float(self.centroid[0]), "centroid_e_m": float(self.centroid[1])}
