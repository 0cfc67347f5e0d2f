"""`waypoints`: fly a per-drone list of NED waypoints with velocity setpoints (the autopilot's cascade flies).

Each tick the drone commands v = kp * (w_k - p), its norm capped at `speed_mps`, towards its
current waypoint w_k, as a velocity-only `TrajectorySetpoint` (SET_POSITION_TARGET_LOCAL_NED in
the companion, `set_position_targets` in the batch runner); within `acceptance_radius_m` of w_k it
moves on to w_{k+1}. After the last one: `end = "hold"` keeps steering to it (the P-law converges
on it), `"loop"` starts again at the first. The law is this controller's; the velocity tracking
is the autopilot's (the PX4 position/velocity cascade), so it shows a fleet controller driving the
stock-client setpoint path.

Waypoints (world NED, metres): `waypoints_ned_m` for every drone, or `paths_ned_m` with one list
per drone (drone i flies paths[i % len(paths)]). With `relative = true` (the default) they are
offsets from where the drone was when the mission started, so one list fits a whole fleet; with
`false` they are absolute. Neighbours are not read (no separation layer: give drones paths that do
not cross).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from fleet.controllers.base import Controller, Neighbour, Observation, TrajectorySetpoint, VehicleInfo, register
from fleet.scenario import controller_params, register_controller_schema
from swarm_wire.schema import Field

SCENARIO_SCHEMA = {
    "waypoints_ned_m": Field("vec3_list", None, -10000.0, 10000.0,
                             doc="[[n, e, d], ...] for every drone (one of this or paths_ned_m)"),
    "paths_ned_m": Field("vec3_lists", None, -10000.0, 10000.0,
                         doc="one [[n, e, d], ...] per drone; drone i flies paths[i % len]"),
    "relative": Field("bool", True, doc="waypoints are offsets from the drone's position at mission start"),
    "speed_mps": Field("float", 3.0, 0.1, 20.0, doc="speed cap (norm of the velocity setpoint)"),
    "kp": Field("float", 1.0, 0.05, 20.0, doc="velocity per metre of distance to the waypoint (1/s)"),
    "acceptance_radius_m": Field("float", 0.5, 0.05, 50.0, doc="distance at which a waypoint counts as passed"),
    "end": Field("str", "hold", choices=("hold", "loop"), doc="after the last waypoint: hold on it or loop"),
    "yaw_deg": Field("float", 0.0, -360.0, 360.0, doc="heading held while flying"),
}
register_controller_schema("waypoints", SCENARIO_SCHEMA)


@register
class WaypointsController(Controller):
    name = "waypoints"
    block_size = 0
    uses_neighbours = False

    def __init__(self, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo,
                 shared: dict[str, Any] | None = None) -> None:
        super().__init__(drone_id, n_drones, params, vehicle, shared)
        p = controller_params(params, SCENARIO_SCHEMA)
        wps, paths = p["waypoints_ned_m"], p["paths_ned_m"]
        if (wps is None) == (paths is None):
            raise ValueError("waypoints: give exactly one of waypoints_ned_m (every drone) and paths_ned_m "
                             "(one list per drone)")
        pts = wps if wps is not None else paths[drone_id % len(paths)]
        self.waypoints = np.asarray(pts, dtype=float).reshape(-1, 3)
        if self.waypoints.shape[0] == 0 or not np.all(np.isfinite(self.waypoints)):
            raise ValueError(f"waypoints: drone {drone_id} has no finite waypoints")
        self.relative = bool(p["relative"])
        self.speed_mps = float(p["speed_mps"])
        self.kp = float(p["kp"])
        self.accept_m = float(p["acceptance_radius_m"])
        self.loop = p["end"] == "loop"
        self.yaw_rad = math.radians(float(p["yaw_deg"]))
        self.origin: np.ndarray | None = None if self.relative else np.zeros(3)
        self.index = 0  # the waypoint being flown to
        self.reached = 0  # waypoints passed so far (counts every pass when looping)
        self.reached_t_s: list[float] = []  # sim time of each pass
        self.dist_m = math.nan
        self.done = False  # the last waypoint was reached (end = "hold")

    def on_mission_start(self, obs: Observation) -> None:
        if self.relative:
            self.origin = np.asarray(obs.pos_ned_m, dtype=float).copy()
        self.index, self.reached, self.reached_t_s, self.done = 0, 0, [], False

    def target(self) -> np.ndarray | None:
        """The current waypoint in world NED (None before the mission's origin is known)."""
        if self.origin is None:
            return None
        return self.origin + self.waypoints[self.index]

    def update(self, obs: Observation, neighbours: list[Neighbour]) -> TrajectorySetpoint:
        tgt = self.target()
        if tgt is None:  # before the mission: stand still (the drone is not in OFFBOARD yet)
            return TrajectorySetpoint.velocity(np.zeros(3), self.yaw_rad)
        d = tgt - obs.pos_ned_m
        dist = math.sqrt(float(d @ d))
        if dist <= self.accept_m and not self.done:
            self.reached += 1
            self.reached_t_s.append(obs.t_s)
            if self.index == len(self.waypoints) - 1 and not self.loop:
                self.done = True  # hold: keep steering to the last waypoint
            else:
                self.index = (self.index + 1) % len(self.waypoints)
                d = self.target() - obs.pos_ned_m
                dist = math.sqrt(float(d @ d))
        self.dist_m = dist
        v = self.kp * d
        speed = self.kp * dist
        if speed > self.speed_mps:
            v *= self.speed_mps / speed
        return TrajectorySetpoint.velocity(v, self.yaw_rad)

    def metrics(self) -> dict[str, float]:
        return {"wp_index": float(self.index), "wp_reached": float(self.reached), "wp_dist_m": self.dist_m}
