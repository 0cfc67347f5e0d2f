"""`hover`: hold a position with a PD law on the virtual acceleration (exercises the whole loop).

The hold point is the scenario's `target_ned_m` (per drone offset `spacing_m` along east) or, by
default, where the drone was when the mission started. World NED.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from fleet.control.accel_to_attitude import accel_to_attitude
from fleet.controllers.base import Controller, Neighbour, Observation, Setpoint, VehicleInfo, register
from fleet.scenario import Field, register_controller_schema

SCENARIO_SCHEMA = {
    "kp": Field("float", 1.5, 0.0, 50.0, doc="position gain (1/s^2)"),
    "kd": Field("float", 2.5, 0.0, 50.0, doc="velocity gain (1/s)"),
    "max_tilt_deg": Field("float", 30.0, 1.0, 80.0),
    "target_ned_m": Field("vec3", None, doc="hold point; default: where the mission started"),
    "yaw_deg": Field("float", 0.0, -360.0, 360.0),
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

    def __init__(self, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo) -> None:
        super().__init__(drone_id, n_drones, params, vehicle)
        p = {k: f.default for k, f in SCENARIO_SCHEMA.items()} | {k: v for k, v in params.items() if v is not None}
        self.kp = float(p["kp"])
        self.kd = float(p["kd"])
        self.max_tilt_rad = math.radians(float(p["max_tilt_deg"]))
        self.yaw_rad = math.radians(float(p["yaw_deg"]))
        tgt = params.get("target_ned_m")
        self.target: np.ndarray | None = None if tgt is None else np.asarray(tgt, dtype=float)

    def on_mission_start(self, obs: Observation) -> None:
        if self.target is None:
            self.target = obs.pos_ned_m.copy()

    def update(self, obs: Observation, neighbours: list[Neighbour]) -> Setpoint:
        target = obs.pos_ned_m if self.target is None else self.target
        return pd_setpoint(obs, target, np.zeros(3), self.kp, self.kd, np.zeros(3), self.yaw_rad, self.vehicle,
                           self.max_tilt_rad)
