"""Consensus formation controller with a Q-learning + B-spline virtual leader (paper 002).

Scenario files: the schema is registered with fleet.scenario at import (`scenario_fields`: the
SCENARIO_SCHEMA Fields, nested tables as flat world_*/planner_*/spline_* keys; see docs/formation.md).

Law (NED, per follower i, the paper's U^P_i):
    U_i = -sum_j a_ij [g1 (P~_i - P~_j) + g2 (V~_i - V~_j)] - a_i0 (g1 P~_i + g2 V~_i) + F_i  (+ a_0 if
    leader_accel_ff), with P~_i = P_i - P_0(t) - offset_i, V~_i = V_i - V_0(t)
and F_i the paper's repulsion (see `repulsion`) from sensed obstacle points and neighbour drones.
|U_i| is limited to accel_max_mps2, then `fleet.control.accel_to_attitude` gives attitude + thrust.

Virtual leader: every drone plans the same leader path at construction from the scenario's prior
map (obstacles with known = true), by seeded Q-learning (deterministic: same map, parameters and
seed -> same table and path) and the B-spline fit; version 0 of the plan departs at t_start_s.
Only the planner drone (`planner_id`, default 0) replans: it adds cells around sensed obstacle points
to its map, and when they block the rest of the path it slows the leader reference to a stop along the
old path (version bump), warm-starts Q-learning from the stop cell with `replan_iters_per_s` x dt
iterations per update() call (deterministic, no thread: the control loop never stalls for a whole
training; 0 = train in one call), then fits a new spline from the held position and bumps the version.
Every drone publishes its current leader reference with the version in its block; a drone that hears
a higher version (directly or relayed) switches to that broadcast reference, extrapolated to its own
time with p + v dt + a dt^2 / 2, and relays it. a_ij = 1 for every neighbour whose message is younger
than stale_s; a_i0 = pinning gain (every drone knows the leader reference, so default 1).

Block layout (BLOCK_SIZE = 18 floats):
    [0] slot index  [1:4] P~_i (m)  [4:7] V~_i (m/s)  [7] plan version  [8] leader reference time t (s)
    [9:12] P_0 (m)  [12:15] V_0 (m/s)  [15:18] A_0 (m/s^2)      (all NED)
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Generator, Mapping
from typing import Any

import numpy as np

from fleet.control.accel_to_attitude import accel_to_attitude
from fleet.control.separation import SeparationParams, separation_fields, separation_for
from fleet.controllers.base import Controller, Neighbour, Observation, Setpoint, VehicleInfo, register
from fleet.planners.bspline import FitReport, LeaderTrajectory, SplineConfig, fit_trajectory
from fleet.planners.qlearning import QLearningConfig, QLearningPlanner, TrainResult
from simulator.worlds.grid import DEFAULT_OFFSETS, GridWorld
from swarm_wire.schema import Field, ScenarioError, validate_section

BLOCK_SIZE = 18

# The controller's params (swarm_wire.schema Fields). Nested tables "world", "planner", "spline" are
# validated by GridWorld, QLearningConfig.from_dict and SplineConfig.from_dict respectively.
F = Field
SCENARIO_SCHEMA: dict[str, Field] = {
    "offsets_ned_m": F("vec3_list", DEFAULT_OFFSETS, -100.0, 100.0, doc="formation slot of drone i (NED m)"),
    "gamma1": F("float_or_floats", 1.0, 0.0, 100.0, doc="position consensus gain gamma_1i (1/s^2)"),
    "gamma2": F("float_or_floats", 2.0, 0.0, 100.0, doc="velocity consensus gain gamma_2i (1/s)"),
    "a_i0": F("float_or_floats", 1.0, 0.0, 10.0, doc="leader pinning gain a_i0 per drone"),
    "stale_s": F("float", 1.0, 0.01, 60.0, doc="neighbour messages older than this are ignored (s)"),
    "kappa_obs": F("float", 4.0, 0.0, 1000.0, doc="obstacle repulsion coefficient kappa_c (m^2/s^2 * m)"),
    "R_s_obs_m": F("float", 1.0, 0.0, 50.0, doc="obstacle safety distance R_s (m)"),
    "R_p_obs_m": F("float", 5.0, 0.1, 100.0, doc="obstacle repulsion range R_p (m)"),
    "kappa_drone": F("float", 1.0, 0.0, 1000.0, doc="inter-drone repulsion coefficient"),
    "R_s_drone_m": F("float", 0.6, 0.0, 50.0, doc="inter-drone safety distance (m)"),
    "R_p_drone_m": F("float", 2.5, 0.1, 100.0, doc="inter-drone repulsion range (m)"),
    "repulsion_form": F("str", "continuous", choices=("continuous", "paper"),
                        doc="'continuous' (zero at R_p) or 'paper' (1/R_p term)"),
    "repulsion_max_mps2": F("float", 10.0, 0.0, 100.0, doc="cap on |F_i| (also used inside R_s) (m/s^2)"),
    "accel_max_mps2": F("float", 8.0, 0.1, 100.0, doc="cap on |U_i| (m/s^2)"),
    "leader_accel_ff": F("bool", False, doc="add the leader acceleration (not in the paper)"),
    "t_start_s": F("float", 5.0, 0.0, 3600.0, doc="sim time at which the leader leaves the start (s)"),
    "mission_delay_s": F("float", -1.0, -1.0, 3600.0, doc="if >= 0: on mission start the leader departs this long "
                         "after it (overrides t_start_s); -1: depart at t_start_s"),
    "yaw_rad": F("float", 0.0, -math.pi, math.pi, doc="yaw setpoint (rad)"),
    "max_tilt_deg": F("float", 35.0, 1.0, 80.0, doc="tilt limit of the accel -> attitude conversion (deg)"),
    "planner_id": F("int", 0, 0, 10000, doc="the drone that replans on newly sensed obstacles"),
    "replan": F("bool", True, doc="enable replanning on the planner drone"),
    "replan_inflate_m": F("float", 7.0, 0.0, 20.0, doc="cells within this of a sensed point become blocked (m)"),
    "replan_min_interval_s": F("float", 3.0, 0.0, 600.0, doc="newly sensed cells are batched for this long (s)"),
    "explained_tol_m": F("float", 0.5, 0.0, 10.0, doc="sensed points this close to a prior-map obstacle are ignored"),
    "replan_iters_per_s": F("float", 3000.0, 0.0, 1e7,
                            doc="Q-learning iterations per second of sim time while replanning (0: all in one call)"),
    "replan_hold_tau_s": F("float", 1.0, 0.1, 60.0, doc="the leader reference slows with this time constant while "
                           "a replan is in progress (s)"),
    # the shared short-range separation layer (fleet/control/separation.py), off by default: the
    # paper's inter-drone repulsion (kappa_drone, R_s/R_p_drone_m) is the law's own
    "separation": F("bool", False, doc="short-range separation layer (fleet/control/separation.py)"),
    **{k: f for k, f in separation_fields(False).items() if k != "separation"},
    "world": F("table", {}, doc="grid world config (GridWorld keys; its `map` is the prior map)"),
    "planner": F("table", {}, doc="Q-learning parameters (QLearningConfig fields)"),
    "spline": F("table", {}, doc="B-spline/timing parameters (SplineConfig fields)"),
}


# Flat scenario keys for the nested tables (fleet.scenario has no nested-table field kind):
# world_<key> -> world[key], planner_<field> -> planner[field], spline_<field> -> spline[field];
# world_generate_<key> -> world["generate"][key].
WORLD_FLAT: dict[str, tuple[str, str]] = {
    "shape_cells": ("floats", "grid cells [n_north, n_east, n_up]"), "cell_m": ("float", "cell edge (m)"),
    "origin_ned_m": ("vec3", "grid corner (NED m)"), "start_cell": ("floats", "start cell [i, j, k]"),
    "goal_cell": ("floats", "goal cell [i, j, k]"), "map": ("str", "prior obstacle map (TOML path or packaged name)"),
    "inflate_m": ("float", "planner inflation (m)"), "generate_seed": ("int", "generated map: seed"),
    "generate_n_columns": ("int", "generated map: columns"), "generate_n_boxes": ("int", "generated map: boxes"),
    "generate_n_spheres": ("int", "generated map: spheres"),
}  # fmt: skip
_INT_WORLD = {"shape_cells", "start_cell", "goal_cell"}


def _unflatten(params: Mapping[str, Any]) -> dict[str, Any]:
    """Fold world_*/planner_*/spline_* keys into the nested tables; None values are dropped."""
    out: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {"world": {}, "planner": {}, "spline": {}}
    for key, v in params.items():
        if v is None:
            continue
        head, _, rest = key.partition("_")
        if key in SCENARIO_SCHEMA:
            out[key] = v
        elif head == "world" and rest in WORLD_FLAT:
            if rest.startswith("generate_"):
                nested["world"].setdefault("generate", {})[rest[9:]] = int(v)
            else:
                nested["world"][rest] = [int(x) for x in v] if rest in _INT_WORLD else v
        elif head in ("planner", "spline") and rest:
            nested[head][rest] = v
        else:
            out[key] = v
    for tab, flat in nested.items():
        if flat:
            merged = dict(out.get(tab) or {})
            if tab == "world" and "generate" in flat and "generate" in merged:
                flat["generate"] = {**dict(merged["generate"]), **flat["generate"]}
            merged.update(flat)
            out[tab] = merged
    offs = out.get("offsets_ned_m")
    if offs is not None and np.asarray(offs, dtype=float).ndim == 1:  # flat [n0, e0, d0, n1, ...]
        a = np.asarray(offs, dtype=float)
        if a.size % 3:
            raise ValueError(f"formation: 'offsets_ned_m' flat list needs 3 numbers per slot, got {a.size}")
        out["offsets_ned_m"] = a.reshape(-1, 3).tolist()
    return out


def scenario_fields() -> dict[str, Field]:
    """The Fields a scenario file's [controller.params] takes: SCENARIO_SCHEMA without the nested
    tables, which come as flat world_*/planner_*/spline_* keys (default None: the table's own
    default). offsets_ned_m is a flat list of 3 numbers per slot; gamma1/gamma2/a_i0 are scalars
    in a scenario file (per-drone lists only in a params dict).
    """
    from dataclasses import MISSING
    from dataclasses import fields as dc_fields

    out: dict[str, Field] = {}
    for key, f in SCENARIO_SCHEMA.items():
        if f.kind == "table":
            continue
        if f.kind == "vec3_list":
            f = Field("floats", [float(x) for row in f.default for x in row], f.min, f.max, doc=f.doc)
        elif f.kind == "float_or_floats":
            f = Field("float", f.default, f.min, f.max, doc=f.doc)
        out[key] = f
    for key, (kind, doc) in WORLD_FLAT.items():
        out[f"world_{key}"] = Field(kind, None, doc=f"prior map: {doc}")
    for prefix, cls in (("planner", QLearningConfig), ("spline", SplineConfig)):
        for dc in dc_fields(cls):
            t = dc.type if isinstance(dc.type, str) else dc.type.__name__
            kind = {"float": "float", "int": "int", "str": "str"}[t]
            dv = None if dc.default is MISSING else dc.default
            choices = ("heuristic", "zero") if dc.name == "init" else None
            out[f"{prefix}_{dc.name}"] = Field(kind, None, choices=choices, doc=f"{prefix}.{dc.name} (default {dv})")
    return out


def _register_schema() -> None:
    try:
        from fleet.scenario import register_controller_schema
    except ImportError:  # pragma: no cover - partial checkout
        return
    register_controller_schema("formation", scenario_fields())


class FormationParamError(ScenarioError):
    """Bad formation parameter; the message names the key."""


def validate_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """Defaults filled in; raises FormationParamError (a ValueError) naming the bad key. Accepts nested
    tables or flat keys. Slots and per-drone gains come back as arrays (offsets_ned_m (k, 3))."""
    out = validate_section(_unflatten(params), SCENARIO_SCHEMA, "controller.params", FormationParamError)
    out["offsets_ned_m"] = np.asarray(out["offsets_ned_m"], dtype=float)
    for key in ("gamma1", "gamma2", "a_i0"):
        if isinstance(out[key], list):
            out[key] = np.asarray(out[key], dtype=float)
    if out["R_p_obs_m"] <= out["R_s_obs_m"] or out["R_p_drone_m"] <= out["R_s_drone_m"]:
        raise FormationParamError("controller.params.R_p_obs_m: R_p must exceed R_s ('R_p_obs_m' > 'R_s_obs_m', "
                                  "'R_p_drone_m' > 'R_s_drone_m')")
    QLearningConfig.from_dict(out["planner"])
    SplineConfig.from_dict(out["spline"])
    return out


def repulsion_magnitude(dist_m: np.ndarray, kappa: float, r_s: float, r_p: float, form: str = "continuous",
                        f_max: float = np.inf) -> np.ndarray:  # fmt: skip
    """|F_{i,c}| (m/s^2) of the paper's potential at distance(s) R (m); 0 for R >= R_p.

    paper:      kappa (1/(R-R_s) - 1/R_p) / (R-R_s)^2          for R_s < R < R_p
    continuous: kappa (1/(R-R_s) - 1/(R_p-R_s)) / (R-R_s)^2    (vanishes at R_p: no jump)
    Inside R_s (where the paper's F is 0 or undefined) and near it the magnitude is capped at f_max.
    """
    d = np.asarray(dist_m, dtype=float)
    x = np.maximum(d - r_s, 1e-9)
    ref = r_p if form == "paper" else (r_p - r_s)
    mag = kappa * (1.0 / x - 1.0 / ref) / x**2
    mag = np.where(d >= r_p, 0.0, np.maximum(mag, 0.0))
    return np.minimum(mag, f_max)


def repulsion(p_ned_m: np.ndarray, points_ned_m: np.ndarray, kappa: float, r_s: float, r_p: float,
              form: str = "continuous", f_max: float = np.inf) -> np.ndarray:  # fmt: skip
    """F_i (3,) = sum_c F_{i,c} R_ic/|R_ic| with R_ic = c - P_i and F_{i,c} = -|F| (points away from c)."""
    pts = np.asarray(points_ned_m, dtype=float).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros(3)
    r_vec = pts - p_ned_m[None]
    r = np.linalg.norm(r_vec, axis=1)
    mag = repulsion_magnitude(r, kappa, r_s, r_p, form, f_max)
    unit = r_vec / np.maximum(r, 1e-9)[:, None]
    return (-mag[:, None] * unit).sum(axis=0)


def plan_leader(p: Mapping[str, Any], n_drones: int) -> tuple[QLearningPlanner, TrainResult, LeaderTrajectory,
                                                                FitReport, GridWorld]:  # fmt: skip
    """Version-0 plan from the prior map: what every drone of the swarm computes identically."""
    world = GridWorld(p["world"], max(n_drones, 1), 0)
    occ = world.planner_occupancy(only_known=True)
    pl = QLearningPlanner(occ, world.start_cell, world.goal_cell, QLearningConfig.from_dict(p["planner"]),
                          cell_m=world.grid.cell_m)  # fmt: skip
    res = pl.train()
    if res.path is None:
        raise RuntimeError(f"formation: Q-learning found no path ({res.iterations} iterations)")
    known = world.obstacles.subset(world.obstacles.known)
    traj, rep = fit_trajectory(world.grid.centers(res.path), SplineConfig.from_dict(p["spline"]), known)
    return pl, res, traj, rep, world


def shared_plan(p: Mapping[str, Any], n_drones: int, shared: dict[str, Any]) -> tuple[
        QLearningPlanner, TrainResult, LeaderTrajectory, FitReport, GridWorld]:  # fmt: skip
    """plan_leader, computed once per swarm: kept in the swarm's `shared` dict under its parameters."""
    key = "formation.plan_leader:" + json.dumps({k: p[k] for k in ("world", "planner", "spline")}, sort_keys=True,
                                                default=str)
    if key not in shared:
        shared[key] = plan_leader(p, n_drones)
    return shared[key]


@register
class FormationController(Controller):
    """Paper 002 follower: consensus on formation errors + repulsion, leader from planner + spline."""

    name = "formation"
    block_size = BLOCK_SIZE
    records_compute_time = True  # the replanning stall (metrics max_update_wall_s)

    def __init__(self, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo,
                 shared: dict[str, Any] | None = None) -> None:
        super().__init__(drone_id, n_drones, params, vehicle, shared)
        self.p = validate_params(params)
        offs = np.asarray(self.p["offsets_ned_m"], dtype=float)
        self.offsets = np.zeros((max(n_drones, len(offs)), 3))
        self.offsets[: len(offs)] = offs
        self.offset = self.offsets[drone_id] if drone_id < len(self.offsets) else np.zeros(3)
        pl, res, traj, rep, world = shared_plan(self.p, n_drones, self.shared)
        self.grid = world.grid
        self.initial_train = res
        self.fit_report = rep
        self.traj = traj
        self.traj_t0 = float(self.p["t_start_s"])
        self.version = 0
        self.is_planner = drone_id == self.p["planner_id"] and self.p["replan"]
        self.planner = copy.deepcopy(pl) if self.is_planner else None
        self.prior = world.obstacles.subset(world.obstacles.known)  # the prior map (known obstacles)
        self.path_cells = res.path
        self.known_new = np.zeros(self.grid.shape, dtype=bool)
        self.bcast: np.ndarray | None = None  # adopted broadcast reference [version, t, p, v, a]
        self.replans = 0
        self.replan_wall_s = 0.0
        self._last_replan_t = -math.inf
        self._session: Generator[None, None, TrainResult] | None = None  # replan in progress
        self._session_t = 0.0
        self._iter_credit = 0.0
        self._hold: tuple[float, float, float] | None = None  # (t start, path time, tau) while replanning
        self._mask = np.zeros(self.grid.shape, dtype=bool)  # cells of the replan in progress
        self._recheck = False
        self._retrains = 0
        self.replan_episodes = 0
        m = int(math.ceil(self.p["replan_inflate_m"] / self.grid.cell_m)) + 1
        rng = np.arange(-m, m + 1)
        self._nbhd = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), axis=-1).reshape(-1, 3)
        self._block = np.zeros(BLOCK_SIZE)
        self._err = np.zeros(3)
        self._min_obs = math.inf
        self._gain = {k: self._per_drone(self.p[k]) for k in ("gamma1", "gamma2", "a_i0")}
        self.sep = SeparationParams.from_params(self.p, default_on=False)

    def _per_drone(self, v: float | np.ndarray) -> float:
        a = np.atleast_1d(np.asarray(v, dtype=float))
        return float(a[self.drone_id] if a.size > 1 and self.drone_id < a.size else a[0])

    # ---- leader reference ---------------------------------------------------------------
    def leader_ref(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(P_0, V_0, A_0) at sim time t_s from the own plan or the adopted broadcast."""
        if self.bcast is not None and self.bcast[0] > self.version:
            dt = max(0.0, t_s - self.bcast[1])
            p0, v0, a0 = self.bcast[2:5], self.bcast[5:8], self.bcast[8:11]
            return p0 + v0 * dt + 0.5 * a0 * dt * dt, v0 + a0 * dt, a0.copy()
        if self._hold is not None:  # replan in progress: slow down along the old path (time warp)
            t_r, tau_r, T = self._hold
            w = math.exp(-max(0.0, t_s - t_r) / T)
            p, v, a = self.traj.sample(tau_r + T * (1.0 - w))
            return p, v * w, a * w * w - v * w / T
        return self.traj.sample(t_s - self.traj_t0)

    def _listen(self, t_s: float, neighbours: list[Neighbour]) -> None:
        best = self.bcast
        for nb in neighbours:
            b = np.asarray(nb.block, dtype=float)
            if b.size != BLOCK_SIZE or not np.all(np.isfinite(b)):
                continue
            cand = np.concatenate([[b[7], b[8]], b[9:18]])
            mine = max(self.version, best[0] if best is not None else -1)
            if cand[0] > mine or (best is not None and cand[0] == best[0] and cand[1] > best[1]):
                best = cand
        if best is not None and best[0] > self.version:
            self.bcast = best

    def _maybe_replan(self, obs: Observation, p0: np.ndarray, v0: np.ndarray) -> None:
        """Map newly sensed obstacles; start, advance or finish a budgeted replan (see the module doc)."""
        if self.planner is None:
            return
        if self._session is not None:
            self._note_cells(obs)  # keep mapping while training
            self._advance_replan(obs.t_s)
            return
        retrain = self._recheck and self._hold is not None
        self._recheck = False
        if not self._note_cells(obs) and not retrain:
            return
        tau = obs.t_s - self.traj_t0
        if not retrain:
            if obs.t_s - self._last_replan_t < self.p["replan_min_interval_s"]:
                return
            # does it block the rest of the leader path (sampled every 0.5 s ahead)?
            ts = np.arange(max(tau, 0.0), self.traj.duration_s + 0.5, 0.5)
            ahead = self.grid.cell_of(self.traj.sample(ts)[0])
            ahead = ahead[self.grid.inside(ahead)]
            if not np.any(self.known_new[tuple(ahead.T)]):
                return
        # hold: the reference slows down along the old path; the replan starts where it will stop
        T = self.p["replan_hold_tau_s"]
        if self._hold is None:
            self._hold = (obs.t_s, max(tau, 0.0), T)
            self.version += 1  # the followers adopt the broadcast (slowing) reference
        t_r, tau_r, T = self._hold
        stop = self.traj.sample(tau_r + T)[0]
        start = np.clip(self.grid.cell_of(stop), 0, np.array(self.grid.shape) - 1)
        mask = self.known_new.copy()
        mask[tuple(start)] = False
        self._mask = mask
        self._session = self.planner.replan_steps(mask, start=start)
        self._session_t = obs.t_s
        self._advance_replan(obs.t_s)

    def _note_cells(self, obs: Observation) -> bool:
        """Add cells within replan_inflate_m of sensed points the prior map does not explain; True if new."""
        pts = obs.sensors.get("obstacles")
        if pts is None or len(pts) == 0:
            return False
        pts = np.asarray(pts, dtype=float).reshape(-1, 3)
        if self.prior.count:  # points the prior map explains are not news
            pts = pts[self.prior.min_distance(pts) > self.p["explained_tol_m"]]
        if len(pts) == 0:
            return False
        r = self.p["replan_inflate_m"]
        base = self.grid.cell_of(pts)
        cells = (base[:, None, :] + self._nbhd[None]).reshape(-1, 3)
        cells = cells[self.grid.inside(cells)]
        near = np.min(np.linalg.norm(self.grid.centers(cells)[:, None, :] - pts[None], axis=-1), axis=1) < r
        cells = cells[near]
        assert self.planner is not None  # only the planner drone maps (_maybe_replan)
        cells = cells[~self.planner.blocked[tuple(cells.T)] & ~self.known_new[tuple(cells.T)]]
        if len(cells) == 0:
            return False
        self.known_new[tuple(cells.T)] = True
        return True

    def _advance_replan(self, t_s: float) -> None:
        """Run this tick's share of the Q-learning iterations; install the plan when training ends."""
        assert self._session is not None and self.planner is not None  # a session is the planner's
        rate = self.p["replan_iters_per_s"]
        if rate > 0:
            self._iter_credit += rate * max(0.0, t_s - self._session_t)
            n = max(1, int(self._iter_credit))
            self._iter_credit -= n
        else:
            n = 1 << 62
        self._session_t = t_s
        res = None
        for _ in range(n):
            try:
                next(self._session)
            except StopIteration as stop:
                res = stop.value
                break
        if res is None:
            return
        self._session = None
        self._iter_credit = 0.0
        self.replan_wall_s += res.wall_s
        self.replan_episodes += res.episodes
        self.known_new &= ~self._mask  # cells sensed during training stay pending
        self.known_new[tuple(self.planner.start)] = False
        if res.path is not None and self.known_new.any() and self._retrains < 3:
            if np.any(self.known_new[tuple(res.path[1:].T)]):  # crosses cells sensed meanwhile: train again
                self._recheck = True
                self._retrains += 1
                return
        self._retrains = 0
        p0, v0, _ = self.leader_ref(t_s)
        self._hold = None
        self._last_replan_t = t_s
        if res.path is None:  # keep the old plan (resume it from the held point); logged through metrics
            self.traj_t0 = t_s - float(np.clip(self._hold_tau(p0), 0.0, self.traj.duration_s))
            self.version += 1
            return
        wp = np.vstack([p0[None], self.grid.centers(res.path)])
        traj, rep = fit_trajectory(wp, SplineConfig.from_dict(self.p["spline"]), None, v0_mps=float(np.linalg.norm(v0)))
        self.traj, self.fit_report, self.path_cells = traj, rep, res.path
        self.traj_t0 = t_s
        self.version += 1
        self.replans += 1

    def _hold_tau(self, p: np.ndarray) -> float:
        """Path time of the old trajectory closest to p (resuming after a failed replan)."""
        ts = np.arange(0.0, self.traj.duration_s, 0.1)
        return float(ts[np.argmin(np.linalg.norm(self.traj.sample(ts)[0] - p, axis=1))])

    def on_mission_start(self, obs: Observation) -> None:
        """With mission_delay_s >= 0 the version-0 leader departs mission_delay_s after the mission start."""
        if self.p["mission_delay_s"] >= 0 and self.version == 0 and self.bcast is None:
            self.traj_t0 = float(obs.t_s) + self.p["mission_delay_s"]

    # ---- control ------------------------------------------------------------------------
    def update(self, obs: Observation, neighbours: list[Neighbour]) -> Setpoint:
        t = obs.t_s
        self._listen(t, neighbours)
        p0, v0, a0 = self.leader_ref(t)
        if self.is_planner and self.bcast is None:
            self._maybe_replan(obs, p0, v0)
            p0, v0, a0 = self.leader_ref(t)
        g1, g2, ai0 = self._gain["gamma1"], self._gain["gamma2"], self._gain["a_i0"]
        pos = np.asarray(obs.pos_ned_m, dtype=float)
        vel = np.asarray(obs.vel_ned_mps, dtype=float)
        e_p = pos - p0 - self.offset
        e_v = vel - v0
        u = -ai0 * (g1 * e_p + g2 * e_v)
        nb_pos = []
        for nb in neighbours:
            age = t - nb.t_s
            if nb.drone_id == self.drone_id or age > self.p["stale_s"]:
                continue
            pj = np.asarray(nb.pos_ned_m, dtype=float) + np.asarray(nb.vel_ned_mps, dtype=float) * max(age, 0.0)
            nb_pos.append(pj)  # every neighbour repels, a landed or crashed one too
            if not nb.flying:
                continue  # ... but only flying ones take part in the consensus term
            off_j = self.offsets[nb.drone_id] if 0 <= nb.drone_id < len(self.offsets) else np.zeros(3)
            e_pj = pj - p0 - off_j
            e_vj = np.asarray(nb.vel_ned_mps, dtype=float) - v0
            u -= g1 * (e_p - e_pj) + g2 * (e_v - e_vj)
        pr = self.p
        f = np.zeros(3)
        pts = obs.sensors.get("obstacles")
        if pts is not None and len(pts):
            pts = np.asarray(pts, dtype=float).reshape(-1, 3)
            self._min_obs = min(self._min_obs, float(np.linalg.norm(pts - pos, axis=1).min()))
            f += repulsion(pos, pts, pr["kappa_obs"], pr["R_s_obs_m"], pr["R_p_obs_m"], pr["repulsion_form"],
                           pr["repulsion_max_mps2"])  # fmt: skip
        if nb_pos:
            f += repulsion(pos, np.array(nb_pos), pr["kappa_drone"], pr["R_s_drone_m"], pr["R_p_drone_m"],
                           pr["repulsion_form"], pr["repulsion_max_mps2"])  # fmt: skip
        fn = np.linalg.norm(f)
        if fn > pr["repulsion_max_mps2"]:
            f *= pr["repulsion_max_mps2"] / fn
        u = u + f
        if self.sep.active and neighbours:
            u = u + separation_for(t, self.drone_id, pos, vel, neighbours, self.sep)
        if pr["leader_accel_ff"]:
            u = u + a0
        un = np.linalg.norm(u)
        if un > pr["accel_max_mps2"]:
            u *= pr["accel_max_mps2"] / un
        self._err = e_p
        ver = self.bcast[0] if self.bcast is not None and self.bcast[0] > self.version else float(self.version)
        self._block = np.concatenate([[float(self.drone_id)], e_p, e_v, [ver, t], p0, v0, a0])
        cmd = accel_to_attitude(u, pr["yaw_rad"], self.vehicle.mass_kg, self.vehicle.max_thrust_N,
                                g_mps2=self.vehicle.g_mps2, max_tilt_rad=math.radians(pr["max_tilt_deg"]))  # fmt: skip
        return Setpoint(quat_wxyz=np.asarray(cmd.quat_wxyz), thrust_01=float(cmd.thrust_01), body_rates_radps=None,
                        accel_cmd_ned_mps2=np.asarray(cmd.accel_limited_ned_mps2))  # fmt: skip

    @property
    def max_update_wall_s(self) -> float:
        """The longest update() so far (s; timed by the caller): the replanning stall."""
        return max(self.compute.wall_ns, default=0) / 1e9

    def block(self) -> np.ndarray:
        return self._block.copy()

    def metrics(self) -> dict[str, float]:
        return {
            "formation_err_m": float(np.linalg.norm(self._err)),
            "plan_version": float(self._block[7]),
            "replans": float(self.replans),
            "replan_wall_s": self.replan_wall_s,
            "plan_train_wall_s": self.initial_train.wall_s,
            "plan_episodes": float(self.initial_train.episodes),
            "replan_episodes": float(self.replan_episodes),
            "replanning": float(self._session is not None),
            "max_update_wall_s": self.max_update_wall_s,
            "leader_ref_n_m": float(self._block[9]), "leader_ref_e_m": float(self._block[10]),
            "leader_ref_d_m": float(self._block[11]),
            "min_sensed_obstacle_m": self._min_obs,
            "leader_min_clearance_m": self.fit_report.min_clearance_m,
        }


_register_schema()
