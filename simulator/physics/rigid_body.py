"""QuadPhysics: N quadrotors as 6-DOF rigid bodies, stepped together at a fixed step.

State per drone (world NED, body FRD, q wxyz body->world): position, velocity, attitude quaternion,
body rates, rotor speeds; plus `landed` and `crashed` flags. One step (dt_s, default 2 ms):

1. rotors: first-order lag toward the command, exact for a held command:
   w += (clip(cmd) - w) (1 - exp(-dt / tau)); a command <= 0 (or NaN) stops the motor, any other
   command is clipped to [omega_min, omega_max].
2. wrench from rotor speeds (Mixer allocation matrix) plus the torque disturbance D (N m).
3. forces (start-of-step attitude): gravity, thrust along -z_body, linear drag -R C R^T (v - wind).
4. translation: semi-implicit (velocity-Verlet-like) v1 = v0 + a dt, p1 = p0 + (v0 + v1) dt / 2,
   exact for constant acceleration (free fall is exact).
5. rotation: classic RK4 on Euler's equation J w' = tau - w x (J w) (torque held over the step),
   then q1 = q0 * exp(theta) with theta = dt (w0 + w1) / 2 + dt^2 / 12 (w0 x w1) (rate linear over
   the step, with the coning correction), renormalised.
6. ground z_ned >= ground_z_m: no sinking, no bounce (perfectly inelastic); a touchdown faster
   than crash_speed_mps or tilted more than crash_tilt_deg crashes the drone. On the ground with
   a net downward force the drone is `landed`: velocity and rates are zeroed and the attitude is
   levelled toward its heading with a 0.1 s time constant. Crashed drones are frozen.

The per-drone loop is a numba kernel (`step_kernel`), see docs/physics.md for the reasons.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from simulator.physics import quaternion as quat
from simulator.physics._numba import jit
from simulator.physics.airframe import Airframe, default_airframe
from simulator.physics.mixer import Mixer
from simulator.physics.wind import Wind, WindConfig

LEVEL_TAU_S = 0.1  # time constant of the attitude levelling of a landed drone

# layout of the packed parameter vector passed to the kernel
P_MASS, P_G, P_JX, P_JY, P_JZ, P_CX, P_CY, P_CZ = 0, 1, 2, 3, 4, 5, 6, 7
P_MOTOR_ALPHA, P_WMIN, P_WMAX, P_DT = 8, 9, 10, 11
P_GROUND, P_CRASH_V, P_CRASH_COS, P_LEVEL_ALPHA = 12, 13, 14, 15
N_PARAMS = 16


@jit
def _euler_rhs(
    wx: float, wy: float, wz: float, tx: float, ty: float, tz: float, jx: float, jy: float, jz: float
) -> tuple[float, float, float]:
    """Body angular acceleration J^-1 (tau - w x J w), rad/s^2, for diagonal J."""
    hx, hy, hz = jx * wx, jy * wy, jz * wz
    return ((tx - (wy * hz - wz * hy)) / jx, (ty - (wz * hx - wx * hz)) / jy, (tz - (wx * hy - wy * hx)) / jz)


@jit
def step_kernel(cmd, pos, vel, q, omega, rotor, sf, landed, crashed, wind, tdist, alloc, p):
    """Advance every drone one step in place (see the module docstring for the model)."""
    n = pos.shape[0]
    m = p[P_MASS]
    g = p[P_G]
    jx, jy, jz = p[P_JX], p[P_JY], p[P_JZ]
    cx, cy, cz = p[P_CX], p[P_CY], p[P_CZ]
    malpha = p[P_MOTOR_ALPHA]
    wmin, wmax = p[P_WMIN], p[P_WMAX]
    dt = p[P_DT]
    gz = p[P_GROUND]
    crash_v = p[P_CRASH_V]
    crash_cos = p[P_CRASH_COS]
    lalpha = p[P_LEVEL_ALPHA]
    s = np.empty(4)
    for i in range(n):
        if crashed[i]:
            continue
        # 1. motors
        for k in range(4):
            c = cmd[i, k]
            if not (c > 0.0):
                c = 0.0
            elif c < wmin:
                c = wmin
            elif c > wmax:
                c = wmax
            w = rotor[i, k] + (c - rotor[i, k]) * malpha
            rotor[i, k] = w
            s[k] = w * w
        # 2. wrench
        thrust = alloc[0, 0] * s[0] + alloc[0, 1] * s[1] + alloc[0, 2] * s[2] + alloc[0, 3] * s[3]
        tx = alloc[1, 0] * s[0] + alloc[1, 1] * s[1] + alloc[1, 2] * s[2] + alloc[1, 3] * s[3] + tdist[i, 0]
        ty = alloc[2, 0] * s[0] + alloc[2, 1] * s[1] + alloc[2, 2] * s[2] + alloc[2, 3] * s[3] + tdist[i, 1]
        tz = alloc[3, 0] * s[0] + alloc[3, 1] * s[1] + alloc[3, 2] * s[2] + alloc[3, 3] * s[3] + tdist[i, 2]
        # 3. forces, attitude at the start of the step
        qw, qx, qy, qz = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
        r01 = 2.0 * (qx * qy - qw * qz)
        r02 = 2.0 * (qx * qz + qw * qy)
        r10 = 2.0 * (qx * qy + qw * qz)
        r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
        r12 = 2.0 * (qy * qz - qw * qx)
        r20 = 2.0 * (qx * qz - qw * qy)
        r21 = 2.0 * (qy * qz + qw * qx)
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
        vx, vy, vz = vel[i, 0], vel[i, 1], vel[i, 2]
        ux, uy, uz = vx - wind[i, 0], vy - wind[i, 1], vz - wind[i, 2]
        # body-frame non-gravity force: drag (R^T v_rel scaled) and thrust along -z_body
        fbx = -cx * (r00 * ux + r10 * uy + r20 * uz)
        fby = -cy * (r01 * ux + r11 * uy + r21 * uz)
        fbz = -cz * (r02 * ux + r12 * uy + r22 * uz) - thrust
        ax = (r00 * fbx + r01 * fby + r02 * fbz) / m
        ay = (r10 * fbx + r11 * fby + r12 * fbz) / m
        az = (r20 * fbx + r21 * fby + r22 * fbz) / m + g
        if landed[i]:
            if az >= 0.0:
                # resting on the ground: held by friction, levelled toward the current heading
                vel[i, 0] = 0.0
                vel[i, 1] = 0.0
                vel[i, 2] = 0.0
                omega[i, 0] = 0.0
                omega[i, 1] = 0.0
                omega[i, 2] = 0.0
                pos[i, 2] = gz
                yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                lw, lz = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
                if qw * lw + qz * lz < 0.0:
                    lw, lz = -lw, -lz
                nw = qw + (lw - qw) * lalpha
                nx = qx - qx * lalpha
                ny = qy - qy * lalpha
                nz = qz + (lz - qz) * lalpha
                nrm = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
                nw, nx, ny, nz = nw / nrm, nx / nrm, ny / nrm, nz / nrm
                q[i, 0], q[i, 1], q[i, 2], q[i, 3] = nw, nx, ny, nz
                # accelerometer at rest reads -g along world down, in body axes
                sf[i, 0] = -g * 2.0 * (nx * nz - nw * ny)
                sf[i, 1] = -g * 2.0 * (ny * nz + nw * nx)
                sf[i, 2] = -g * (1.0 - 2.0 * (nx * nx + ny * ny))
                continue
            landed[i] = False
        sf[i, 0] = fbx / m
        sf[i, 1] = fby / m
        sf[i, 2] = fbz / m
        # 4. translation
        v1x, v1y, v1z = vx + ax * dt, vy + ay * dt, vz + az * dt
        px = pos[i, 0] + 0.5 * (vx + v1x) * dt
        py = pos[i, 1] + 0.5 * (vy + v1y) * dt
        pz = pos[i, 2] + 0.5 * (vz + v1z) * dt
        # 5. rotation: RK4 on Euler's equation, then the exponential map
        w0x, w0y, w0z = omega[i, 0], omega[i, 1], omega[i, 2]
        k1x, k1y, k1z = _euler_rhs(w0x, w0y, w0z, tx, ty, tz, jx, jy, jz)
        h = 0.5 * dt
        k2x, k2y, k2z = _euler_rhs(w0x + h * k1x, w0y + h * k1y, w0z + h * k1z, tx, ty, tz, jx, jy, jz)
        k3x, k3y, k3z = _euler_rhs(w0x + h * k2x, w0y + h * k2y, w0z + h * k2z, tx, ty, tz, jx, jy, jz)
        k4x, k4y, k4z = _euler_rhs(w0x + dt * k3x, w0y + dt * k3y, w0z + dt * k3z, tx, ty, tz, jx, jy, jz)
        d6 = dt / 6.0
        w1x = w0x + d6 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        w1y = w0y + d6 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y)
        w1z = w0z + d6 * (k1z + 2.0 * k2z + 2.0 * k3z + k4z)
        c12 = dt * dt / 12.0
        thx = 0.5 * dt * (w0x + w1x) + c12 * (w0y * w1z - w0z * w1y)
        thy = 0.5 * dt * (w0y + w1y) + c12 * (w0z * w1x - w0x * w1z)
        thz = 0.5 * dt * (w0z + w1z) + c12 * (w0x * w1y - w0y * w1x)
        ang = math.sqrt(thx * thx + thy * thy + thz * thz)
        if ang > 1e-8:
            ew = math.cos(0.5 * ang)
            kk = math.sin(0.5 * ang) / ang
        else:
            ew = 1.0 - ang * ang / 8.0
            kk = 0.5 - ang * ang / 48.0
        ex, ey, ez = thx * kk, thy * kk, thz * kk
        nw = qw * ew - qx * ex - qy * ey - qz * ez
        nx = qw * ex + qx * ew + qy * ez - qz * ey
        ny = qw * ey - qx * ez + qy * ew + qz * ex
        nz = qw * ez + qx * ey - qy * ex + qz * ew
        nrm = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        nw, nx, ny, nz = nw / nrm, nx / nrm, ny / nrm, nz / nrm
        # 6. ground contact
        if pz >= gz:
            tilt_cos = 1.0 - 2.0 * (nx * nx + ny * ny)
            if v1z > crash_v or tilt_cos < crash_cos:
                crashed[i] = True
                v1x = v1y = v1z = 0.0
                w1x = w1y = w1z = 0.0
                for k in range(4):
                    rotor[i, k] = 0.0
                sf[i, 0] = -g * 2.0 * (nx * nz - nw * ny)
                sf[i, 1] = -g * 2.0 * (ny * nz + nw * nx)
                sf[i, 2] = -g * tilt_cos
            else:
                if v1z > 0.0:
                    v1z = 0.0
                if az >= 0.0:
                    landed[i] = True
                    v1x = v1y = v1z = 0.0
                    w1x = w1y = w1z = 0.0
            pz = gz
        pos[i, 0], pos[i, 1], pos[i, 2] = px, py, pz
        vel[i, 0], vel[i, 1], vel[i, 2] = v1x, v1y, v1z
        omega[i, 0], omega[i, 1], omega[i, 2] = w1x, w1y, w1z
        q[i, 0], q[i, 1], q[i, 2], q[i, 3] = nw, nx, ny, nz


def pack_params(airframe: Airframe, dt_s: float, ground_z_m: float) -> np.ndarray:
    """The kernel's parameter vector (see the P_* indices)."""
    p = np.zeros(N_PARAMS)
    p[P_MASS] = airframe.mass_kg
    p[P_G] = airframe.gravity_mps2
    p[P_JX], p[P_JY], p[P_JZ] = airframe.inertia_diag_kgm2
    p[P_CX], p[P_CY], p[P_CZ] = airframe.drag_body_Ns_per_m
    p[P_MOTOR_ALPHA] = 1.0 - math.exp(-dt_s / airframe.motor_tau_s)
    p[P_WMIN] = airframe.omega_min_radps
    p[P_WMAX] = airframe.omega_max_radps
    p[P_DT] = dt_s
    p[P_GROUND] = ground_z_m
    p[P_CRASH_V] = airframe.crash_speed_mps
    p[P_CRASH_COS] = math.cos(math.radians(airframe.crash_tilt_deg))
    p[P_LEVEL_ALPHA] = 1.0 - math.exp(-dt_s / LEVEL_TAU_S)
    return p


class QuadPhysics:
    """N quadrotors stepped together. State arrays are attributes updated in place (stable views).

    Arrays: pos_ned_m (n,3), vel_ned_mps (n,3), quat_wxyz (n,4), omega_body_radps (n,3),
    rotor_omega_radps (n,4), specific_force_body_mps2 (n,3) (accelerometer: non-gravity force / m,
    body FRD; about (0, 0, -g) at hover or at rest), landed (n,) bool, crashed (n,) bool,
    wind_ned_mps (n,3), torque_disturbance_body_Nm (n,3) (true D_i; writable when wind is None).
    Scalars: t_s (simulation time, s), step_count.

    All drones start at rest, level, on the ground at the origin; place them with `reset_drone`.
    """

    def __init__(
        self,
        airframe: Airframe | None,
        n: int,
        dt_s: float = 0.002,
        wind: Wind | WindConfig | Mapping[str, Any] | None = None,
        seed: int = 0,
        ground_z_m: float = 0.0,
    ) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        if not (math.isfinite(dt_s) and 0 < dt_s <= 0.05):
            raise ValueError(f"dt_s must be in (0, 0.05] s, got {dt_s}")
        self.airframe = airframe if airframe is not None else default_airframe()
        self.n = int(n)
        self.dt_s = float(dt_s)
        self.ground_z_m = float(ground_z_m)
        self.seed = seed
        self.mixer = Mixer(self.airframe)
        self._alloc = np.ascontiguousarray(self.mixer.allocation)
        self._params = pack_params(self.airframe, self.dt_s, self.ground_z_m)

        self.pos_ned_m = np.zeros((n, 3))
        self.pos_ned_m[:, 2] = self.ground_z_m
        self.vel_ned_mps = np.zeros((n, 3))
        self.quat_wxyz = quat.identity(n)
        self.omega_body_radps = np.zeros((n, 3))
        self.rotor_omega_radps = np.zeros((n, 4))
        self.specific_force_body_mps2 = np.zeros((n, 3))
        self.specific_force_body_mps2[:, 2] = -self.airframe.gravity_mps2
        self.landed = np.ones(n, dtype=bool)
        self.crashed = np.zeros(n, dtype=bool)
        self.step_count = 0
        self.t_s = 0.0

        if wind is None:
            self.wind: Wind | None = None
            self.wind_ned_mps = np.zeros((n, 3))
            self.torque_disturbance_body_Nm = np.zeros((n, 3))
        else:
            self.wind = wind if isinstance(wind, Wind) else Wind(wind, n, seed)
            if self.wind.n != n:
                raise ValueError(f"wind model is for {self.wind.n} drones, physics has {n}")
            self.wind_ned_mps = self.wind.wind_ned_mps
            self.torque_disturbance_body_Nm = self.wind.torque_body_Nm

    # ---- stepping -----------------------------------------------------------------------
    def step(self, rotor_cmd_radps: np.ndarray) -> None:
        """Advance one fixed step dt_s with rotor speed commands (n, 4) rad/s (held over the step)."""
        cmd = np.ascontiguousarray(rotor_cmd_radps, dtype=np.float64)  # one kernel specialisation
        if cmd.shape != (self.n, 4):
            raise ValueError(f"rotor_cmd_radps must have shape ({self.n}, 4), got {cmd.shape}")
        if self.wind is not None:
            self.wind.step(self.dt_s)
        step_kernel(
            cmd,
            self.pos_ned_m,
            self.vel_ned_mps,
            self.quat_wxyz,
            self.omega_body_radps,
            self.rotor_omega_radps,
            self.specific_force_body_mps2,
            self.landed,
            self.crashed,
            self.wind_ned_mps,
            self.torque_disturbance_body_Nm,
            self._alloc,
            self._params,
        )
        self.step_count += 1
        self.t_s = self.step_count * self.dt_s

    # ---- state changes ------------------------------------------------------------------
    def reset_drone(
        self,
        i: int,
        pos_ned_m: np.ndarray,
        yaw_rad: float = 0.0,
        vel_ned_mps: np.ndarray | None = None,
    ) -> None:
        """Place drone i level at pos_ned_m with heading yaw_rad, not crashed.

        On (or below) the ground: clamped to the ground, at rest, rotors stopped, landed.
        In the air: given velocity (default 0), rotors at hover speed (so a drone spawned in
        flight does not drop while its motors spin up), not landed.
        """
        p = np.asarray(pos_ned_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)) or not math.isfinite(yaw_rad):
            raise ValueError("reset_drone: position and yaw must be finite")
        on_ground = p[2] >= self.ground_z_m - 1e-6
        self.pos_ned_m[i] = p
        self.quat_wxyz[i] = quat.from_yaw(yaw_rad)
        self.omega_body_radps[i] = 0.0
        self.crashed[i] = False
        self.specific_force_body_mps2[i] = (0.0, 0.0, -self.airframe.gravity_mps2)
        if on_ground:
            self.pos_ned_m[i, 2] = self.ground_z_m
            self.vel_ned_mps[i] = 0.0
            self.rotor_omega_radps[i] = 0.0
            self.landed[i] = True
        else:
            v = np.zeros(3) if vel_ned_mps is None else np.asarray(vel_ned_mps, dtype=float).reshape(3)
            if not np.all(np.isfinite(v)):
                raise ValueError("reset_drone: velocity must be finite")
            self.vel_ned_mps[i] = v
            self.rotor_omega_radps[i] = self.airframe.hover_omega_radps
            self.landed[i] = False
        if self.wind is not None:
            mask = np.zeros(self.n, dtype=bool)
            mask[i] = True
            self.wind.reset(mask)

    def set_crashed(self, mask: np.ndarray) -> None:
        """Mark drones crashed (OR with the current flags) and freeze them where they are.

        Only `reset_drone` clears the flag.
        """
        m = np.asarray(mask, dtype=bool).reshape(self.n)
        self.crashed |= m
        self.vel_ned_mps[m] = 0.0
        self.omega_body_radps[m] = 0.0
        self.rotor_omega_radps[m] = 0.0

    # ---- derived ------------------------------------------------------------------------
    def wrench(self) -> tuple[np.ndarray, np.ndarray]:
        """(thrust_N (n,), rotor torque_body_Nm (n, 3)) from the current rotor speeds (no disturbance)."""
        return self.mixer.rotor_to_wrench(self.rotor_omega_radps)

    @property
    def thrust_N(self) -> np.ndarray:
        """Total rotor thrust (n,) N along -z_body."""
        return self.wrench()[0]

    @property
    def torque_body_Nm(self) -> np.ndarray:
        """Rotor torque (n, 3) N m, body FRD (the disturbance is in torque_disturbance_body_Nm)."""
        return self.wrench()[1]

    @property
    def disturbance_accel_radps2(self) -> np.ndarray:
        """The torque disturbance as angular acceleration J^-1 D (n, 3) rad/s^2 (the paper's D_i)."""
        return self.torque_disturbance_body_Nm / np.asarray(self.airframe.inertia_diag_kgm2)

    @property
    def hover_omega_radps(self) -> float:
        return self.airframe.hover_omega_radps

    def euler_rpy_rad(self) -> np.ndarray:
        """ZYX Euler angles (n, 3) [roll, pitch, yaw] rad, for reporting."""
        return quat.to_euler(self.quat_wxyz)
