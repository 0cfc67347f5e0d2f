"""Vectorised quaternion and rotation helpers.

Convention (docs/architecture.md): q = [w, x, y, z], Hamilton product, unit norm, rotating body FRD
vectors into world NED: v_world = q * v_body * conj(q) = R(q) @ v_body. Euler angles are ZYX
(yaw psi about z, then pitch theta about the new y, then roll phi about the new x), radians.
Every function takes arrays with a trailing axis of 4 (quaternions) or 3 (vectors) and any
leading shape, broadcasting like numpy.
"""

from __future__ import annotations

import math

import numpy as np

_EPS = 1e-12


def identity(n: int | None = None) -> np.ndarray:
    """Identity quaternion, shape (4,) or (n, 4)."""
    q = np.zeros((4,) if n is None else (n, 4))
    q[..., 0] = 1.0
    return q


def normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s); a zero quaternion becomes the identity."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    out = np.where(norm > _EPS, q / np.where(norm > _EPS, norm, 1.0), 0.0)
    out[..., 0] = np.where(norm[..., 0] > _EPS, out[..., 0], 1.0)
    return out


def canonical(q: np.ndarray) -> np.ndarray:
    """Same rotation with w >= 0 (q and -q are the same rotation)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0.0, -q, q)


def conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate = inverse for unit quaternions (world->body rotation)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product q1 * q2 (apply q2 first, then q1, when rotating vectors)."""
    q1 = np.asarray(q1, dtype=float)
    q2 = np.asarray(q2, dtype=float)
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def to_rotation_matrix(q: np.ndarray) -> np.ndarray:
    """R (..., 3, 3) with v_world = R @ v_body (q assumed unit)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def from_rotation_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w >= 0) from rotation matrices (..., 3, 3) (Shepperd's method, stable)."""
    r = np.asarray(r, dtype=float)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack(
        [
            np.stack(
                [
                    1 + tr,
                    r[..., 2, 1] - r[..., 1, 2],
                    r[..., 0, 2] - r[..., 2, 0],
                    r[..., 1, 0] - r[..., 0, 1],
                ],
                axis=-1,
            ),
            np.stack(
                [
                    r[..., 2, 1] - r[..., 1, 2],
                    1 + m00 - m11 - m22,
                    r[..., 0, 1] + r[..., 1, 0],
                    r[..., 0, 2] + r[..., 2, 0],
                ],
                axis=-1,
            ),
            np.stack(
                [
                    r[..., 0, 2] - r[..., 2, 0],
                    r[..., 0, 1] + r[..., 1, 0],
                    1 - m00 + m11 - m22,
                    r[..., 1, 2] + r[..., 2, 1],
                ],
                axis=-1,
            ),
            np.stack(
                [
                    r[..., 1, 0] - r[..., 0, 1],
                    r[..., 0, 2] + r[..., 2, 0],
                    r[..., 1, 2] + r[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                axis=-1,
            ),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4); candidate k has component k = 1 + (diag combo), the largest is best
    k = np.argmax(np.stack([tr, m00, m11, m22], axis=-1), axis=-1)
    q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    return canonical(normalize(q))


def rotate_body_to_world(q: np.ndarray, v_body: np.ndarray) -> np.ndarray:
    """v_world = R(q) v_body."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v_body, dtype=float)
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + q[..., :1] * t + np.cross(u, t)


def rotate_world_to_body(q: np.ndarray, v_world: np.ndarray) -> np.ndarray:
    """v_body = R(q)^T v_world."""
    return rotate_body_to_world(conjugate(q), v_world)


def from_euler(roll_rad: np.ndarray, pitch_rad: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Quaternion from ZYX Euler angles: q = q_z(yaw) * q_y(pitch) * q_x(roll)."""
    hr = 0.5 * np.asarray(roll_rad, dtype=float)
    hp = 0.5 * np.asarray(pitch_rad, dtype=float)
    hy = 0.5 * np.asarray(yaw_rad, dtype=float)
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def to_euler(q: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (..., 3) = [roll, pitch, yaw] rad; pitch in [-pi/2, pi/2]."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - x * z), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def yaw(q: np.ndarray) -> np.ndarray:
    """Heading (ZYX yaw) in rad, (-pi, pi]."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def from_yaw(yaw_rad: np.ndarray | float) -> np.ndarray:
    """Level attitude with the given heading."""
    h = 0.5 * np.asarray(yaw_rad, dtype=float)
    z = np.zeros_like(h)
    return np.stack([np.cos(h), z, z, np.sin(h)], axis=-1)


def tilt_rad(q: np.ndarray) -> np.ndarray:
    """Angle between body z (down) and world z (down), rad: 0 level, pi upside down."""
    q = np.asarray(q, dtype=float)
    r22 = 1 - 2 * (q[..., 1] ** 2 + q[..., 2] ** 2)
    return np.arccos(np.clip(r22, -1.0, 1.0))


def to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad, angle in [0, pi]) of q (shortest rotation, w >= 0)."""
    q = canonical(q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    # angle / s -> 2 / w as s -> 0 (series keeps it exact near identity)
    scale = np.where(s > 1e-9, angle / np.where(s > 1e-9, s, 1.0), 2.0 / np.maximum(q[..., 0], _EPS))
    return v * scale[..., None]


def from_rotvec(rv: np.ndarray) -> np.ndarray:
    """Quaternion of rotation vector rv (axis * angle, rad): the exponential map."""
    rv = np.asarray(rv, dtype=float)
    angle = np.linalg.norm(rv, axis=-1)
    half = 0.5 * angle
    # sin(half)/angle with a Taylor fallback near zero
    k = np.where(angle > 1e-8, np.sin(half) / np.where(angle > 1e-8, angle, 1.0), 0.5 - angle**2 / 48.0)
    return np.concatenate([np.cos(half)[..., None], rv * k[..., None]], axis=-1)


def to_axis_angle(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit axis (..., 3), angle (...) in [0, pi] rad); axis is x for a zero rotation."""
    rv = to_rotvec(q)
    angle = np.linalg.norm(rv, axis=-1)
    axis = np.where(angle[..., None] > 1e-12, rv / np.maximum(angle, 1e-300)[..., None], [1.0, 0.0, 0.0])
    return axis, angle


def error(q: np.ndarray, q_sp: np.ndarray) -> np.ndarray:
    """Attitude error quaternion q_e = conj(q) * q_sp, in the body frame, w >= 0 (shortest way).

    q_e rotates the current body frame onto the setpoint frame; `to_rotvec(error(q, q_sp))` is the
    body-axis rotation (rad) an attitude controller should drive to zero.
    """
    return canonical(multiply(conjugate(q), q_sp))


def angle_between(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Smallest rotation angle (rad, [0, pi]) taking attitude q1 to q2."""
    d = np.abs(np.sum(np.asarray(q1, dtype=float) * np.asarray(q2, dtype=float), axis=-1))
    return 2.0 * np.arccos(np.clip(d, -1.0, 1.0))


def wrap_pi(a: np.ndarray | float) -> np.ndarray:
    """Angles (rad) wrapped to (-pi, pi], the interval of atan2 and of `yaw`."""
    return -((-np.asarray(a) + np.pi) % (2 * np.pi) - np.pi)


# ---- scalar fast paths (one drone, plain floats; tests keep them equal to the vectorised ones) ----
def from_euler_one(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """`from_euler` for one attitude, in math-module floats: (4,) wxyz."""
    cf, sf = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    ct, st = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cp, sp = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array([cp * ct * cf + sp * st * sf, cp * ct * sf - sp * st * cf,
                     cp * st * cf + sp * ct * sf, sp * ct * cf - cp * st * sf])


def to_euler_one(q: np.ndarray) -> np.ndarray:
    """`to_euler(normalize(q))` for one quaternion, in math-module floats: (3,) [roll, pitch, yaw]."""
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw_ = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw_])


def wrap_pi_one(a: float) -> float:
    """`wrap_pi` for one float."""
    return -((-a + math.pi) % (2 * math.pi) - math.pi)
