"""`consensus`: formation slots around the swarm centroid, agreed over the neighbour bus.

Each drone estimates the centroid from itself and its fresh neighbours (positions minus their
slots), then flies to centroid + its own slot with a PD law. The slots are on a ring of radius
`radius_m`, on a grid of that spacing (`layout = "grid"`) or on a line; the ring is widened so
that neighbouring slots are at least `min_spacing_m` apart (3 m: a 50-drone ring of radius 4 m
would put slots 0.5 m apart, closer than two drone bodies). The centroid estimate is the consensus
quantity; with all-to-all links it is exact, with partial links it converges as the graph allows.

Which drone takes which slot (docs/consensus.md): an assignment that minimises the summed squared
distance from the start layout to the slots (scipy.optimize.linear_sum_assignment), computed once
when the controller is built from what every drone knows identically: the swarm size, these
parameters and the default spawn (the empty world's ground grid, `spawn_spacing_m` = 3 m apart,
drone i at row i // side, column i % side; takeoff lifts it unchanged). No message is needed and
no measurement noise or radio loss can make two drones disagree. The cost is translation invariant,
so where the grid is (and the altitude) does not matter. `assignment = "index"` gives drone i slot
i (the behaviour before, which crosses paths: drones 0 and 4 collided in the README flow).

Why the paths do not cross: for the min-sum-of-squares assignment, straight-line paths flown in
sync (every drone at the same fraction of its path at the same time) keep any two drones at least
min(start spacing, goal spacing) / sqrt(2) apart (Turpin, Michael and Kumar, "CAPT", 2014: a
crossing pair would have a cheaper swap). So the mission starts with a synchronised transfer: from
its position p0 at mission start each drone tracks r(t) = p0 + s(t) (goal - p0) with the same
smoothstep s (0 -> 1 over T; position, velocity and acceleration feed-forward), T from the spawn
layout's longest path and `transfer_speed_mps` (the peak speed on it), so T is the same on every
drone. Then the PD law holds centroid + slot. The shared separation layer
(fleet/control/separation.py, on by default) adds a repulsion from any neighbour closer than
`separation_radius_m` (2 m): a spare, for drones that did not start from the spawn layout.
World NED.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from fleet.control.separation import SeparationParams, separation_fields, separation_for
from fleet.controllers.base import Controller, Neighbour, Observation, Setpoint, VehicleInfo, register
from fleet.controllers.hover import pd_setpoint
from fleet.scenario import controller_params, register_controller_schema
from swarm_wire.schema import Field

SCENARIO_SCHEMA = {
    "radius_m": Field("float", 4.0, 0.5, 500.0, doc="ring radius / grid and line spacing of the slots (m)"),
    "layout": Field("str", "ring", choices=("ring", "grid", "line")),
    "min_spacing_m": Field("float", 3.0, 0.0, 100.0, doc="slots at least this far apart (widens the ring) (m)"),
    "assignment": Field("str", "spawn", choices=("spawn", "index"),
                        doc="slot of each drone: optimal from the default spawn grid, or slot i for drone i"),
    "spawn_spacing_m": Field("float", 3.0, 0.1, 100.0, doc="the spawn grid the assignment starts from (m)"),
    "transfer_speed_mps": Field("float", 2.0, 0.0, 50.0,
                                doc="peak speed of the synchronised transfer to the slots (0 = no transfer)"),
    "transfer_min_s": Field("float", 2.0, 0.0, 600.0, doc="shortest transfer (s)"),
    "kp": Field("float", 1.2, 0.0, 50.0),
    "kd": Field("float", 2.0, 0.0, 50.0),
    "max_tilt_deg": Field("float", 25.0, 1.0, 80.0),
    "altitude_m": Field("float", None, 0.5, 500.0, doc="fixed altitude; default: consensus on altitude too"),
    **separation_fields(default_on=True),
}
register_controller_schema("consensus", SCENARIO_SCHEMA)


def slot_offsets(n: int, radius_m: float, layout: str = "ring", min_spacing_m: float = 0.0) -> np.ndarray:
    """(n, 3) NED offsets of the formation slots, centred on zero, level, indexed by slot.

    Neighbouring slots are at least min_spacing_m apart: the ring radius becomes
    max(radius_m, min_spacing_m / (2 sin(pi / n))), the grid and line spacing max(radius_m, min_spacing_m)."""
    spacing = max(radius_m, min_spacing_m)
    if layout == "grid":  # the default world's spawn pattern, scaled
        return spawn_grid(n, spacing) - spawn_grid(n, spacing).mean(axis=0)
    if layout == "line":
        east = (np.arange(n) - (n - 1) / 2.0) * spacing
        return np.stack([np.zeros(n), east, np.zeros(n)], axis=1)
    if layout != "ring":
        raise ValueError(f"consensus: layout must be 'ring', 'grid' or 'line', got {layout!r}")
    if n < 2:  # one slot: the centre
        return np.zeros((n, 3))
    r = max(radius_m, min_spacing_m / (2.0 * math.sin(math.pi / n)))
    ang = 2 * np.pi * np.arange(n) / n
    return np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros(n)], axis=1)


def spawn_grid(n: int, spacing_m: float = 3.0) -> np.ndarray:
    """(n, 3) the default spawn: the empty world's ground grid (simulator/worlds/base.py World.spawn)."""
    side = int(np.ceil(np.sqrt(n)))
    idx = np.arange(n)
    return np.stack([(idx // side) * spacing_m, (idx % side) * spacing_m, np.zeros(n)], axis=1).astype(float)


def assign_slots(start_ned_m: np.ndarray, slots_ned_m: np.ndarray) -> np.ndarray:
    """(n,) slot index of each drone: the permutation minimising sum |start_i - centroid - slot|^2.

    The start layout is centred first (the cost's argmin does not depend on a translation; centring
    only keeps the numbers small). Deterministic: the same inputs give the same permutation."""
    p = np.asarray(start_ned_m, dtype=float)
    p = p - p.mean(axis=0)
    s = np.asarray(slots_ned_m, dtype=float)
    d = p[:, None, :] - s[None, :, :]
    rows, cols = linear_sum_assignment(np.einsum("ijk,ijk->ij", d, d))
    perm = np.empty(len(p), dtype=np.int64)
    perm[rows] = cols
    return perm


def smoothstep(tau: float) -> tuple[float, float, float]:
    """s, ds/dtau, d2s/dtau2 of 3 tau^2 - 2 tau^3 on [0, 1] (clamped outside)."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    return 3 * tau * tau - 2 * tau ** 3, 6 * tau - 6 * tau * tau, 6 - 12 * tau


def _params(params: Mapping[str, Any]) -> dict[str, Any]:
    return controller_params(params, SCENARIO_SCHEMA)


def _slot_table(n: int, p: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(slots (n, 3), perm (n,)) for validated params: drone i takes slots[perm[i]]. Every drone
    computes the same permutation from the same spawn grid (linear_sum_assignment is
    deterministic), so no message agrees on it."""
    slots = slot_offsets(n, float(p["radius_m"]), str(p["layout"]), float(p["min_spacing_m"]))
    if p["assignment"] == "index":
        return slots, np.arange(n)
    return slots, assign_slots(spawn_grid(n, float(p["spawn_spacing_m"])), slots)  # "spawn" (schema choices)


def drone_slots(n: int, params: Mapping[str, Any]) -> np.ndarray:
    """(n, 3) the slot offset of each drone (row i: drone i) for these consensus params (defaults
    filled): slot_offsets permuted by the assignment. What every drone of the swarm computes."""
    slots, perm = _slot_table(n, _params(params))
    return slots[perm]


@register
class ConsensusController(Controller):
    name = "consensus"
    block_size = 3  # this drone's centroid estimate (NED m)

    def __init__(self, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo,
                 shared: dict[str, Any] | None = None) -> None:
        super().__init__(drone_id, n_drones, params, vehicle, shared)
        p = _params(params)
        start = spawn_grid(n_drones, float(p["spawn_spacing_m"]))
        slots, self.assignment = _slot_table(n_drones, p)  # drone i takes slot assignment[i]
        self.slots = slots[self.assignment]  # row i: drone i's slot
        self.kp = float(p["kp"])
        self.kd = float(p["kd"])
        self.max_tilt_rad = math.radians(float(p["max_tilt_deg"]))
        self.altitude_m = p["altitude_m"]
        self.sep = SeparationParams.from_params(params, default_on=True)
        # the transfer's duration, from the spawn layout (the same on every drone)
        longest = float(np.max(np.linalg.norm(start - start.mean(axis=0) - self.slots, axis=1))) if n_drones else 0.0
        v = float(p["transfer_speed_mps"])
        self.transfer_s = 0.0 if v <= 0 else max(float(p["transfer_min_s"]), 1.5 * longest / v)
        self.centroid = np.full(3, np.nan)
        self._t0: float | None = None
        self._p0 = np.zeros(3)

    def on_mission_start(self, obs: Observation) -> None:
        self._t0 = float(obs.t_s)
        self._p0 = np.asarray(obs.pos_ned_m, dtype=float).copy()

    def update(self, obs: Observation, neighbours: list[Neighbour]) -> Setpoint:
        if self._t0 is None:  # no mission-start hook (a bare controller): the transfer starts now
            self.on_mission_start(obs)
            assert self._t0 is not None  # set by on_mission_start
        own = obs.pos_ned_m - self.slots[self.drone_id]
        # landed and crashed neighbours leave the centroid (the swarm must not follow a wreck);
        # the separation layer below still sees them as obstacles
        ests = [own] + [nb.pos_ned_m - self.slots[nb.drone_id] for nb in neighbours
                        if nb.flying and 0 <= nb.drone_id < self.n_drones and nb.drone_id != self.drone_id
                        and np.all(np.isfinite(nb.pos_ned_m))]
        self.centroid = np.mean(ests, axis=0)
        if self.altitude_m is not None:
            self.centroid[2] = -float(self.altitude_m)
        goal = self.centroid + self.slots[self.drone_id]
        ff = separation_for(obs.t_s, self.drone_id, obs.pos_ned_m, obs.vel_ned_mps, neighbours, self.sep)
        target, target_vel = goal, np.zeros(3)
        if self.transfer_s > 0 and obs.t_s - self._t0 < self.transfer_s:
            s, ds, dds = smoothstep((obs.t_s - self._t0) / self.transfer_s)
            path = goal - self._p0
            target = self._p0 + s * path
            target_vel = (ds / self.transfer_s) * path
            ff = ff + (dds / self.transfer_s ** 2) * path
        return pd_setpoint(obs, target, target_vel, self.kp, self.kd, ff, 0.0, self.vehicle, self.max_tilt_rad)

    def block(self) -> np.ndarray:
        return self.centroid.copy()

    def metrics(self) -> dict[str, float]:
        return {"centroid_n_m": float(self.centroid[0]), "centroid_e_m": float(self.centroid[1])}
