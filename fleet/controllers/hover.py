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
from typing import Any, cast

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
    Setpoint,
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


@register
class HoverController(Controller):
    name = "hover"
    block_size = 0
    # the separation layer reads neighbours; an instance with it off sets uses_neighbours False, so
    # the batch runner may skip the radio emulation for a group of those (bus_mode auto)
    uses_neighbours = True

    def __init__(self, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo,
                 shared: dict[str, Any] | None = None) -> None:
        super().__init__(drone_id, n_drones, params, vehicle, shared)
        p = controller_params(params, SCENARIO_SCHEMA)
        self.kp = float(p["kp"])
        self.kd = float(p["kd"])
        self.max_tilt_rad = math.radians(float(p["max_tilt_deg"]))
        self.yaw_rad = math.radians(float(p["yaw_deg"]))
        tgt = p["target_ned_m"]
        self.target: np.ndarray | None = None if tgt is None else np.asarray(tgt, dtype=float)
        self.sep = SeparationParams.from_params(params, default_on=True)
        self.uses_neighbours = self.sep.active

    def on_mission_start(self, obs: Observation) -> None:
        if self.target is None:
            self.target = obs.pos_ned_m.copy()

    def update(self, obs: Observation, neighbours: list[Neighbour]) -> Setpoint:
        target = obs.pos_ned_m if self.target is None else self.target
        ff = separation_for(obs.t_s, self.drone_id, obs.pos_ned_m, obs.vel_ned_mps, neighbours, self.sep)
        return pd_setpoint(obs, target, np.zeros(3), self.kp, self.kd, ff, self.yaw_rad, self.vehicle,
                           self.max_tilt_rad)

    @classmethod
    def update_batch(cls, ctrls: Sequence[Controller], obs: Sequence[Observation],
                     neighbours: Sequence[list[Neighbour]]) -> list[Setpoint | TrajectorySetpoint]:
        """The group's `update` at once: the PD law and the separation term on (B, 3) arrays and the
        compiled attitude conversion (`attitude_fast_batch`); bit-identical to the loop
        (tests/unit/test_kcf_batch.py)."""
        nb = len(ctrls)
        if not (nb == len(obs) == len(neighbours)):
            raise ValueError(f"update_batch: {nb} controllers, {len(obs)} observations, {len(neighbours)} lists")
        group = cast("Sequence[HoverController]", ctrls)  # all of class cls once the type test below passed
        veh = [c.vehicle for c in ctrls]
        if (nb < 2 or cls.update is not HoverController.update or any(type(c) is not cls for c in ctrls)
                or not all(v.mass_kg > 0 and v.max_thrust_N > 0 and v.g_mps2 > 0 for v in veh)
                or not all(0.0 <= c.max_tilt_rad < math.pi / 2 for c in group)
                or any(c.sep != group[0].sep for c in group)):
            return super().update_batch(ctrls, obs, neighbours)  # the scalar path (and its errors)
        pos = np.array([o.pos_ned_m for o in obs], dtype=float).reshape(nb, 3)
        vel = np.array([o.vel_ned_mps for o in obs], dtype=float).reshape(nb, 3)
        tgt = np.array([o.pos_ned_m if c.target is None else c.target for c, o in zip(group, obs, strict=True)],
                       dtype=float).reshape(nb, 3)
        kp = np.array([c.kp for c in group])[:, None]
        kd = np.array([c.kd for c in group])[:, None]
        zero = np.zeros((nb, 3))
        sep = group[0].sep
        ff = zero
        if sep.active:
            owner, nbp, nbv = neighbour_rows([o.t_s for o in obs], [c.drone_id for c in ctrls], neighbours,
                                             sep.max_age_s)
            ff = separation_accel(pos, vel, owner, nbp, nbv, sep)
        u = kp * (tgt - pos) + kd * (zero - vel) + ff  # pd_setpoint's expression, row by row
        q, thr, ulim = attitude_fast_batch(u, np.array([c.yaw_rad for c in group]), np.array([v.mass_kg for v in veh]),
                                           np.array([v.max_thrust_N for v in veh]), np.array([v.g_mps2 for v in veh]),
                                           np.array([c.max_tilt_rad for c in group]), np.zeros(nb))
        return [Setpoint(q[b], float(thr[b]), None, ulim[b]) for b in range(nb)]
