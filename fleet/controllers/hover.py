"""`hover`: hold a position with a PD law on the virtual acceleration (exercises the whole loop).

The hold point is the scenario's `target_ned_m` (per drone offset `spacing_m` along east) or, by
default, where the drone was when the mission started. The shared separation layer
(fleet/control/separation.py) is on by default (`separation = false` turns it off): it adds a
repulsive acceleration only from neighbours closer than `separation_radius_m` (2 m, below the 3 m
spawn grid, so a hover from the default spawn flies exactly as without it). World NED.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, cast

import numpy as np

from fleet.control.accel_to_attitude import accel_to_attitude, attitude_fast_batch
from fleet.control.separation import (
    SeparationParams,
    neighbour_rows,
    separation_accel,
    separation_fields,
    separation_for,
)
from fleet.controllers.base import (
    Controller,
    Neighbour,
    Observation,
    ObservationBatch,
    Setpoint,
    SetpointBatch,
    TrajectorySetpoint,
    VehicleInfo,
    register,
)
from fleet.scenario import controller_params, register_controller_schema
from swarm_wire.schema import Field

SCENARIO_SCHEMA = {
    "kp": Field("float", 1.5, 0.0, 50.0, doc="position gain (1/s^2)"),
    "kd": Field("float", 2.5, 0.0, 50.0, doc="velocity gain (1/s)"),
    "max_tilt_deg": Field("float", 30.0, 1.0, 80.0),
    "target_ned_m": Field("vec3", None, doc="hold point; default: where the mission started"),
    "yaw_deg": Field("float", 0.0, -360.0, 360.0),
    **separation_fields(default_on=True),
}
register_controller_schema("hover", SCENARIO_SCHEMA)


def pd_setpoint(obs: Observation, target_ned_m: np.ndarray, target_vel_ned_mps: np.ndarray, kp: float, kd: float,
                feedforward_ned_mps2: np.ndarray, yaw_rad: float, vehicle: VehicleInfo,
                max_tilt_rad: float) -> Setpoint:
    """PD on position/velocity plus a feed-forward acceleration, through the shared conversion."""
    u = kp * (target_ned_m - obs.pos_ned_m) + kd * (target_vel_ned_mps - obs.vel_ned_mps) + feedforward_ned_mps2
    cmd = accel_to_attitude(u, yaw_rad, vehicle.mass_kg, vehicle.max_thrust_N, g_mps2=vehicle.g_mps2,
                            max_tilt_rad=max_tilt_rad)
    return Setpoint(cmd.quat_wxyz, float(cmd.thrust_01), None, cmd.accel_limited_ned_mps2)


class _HoverGroup:
    """What `HoverController.update_batch` reads from a group's instances, stacked once: valid while
    no instance attribute was set since (`HoverController._params_gen`) and the targets are read-only."""

    __slots__ = ("gen", "fast", "kp", "kd", "yaw", "mass", "tmax", "g", "tilt", "tmin", "ids", "sep", "tgt",
                 "none_rows", "fixed_tgt")

    def __init__(self, gen: int, group: Sequence[HoverController], cls: type[HoverController]) -> None:
        self.gen = gen
        veh = [c.vehicle for c in group]
        nb = len(group)
        self.fast = not (nb < 2 or any(type(c) is not cls for c in group)
                         or not all(v.mass_kg > 0 and v.max_thrust_N > 0 and v.g_mps2 > 0 for v in veh)
                         or not all(0.0 <= c.max_tilt_rad < math.pi / 2 for c in group)
                         or any(c.sep != group[0].sep for c in group))
        if not self.fast:
            return
        self.kp = np.array([c.kp for c in group])[:, None]
        self.kd = np.array([c.kd for c in group])[:, None]
        self.yaw = np.array([c.yaw_rad for c in group])
        self.mass = np.array([v.mass_kg for v in veh])
        self.tmax = np.array([v.max_thrust_N for v in veh])
        self.g = np.array([v.g_mps2 for v in veh])
        self.tilt = np.array([c.max_tilt_rad for c in group])
        self.tmin = np.zeros(nb)
        self.ids = [c.drone_id for c in group]
        self.sep = group[0].sep
        targets = [c.target for c in group]
        self.none_rows = np.array([t is None for t in targets], dtype=bool)
        # read-only targets (the controller's own) cannot change without a set attribute: stacked once
        self.fixed_tgt = all(t is None or (type(t) is np.ndarray and not t.flags.writeable) for t in targets)
        self.tgt = (np.array([np.zeros(3) if t is None else t for t in targets], dtype=float).reshape(nb, 3)
                    if self.fixed_tgt else None)


@register
class HoverController(Controller):
    name = "hover"
    block_size = 0
    # the separation layer reads neighbours; an instance with it off sets uses_neighbours False, so
    # the batch runner may skip the radio emulation for a group of those (bus_mode auto)
    uses_neighbours = True
    # bumped by every attribute set on any instance: update_batch's stacked group parameters are
    # rebuilt when it moved (a parameter, target, vehicle or class assignment)
    _params_gen: ClassVar[int] = 0
    _groups: ClassVar[dict[tuple[HoverController, ...], _HoverGroup]] = {}
    _MAX_GROUPS: ClassVar[int] = 8

    def __init__(self, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo,
                 shared: dict[str, Any] | None = None) -> None:
        super().__init__(drone_id, n_drones, params, vehicle, shared)
        p = controller_params(params, SCENARIO_SCHEMA)
        self.kp = float(p["kp"])
        self.kd = float(p["kd"])
        self.max_tilt_rad = math.radians(float(p["max_tilt_deg"]))
        self.yaw_rad = math.radians(float(p["yaw_deg"]))
        tgt = p["target_ned_m"]
        self.target: np.ndarray | None = None if tgt is None else _read_only(np.array(tgt, dtype=float))
        self.sep = SeparationParams.from_params(params, default_on=True)
        self.uses_neighbours = self.sep.active

    def __setattr__(self, name: str, value: Any) -> None:
        HoverController._params_gen += 1
        object.__setattr__(self, name, value)

    def on_mission_start(self, obs: Observation) -> None:
        if self.target is None:
            self.target = _read_only(obs.pos_ned_m.copy())  # assign a new array to move the hold point

    def update(self, obs: Observation, neighbours: list[Neighbour]) -> Setpoint:
        target = obs.pos_ned_m if self.target is None else self.target
        ff = separation_for(obs.t_s, self.drone_id, obs.pos_ned_m, obs.vel_ned_mps, neighbours, self.sep)
        return pd_setpoint(obs, target, np.zeros(3), self.kp, self.kd, ff, self.yaw_rad, self.vehicle,
                           self.max_tilt_rad)

    @classmethod
    def _group(cls, ctrls: Sequence[Controller]) -> _HoverGroup:
        """The group's stacked parameters (cached per tuple of instances and parameter generation)."""
        key = cast("tuple[HoverController, ...]", tuple(ctrls))
        gen = HoverController._params_gen
        grp = HoverController._groups.get(key)
        if grp is None or grp.gen != gen:
            grp = _HoverGroup(gen, key, cls)
            cache = HoverController._groups
            cache.pop(key, None)
            while len(cache) >= HoverController._MAX_GROUPS:
                del cache[next(iter(cache))]  # the oldest group
            cache[key] = grp
        return grp

    @classmethod
    def update_batch(cls, ctrls: Sequence[Controller], obs: Sequence[Observation],
                     neighbours: Sequence[list[Neighbour]]) -> Sequence[Setpoint | TrajectorySetpoint]:
        """The group's `update` at once: the PD law and the separation term on (B, 3) arrays and the
        compiled attitude conversion (`attitude_fast_batch`); bit-identical to the loop
        (tests/unit/test_kcf_batch.py, tests/unit/test_hover_batch.py). The group's parameters are
        stacked once (`_group`); an untouched `ObservationBatch` is read as arrays; the result is a
        `SetpointBatch` (the same Setpoints, made when read)."""
        nb = len(ctrls)
        if not (nb == len(obs) == len(neighbours)):
            raise ValueError(f"update_batch: {nb} controllers, {len(obs)} observations, {len(neighbours)} lists")
        grp = None if nb < 2 or cls.update is not HoverController.update else cls._group(ctrls)
        if grp is None or not grp.fast:
            return super().update_batch(ctrls, obs, neighbours)  # the scalar path (and its errors)
        group = cast("Sequence[HoverController]", ctrls)
        pos = vel = None
        if type(obs) is ObservationBatch and obs.untouched:  # the arrays the observations would hold
            pa, va = np.asarray(obs.pos), np.asarray(obs.vel)
            if pa.dtype == np.float64 and va.dtype == np.float64 and pa.shape == va.shape == (nb, 3):
                pos, vel, t_s = pa, va, [obs.t_s] * nb
        if pos is None or vel is None:
            pos = np.array([o.pos_ned_m for o in obs], dtype=float).reshape(nb, 3)
            vel = np.array([o.vel_ned_mps for o in obs], dtype=float).reshape(nb, 3)
            t_s = [o.t_s for o in obs]
        if grp.tgt is None:  # some target is writable: read them now
            tgt = np.array([p if c.target is None else c.target for c, p in zip(group, pos, strict=True)],
                           dtype=float).reshape(nb, 3)
        elif grp.none_rows.any():
            tgt = np.where(grp.none_rows[:, None], pos, grp.tgt)
        else:
            tgt = grp.tgt
        zero = np.zeros((nb, 3))
        sep = grp.sep
        ff = zero
        if sep.active:
            owner, nbp, nbv = neighbour_rows(t_s, grp.ids, neighbours, sep.max_age_s)
            ff = separation_accel(pos, vel, owner, nbp, nbv, sep)
        u = grp.kp * (tgt - pos) + grp.kd * (zero - vel) + ff  # pd_setpoint's expression, row by row
        q, thr, ulim = attitude_fast_batch(u, grp.yaw, grp.mass, grp.tmax, grp.g, grp.tilt, grp.tmin)
        return SetpointBatch(q, thr, ulim)


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a
