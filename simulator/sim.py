"""Simulation: physics + autopilot + world + collision bookkeeping, stepped at the physics rate.

No sockets and no clocks here: the SITL runner (simulator/runner.py) and the batch runner
(fleet/batch.py) both drive this object. World NED, simulation seconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from simulator.autopilot.autopilot import SEV_CRITICAL, Autopilot
from simulator.autopilot.modes import FlightMode
from simulator.autopilot.params import ParamDef
from simulator.physics import collisions
from simulator.physics.airframe import Airframe, default_airframe
from simulator.physics.rigid_body import QuadPhysics
from simulator.worlds.base import World

COLLISION_CHECK_DIV = 5  # drone-drone checks every 5 physics steps (10 ms at 500 Hz)


@dataclass
class CollisionEvent:
    t_s: float
    kind: str  # "drone", "ground", "world"
    drone: int
    other: int = -1  # the other drone for kind "drone"
    detail: str = ""
    speed_mps: float | None = None  # impact speed: relative speed for "drone", own speed otherwise
    stopped: bool = True  # the drone(s) were marked crashed (CRASH_STOP)

    def as_dict(self) -> dict[str, Any]:
        return {"t_s": round(self.t_s, 4), "kind": self.kind, "drone": self.drone, "other": self.other,
                "detail": self.detail, "speed_mps": None if self.speed_mps is None else round(self.speed_mps, 3)}

    def describe(self) -> str:
        """One log line, e.g. "drones 0 and 4 collided at 3.1 m/s, crashed" (0-based drone ids)."""
        at = "" if self.speed_mps is None else f" at {self.speed_mps:.1f} m/s"
        if self.kind == "drone":
            text = f"drones {self.drone} and {self.other} collided{at}"
        elif self.kind == "ground":
            tilt = f" ({self.detail})" if self.detail.startswith("tilt") else ""
            text = f"drone {self.drone} hit ground{at}{tilt}"
        else:
            text = f"drone {self.drone} {_hit_text(self.detail)}{at}"
        return text + (", crashed" if self.stopped else ", not stopped (CRASH_STOP 0)")


def _hit_text(reason: str) -> str:
    """A world's hit reason as a verb phrase: "obstacle b3" -> "hit obstacle b3"."""
    reason = reason or "world geometry"
    return reason if reason.startswith("hit ") else f"hit {reason}"


class Simulation:
    """N drones in a world. `step()` advances one physics step; `run_for(s)` many."""

    def __init__(
        self,
        n: int,
        world: World | None = None,
        airframe: Airframe | None = None,
        dt_s: float = 0.002,
        seed: int = 0,
        extra_param_defs: Sequence[ParamDef] = (),
        wind: Any = None,
    ) -> None:
        self.n = n
        self.airframe = airframe or default_airframe()
        self.world = world if world is not None else World({}, n, seed)
        self._world_has_geometry = type(self.world).hits is not World.hits
        self.rng = np.random.default_rng(seed)
        self.sensor_rng = np.random.default_rng([seed, 1])
        self.physics = QuadPhysics(self.airframe, n, dt_s=dt_s, wind=wind, seed=seed)
        spawn = self.world.spawn(self.rng)
        i: int | np.integer  # a drone: int from range, numpy from flatnonzero
        for i in range(n):
            self.physics.reset_drone(i, spawn.pos_ned_m[i], float(spawn.yaw_rad[i]), spawn.vel_ned_mps[i])
        home = spawn.pos_ned_m.copy()
        home[:, 2] = self.physics.ground_z_m
        self.autopilot = Autopilot(self.physics, self.airframe, extra_param_defs, home_ned_m=home)
        # drones spawned in the air start armed, holding (an "air start")
        for i in np.flatnonzero(~self.physics.landed):
            self.autopilot.armed[i] = True
            self.autopilot.has_flown[i] = True
            self.autopilot.mode[i] = int(FlightMode.HOLD)
            self.autopilot.pos_sp[i] = spawn.pos_ned_m[i]
        self.collisions: list[CollisionEvent] = []
        self._pair_seen: set[tuple[int, int]] = set()
        self.min_distance_m = np.inf
        self._prev_pos = self.physics.pos_ned_m.copy()
        self._prev_vel = self.physics.vel_ned_mps.copy()  # the impact speed of a ground crash (the step zeroes it)
        self._crashed_before = self.physics.crashed.copy()
        self.steps = 0

    @property
    def t_s(self) -> float:
        return self.physics.t_s

    @property
    def dt_s(self) -> float:
        return self.physics.dt_s

    def step(self) -> None:
        i: int | np.integer  # a drone: numpy from flatnonzero, int where it is passed on
        ph = self.physics
        cmd = self.autopilot.control(ph.dt_s)
        self._prev_pos[:] = ph.pos_ned_m
        self._prev_vel[:] = ph.vel_ned_mps
        ph.step(cmd)
        self.world.step(ph.t_s, ph.dt_s, ph.pos_ned_m, ph.vel_ned_mps)
        self.steps += 1
        if self._world_has_geometry:  # (World.hits itself reports no hits: an open-sky world skips the call)
            hits = self.world.hits(ph.pos_ned_m, self._prev_pos, self.airframe.collision_radius_m)
            if hits.hit.any():
                for i in np.flatnonzero(hits.hit & ~ph.crashed):
                    self._crash(int(i), "world", hits.reasons.get(int(i), "hit world geometry"))
        if self.steps % COLLISION_CHECK_DIV == 0:
            self._check_drone_collisions()
        if ph.crashed.tobytes() != self._crashed_before.tobytes():  # usually nothing new: skip the scan (1 us)
            new_crash = ph.crashed & ~self._crashed_before
            for i in np.flatnonzero(new_crash):
                i = int(i)
                speed = float(np.linalg.norm(self._prev_vel[i]))
                tilt = _tilt_deg(ph.quat_wxyz[i])
                tilted = tilt >= self.airframe.crash_tilt_deg
                if not any(c.drone == i for c in self.collisions[-4:]):
                    self.collisions.append(CollisionEvent(ph.t_s, "ground", i, detail=f"tilt {tilt:.0f} deg"
                                                          if tilted else "hard touchdown", speed_mps=speed))
                self.autopilot.crash_event(i, f"CRASH: hit ground at {speed:.1f} m/s"
                                           + (f", tilt {tilt:.0f} deg" if tilted else ""))
            self._crashed_before[:] = ph.crashed

    def _check_drone_collisions(self) -> None:
        ph = self.physics
        active = ~ph.crashed & ~ph.landed
        # one compiled pass, equal to min_pairwise_distance + colliding_pairs (tested)
        dmin, pairs = collisions.min_distance_and_pairs(ph.pos_ned_m, self.airframe.collision_radius_m, active)
        if dmin < self.min_distance_m:
            self.min_distance_m = dmin
        for i, j in pairs.tolist():
            key = (int(min(i, j)), int(max(i, j)))
            if key in self._pair_seen:
                continue
            self._pair_seen.add(key)
            rel = float(np.linalg.norm(ph.vel_ned_mps[key[0]] - ph.vel_ned_mps[key[1]]))  # before the freeze
            stops = [bool(self.autopilot.params[k].get_int("CRASH_STOP")) for k in key]
            self.collisions.append(CollisionEvent(ph.t_s, "drone", key[0], key[1], speed_mps=rel,
                                                  stopped=all(stops)))
            for k in key:
                self._crash(k, None, f"collision with drone {key[1] if k == key[0] else key[0]} at {rel:.1f} m/s")

    def _crash(self, i: int, kind: str | None, detail: str) -> None:
        """Drone i hit something (detail says what, e.g. "collision with drone 4 at 3.1 m/s"; drone ids
        0-based): one CRITICAL STATUSTEXT from its endpoint, and with CRASH_STOP it is crashed and frozen."""
        stop = bool(self.autopilot.params[i].get_int("CRASH_STOP"))
        if kind is not None:
            speed = float(np.linalg.norm(self.physics.vel_ned_mps[i]))
            self.collisions.append(CollisionEvent(self.t_s, kind, i, detail=detail, speed_mps=speed, stopped=stop))
            detail = f"{_hit_text(detail)} at {speed:.1f} m/s"
        if stop:
            self.autopilot.crash_event(i, f"CRASH: {detail}")
            mask = np.zeros(self.n, dtype=bool)
            mask[i] = True
            self.physics.set_crashed(mask)
            self._crashed_before[i] = True
        else:
            self.autopilot._event(i, SEV_CRITICAL, f"Collision: {detail}")

    def run_for(self, duration_s: float) -> None:
        for _ in range(int(round(duration_s / self.dt_s))):
            self.step()

    def sensors(self) -> dict[str, dict[int, np.ndarray]]:
        ph = self.physics
        return self.world.sensors(ph.t_s, ph.pos_ned_m, ph.vel_ned_mps, self.sensor_rng)

    def metrics(self) -> dict[str, Any]:
        return {
            "n_drones": self.n,
            "sim_time_s": round(self.t_s, 3),
            "collisions": len(self.collisions),
            "collision_events": [c.as_dict() for c in self.collisions],
            "crashed": int(self.physics.crashed.sum()),
            "min_distance_m": None if not np.isfinite(self.min_distance_m) else round(float(self.min_distance_m), 3),
            "world": self.world.metrics(),
            "world_kind": self.world.kind,  # what `gcs report` takes the mission kind from
        }


def _tilt_deg(q_wxyz: np.ndarray) -> float:
    """Angle (deg) between body z and world z of one attitude quaternion."""
    w, x, y, z = (float(v) for v in q_wxyz)
    return float(np.degrees(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0))))
