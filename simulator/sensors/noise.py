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
from simulator.physics._numba import jit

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
        q = perturb_attitude(truth.quat_wxyz, noise[:, 6:9] * s[:, 2:3])
        gyro = truth.omega_body_radps + noise[:, 9:12] * s[:, 3:4]
        acc = truth.specific_force_body_mps2 + noise[:, 12:15] * s[:, 4:5]
        baro = -truth.pos_ned_m[:, 2] + noise[:, 15] * s[:, 5]
        return Measured(pos, vel, q, gyro, acc, baro)


def perturb_attitude_reference(quat_wxyz: np.ndarray, rotvec_rad: np.ndarray) -> np.ndarray:
    """The true attitude (k,4) turned by a body-frame rotation vector (k,3), renormalised, w >= 0."""
    q = quat.multiply(quat_wxyz, quat.from_rotvec(rotvec_rad))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)  # canonical sign, w >= 0
    return q


def perturb_attitude(quat_wxyz: np.ndarray, rotvec_rad: np.ndarray) -> np.ndarray:
    """`perturb_attitude_reference`, bit-identical: sin and cos from numpy, the rest (the exponential
    map's scaling, the Hamilton product, the norm summed in numpy's order) in one compiled pass
    instead of ~40 numpy calls on (k, 4) arrays."""
    angle = np.linalg.norm(rotvec_rad, axis=-1)
    half = 0.5 * angle
    out = np.empty((rotvec_rad.shape[0], 4))
    _perturb_kernel(np.ascontiguousarray(quat_wxyz, dtype=float), np.ascontiguousarray(rotvec_rad, dtype=float),
                    angle, np.sin(half), np.cos(half), out)
    return out


@jit
def _perturb_kernel(q_true, rv, angle, sin_half, cos_half, out):
    for r in range(out.shape[0]):
        a = angle[r]
        k = sin_half[r] / a if a > 1e-8 else 0.5 - a * a / 48.0  # quat.from_rotvec's Taylor fallback
        w2, x2, y2, z2 = cos_half[r], rv[r, 0] * k, rv[r, 1] * k, rv[r, 2] * k
        w1, x1, y1, z1 = q_true[r, 0], q_true[r, 1], q_true[r, 2], q_true[r, 3]
        qw = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
        qx = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
        qy = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
        qz = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
        nrm = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)  # np.linalg.norm: squares summed in order
        qw, qx, qy, qz = qw / nrm, qx / nrm, qy / nrm, qz / nrm
        sign = -1.0 if qw < 0.0 else 1.0
        out[r, 0] = qw * sign
        out[r, 1] = qx * sign
        out[r, 2] = qy * sign
        out[r, 3] = qz * sign
