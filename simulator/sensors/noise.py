"""Sensor noise model: the only path from ground truth to what leaves the simulator.

White Gaussian noise, vectorised over drones, from one seeded numpy Generator. Standard deviations
are parameters (SENS_*, per drone). Frames: world NED, body FRD, quaternions wxyz body->world.
Attitude noise is a small body-frame rotation (rotation vector ~ N(0, SENS_ATT_STD^2 I)) applied to
the true quaternion, so ATTITUDE and ATTITUDE_QUATERNION carry the same noisy attitude.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator.autopilot.params import ParamDef
from simulator.physics import quaternion as quat

SENS_PARAM_DEFS: list[ParamDef] = [
    ParamDef("SENS_POS_STD", 0.05, 0.0, 100.0, doc="position noise std per axis, m"),
    ParamDef("SENS_VEL_STD", 0.05, 0.0, 100.0, doc="velocity noise std per axis, m/s"),
    ParamDef("SENS_ATT_STD", 0.003, 0.0, 1.0, doc="attitude noise std per axis (rotation vector), rad"),
    ParamDef("SENS_GYR_STD", 0.005, 0.0, 10.0, doc="gyro noise std per axis, rad/s"),
    ParamDef("SENS_ACC_STD", 0.05, 0.0, 50.0, doc="accelerometer noise std per axis, m/s^2"),
    ParamDef("SENS_BARO_STD", 0.1, 0.0, 100.0, doc="barometric altitude noise std, m"),
]
STD_NAMES: tuple[str, ...] = tuple(d.name for d in SENS_PARAM_DEFS)
STD_DEFAULTS: tuple[float, ...] = tuple(d.default for d in SENS_PARAM_DEFS)


@dataclass
class Truth:
    """True state of k drones (rows), NED/FRD, SI units."""

    pos_ned_m: np.ndarray  # (k, 3)
    vel_ned_mps: np.ndarray  # (k, 3)
    quat_wxyz: np.ndarray  # (k, 4)
    omega_body_radps: np.ndarray  # (k, 3)
    specific_force_body_mps2: np.ndarray  # (k, 3)


@dataclass
class Measured:
    """Noisy measurements of k drones; baro_alt_m is the noisy height above the world origin (-z), m."""

    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    quat_wxyz: np.ndarray
    omega_body_radps: np.ndarray
    specific_force_body_mps2: np.ndarray
    baro_alt_m: np.ndarray  # (k,)


class SensorModel:
    """Seeded white-noise sensor model for n drones.

    `measure(rows, truth, std)` draws noise for the drones `rows` (indices into 0..n-1) with the
    per-drone standard deviations `std` (n, 6) in STD_NAMES order. A zero std gives exact truth.
    """

    def __init__(self, n: int, seed: int = 0) -> None:
        self.n = n
        self.rng = np.random.default_rng(seed)

    def measure(self, rows: np.ndarray, truth: Truth, std: np.ndarray) -> Measured:
        k = len(rows)
        s = std[rows]  # (k, 6)
        noise = self.rng.standard_normal((k, 16))
        pos = truth.pos_ned_m + noise[:, 0:3] * s[:, 0:1]
        vel = truth.vel_ned_mps + noise[:, 3:6] * s[:, 1:2]
        dq = quat.from_rotvec(noise[:, 6:9] * s[:, 2:3])
        q = quat.multiply(truth.quat_wxyz, dq)  # body-frame perturbation
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)  # canonical sign, w >= 0
        gyro = truth.omega_body_radps + noise[:, 9:12] * s[:, 3:4]
        acc = truth.specific_force_body_mps2 + noise[:, 12:15] * s[:, 4:5]
        baro = -truth.pos_ned_m[:, 2] + noise[:, 15] * s[:, 5]
        return Measured(pos, vel, q, gyro, acc, baro)
