"""The autopilot's own position controller (TAKEOFF/HOLD/LAND/RTL), vectorised over N drones.

Cascade as PX4's mc_pos_control: P on position -> velocity setpoint (limited), PI on velocity ->
acceleration setpoint, then the thrust vector m (a_sp - g e_down) gives collective thrust and the
desired body z axis, with yaw from the setpoint. World NED, body FRD, quaternions wxyz.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from simulator.autopilot.attitude.base import per_axis
from simulator.autopilot.params import ParamDef
from simulator.physics import quaternion as quat

PARAM_DEFS = [
    ParamDef("MPC_XY_P", 0.95, 0.0, 10.0, doc="horizontal position P gain (1/s)"),
    ParamDef("MPC_Z_P", 1.0, 0.0, 10.0, doc="vertical position P gain (1/s)"),
    ParamDef("MPC_XY_VEL_P", 1.8, 0.0, 20.0, doc="horizontal velocity P gain (1/s)"),
    ParamDef("MPC_XY_VEL_I", 0.4, 0.0, 20.0, doc="horizontal velocity I gain (1/s^2)"),
    ParamDef("MPC_Z_VEL_P", 4.0, 0.0, 20.0, doc="vertical velocity P gain (1/s)"),
    ParamDef("MPC_Z_VEL_I", 2.0, 0.0, 20.0, doc="vertical velocity I gain (1/s^2)"),
    ParamDef("MPC_XY_VEL_MAX", 8.0, 0.1, 30.0, doc="horizontal speed limit (m/s)"),
    ParamDef("MPC_Z_VEL_MAX_UP", 3.0, 0.1, 10.0, doc="climb rate limit (m/s)"),
    ParamDef("MPC_Z_VEL_MAX_DN", 1.5, 0.1, 10.0, doc="descent rate limit (m/s)"),
    ParamDef("MPC_TILTMAX_DEG", 35.0, 5.0, 80.0, doc="tilt limit in position modes (deg)"),
    ParamDef("MPC_LAND_SPEED", 0.7, 0.1, 3.0, doc="landing descent rate (m/s)"),
    ParamDef("MPC_TKO_SPEED", 1.5, 0.1, 5.0, doc="takeoff climb rate (m/s)"),
]


class PositionController:
    """Position/velocity cascade. Holds velocity integrators; `reset(mask)` clears them."""

    def __init__(self, n: int, mass_kg: float, g_mps2: float, max_thrust_N: float,
                 params: Mapping[str, float | np.ndarray]) -> None:
        self.n = n
        self.mass_kg = mass_kg
        self.g = g_mps2
        self.max_thrust_N = max_thrust_N
        self.params = params
        self.vel_int = np.zeros((n, 3))
        self._gains: tuple | None = None
        self._gains_version: int | None = None

    def reset(self, mask: np.ndarray) -> None:
        self.vel_int[mask] = 0.0

    def update(
        self,
        dt_s: float,
        pos_ned_m: np.ndarray,
        vel_ned_mps: np.ndarray,
        pos_sp_ned_m: np.ndarray,
        vz_override_mps: np.ndarray,
        climb_limit_mps: np.ndarray,
        yaw_sp_rad: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return (q_sp_wxyz (n,4), thrust_N (n,)).

        vz_override_mps: NaN where the vertical velocity comes from the position loop, else the
        commanded down velocity (landing). climb_limit_mps: per-drone climb limit (takeoff speed).
        """
        p = self.params
        version = getattr(p, "version", None)
        if self._gains is None or version != self._gains_version:
            self._gains = (per_axis(p["MPC_XY_P"], p["MPC_XY_P"], p["MPC_Z_P"]),
                           per_axis(p["MPC_XY_VEL_P"], p["MPC_XY_VEL_P"], p["MPC_Z_VEL_P"]),
                           per_axis(p["MPC_XY_VEL_I"], p["MPC_XY_VEL_I"], p["MPC_Z_VEL_I"]),
                           np.radians(p["MPC_TILTMAX_DEG"]))
            self._gains_version = version
        kp, kv, ki, tilt_max = self._gains
        vel_sp = kp * (pos_sp_ned_m - pos_ned_m)
        # horizontal speed limit (keep direction)
        vxy_max = p["MPC_XY_VEL_MAX"]
        hs = np.linalg.norm(vel_sp[:, :2], axis=1)
        scale = np.minimum(1.0, vxy_max / np.maximum(hs, 1e-9))
        vel_sp[:, :2] *= scale[:, None]
        up_max = np.minimum(np.asarray(p["MPC_Z_VEL_MAX_UP"]), climb_limit_mps)
        vel_sp[:, 2] = np.clip(vel_sp[:, 2], -up_max, p["MPC_Z_VEL_MAX_DN"])
        vel_sp[:, 2] = np.where(np.isnan(vz_override_mps), vel_sp[:, 2], vz_override_mps)

        vel_err = vel_sp - vel_ned_mps
        self.vel_int = np.clip(self.vel_int + ki * vel_err * dt_s, -3.0, 3.0)
        acc_sp = kv * vel_err + self.vel_int
        return thrust_attitude_from_accel(acc_sp, yaw_sp_rad, self.mass_kg, self.g, self.max_thrust_N, tilt_max)


def thrust_attitude_from_accel(
    acc_sp_ned_mps2: np.ndarray, yaw_rad: np.ndarray, mass_kg: float, g_mps2: float,
    max_thrust_N: float, tilt_max_rad: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration setpoint (NED) -> (attitude quaternion, collective thrust N), tilt-limited.

    The thrust vector f = m (a - g e_down) points along -z_body; yaw fixes the heading. The
    vertical component is kept when the tilt limit bites (altitude first, as PX4 does).
    """
    f = mass_kg * (acc_sp_ned_mps2 - np.array([0.0, 0.0, g_mps2]))
    f[:, 2] = np.minimum(f[:, 2], -0.1 * mass_kg * g_mps2)  # always some upward thrust
    up = -f[:, 2]
    hor = np.linalg.norm(f[:, :2], axis=1)
    max_hor = up * np.tan(tilt_max_rad)
    s = np.minimum(1.0, max_hor / np.maximum(hor, 1e-9))
    f[:, :2] *= s[:, None]
    thrust = np.minimum(np.linalg.norm(f, axis=1), max_thrust_N)
    z_b = -f / np.linalg.norm(f, axis=1, keepdims=True)
    x_c = np.stack([np.cos(yaw_rad), np.sin(yaw_rad), np.zeros_like(yaw_rad)], axis=1)
    y_b = np.cross(z_b, x_c)
    y_b /= np.maximum(np.linalg.norm(y_b, axis=1, keepdims=True), 1e-9)
    x_b = np.cross(y_b, z_b)
    rot = np.stack([x_b, y_b, z_b], axis=2)  # columns are body axes in world
    return quat.from_rotation_matrix(rot), thrust

