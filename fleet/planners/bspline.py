"""B-spline smoothing of the planner's cell path into a timed leader trajectory (paper 002).

The paper fits P_0(t) = sum_m P_0^m R_{m,l}(t) through the Q-learning waypoints and says no more.
Here: a smoothing parametric B-spline (scipy.interpolate.splprep, degree 3, chord-length
parameter) is fitted through the waypoint cell centres (NED m); the curve is then time-parameterised
along its arc length with a speed profile that respects v_max_mps, the tangential acceleration and
the lateral limit v^2 kappa, each a_max_mps2 / sqrt(2) so |a| <= a_max_mps2 (forward/backward
pass), starting at v0 and ending at rest. Clearance: the densely sampled curve is checked against
the obstacles; while its clearance is below `clearance_margin_m` the smoothing is divided by 4 and
the spline refitted, ending with an interpolating spline (s = 0) through every waypoint.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from scipy.interpolate import splev, splprep

from simulator.worlds.obstacles import ObstacleSet


@dataclass(frozen=True)
class SplineConfig:
    """Spline/timing parameters (scenario section [formation.spline])."""

    v_max_mps: float = 2.0
    a_max_mps2: float = 1.0
    smoothing_m2: float = 1.0  # splprep s = smoothing_m2 * number of waypoints (m^2)
    clearance_margin_m: float = 2.0  # minimum distance of the leader curve to any obstacle
    max_refits: int = 4
    samples_per_m: float = 10.0  # tabulation density along the arc

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> SplineConfig:
        data = dict(data or {})
        known = {f.name: f for f in fields(cls)}
        bad = sorted(set(data) - set(known))
        if bad:
            raise ValueError(f"spline: unknown key(s) {bad}; known: {sorted(known)}")
        kwargs: dict[str, Any] = {k: (int(v) if known[k].type in ("int", int) else float(v)) for k, v in data.items()}
        return cls(**kwargs)


@dataclass
class FitReport:
    min_clearance_m: float  # +inf without obstacles
    smoothing_used: float
    refits: int
    length_m: float
    duration_s: float
    max_speed_mps: float
    max_accel_mps2: float
    max_waypoint_dev_m: float  # largest distance from a waypoint to the curve


class LeaderTrajectory:
    """Tabulated p(t), v(t), a(t) (NED; m, m/s, m/s^2) for t in [0, duration_s]; clamped outside."""

    def __init__(self, t: np.ndarray, p: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        self.t, self.p, self.v, self.a = t, p, v, a
        self.duration_s = float(t[-1])

    def sample(self, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) at time(s) t_s: shape (3,) for a scalar, (m, 3) for an array."""
        tt = np.atleast_1d(np.asarray(t_s, dtype=float))
        p = np.stack([np.interp(tt, self.t, self.p[:, k]) for k in range(3)], axis=-1)
        v = np.stack([np.interp(tt, self.t, self.v[:, k]) for k in range(3)], axis=-1)
        a = np.stack([np.interp(tt, self.t, self.a[:, k]) for k in range(3)], axis=-1)
        out = (tt < self.t[0]) | (tt > self.t[-1])
        v[out] = 0.0
        a[out] = 0.0
        if np.ndim(t_s) == 0:
            return p[0], v[0], a[0]
        return p, v, a


def _speed_profile(s: np.ndarray, kappa: np.ndarray, v_max: float, a_max: float, v0: float) -> np.ndarray:
    """Speed (m/s) along arc length s with lateral, tangential and end limits (forward/backward pass)."""
    v = np.minimum(v_max, np.sqrt(a_max / np.maximum(kappa, 1e-9)))
    v[0] = min(v0, v[0])
    v[-1] = 0.0
    ds = np.diff(s)
    for i in range(len(v) - 1):
        v[i + 1] = min(v[i + 1], np.sqrt(v[i] ** 2 + 2 * a_max * ds[i]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * a_max * ds[i]))
    return v


def _dedupe(w: np.ndarray) -> np.ndarray:
    keep = np.ones(len(w), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(w, axis=0), axis=1) > 1e-9
    return w[keep]


def fit_trajectory(
    waypoints_ned_m: np.ndarray,
    config: SplineConfig | None = None,
    obstacles: ObstacleSet | None = None,
    v0_mps: float = 0.0,
) -> tuple[LeaderTrajectory, FitReport]:
    """Smooth waypoints (L, 3) NED into a timed trajectory; refit with less smoothing if too close."""
    cfg = config or SplineConfig()
    w = _dedupe(np.asarray(waypoints_ned_m, dtype=float).reshape(-1, 3))
    if len(w) < 2:
        t = np.array([0.0, 1e-3])
        z = np.zeros((2, 3))
        traj = LeaderTrajectory(t, np.repeat(w[:1], 2, axis=0), z, z)
        return traj, FitReport(np.inf, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0)
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))])
    u = chord / chord[-1]
    k = int(min(3, len(w) - 1))
    smooth = cfg.smoothing_m2 * len(w)
    refits = 0
    while True:
        tck, _ = splprep(w.T, u=u, k=k, s=smooth)
        n_s = max(200, int(cfg.samples_per_m * chord[-1]))
        uu = np.linspace(0.0, 1.0, n_s)
        c = np.array(splev(uu, tck)).T
        clear = obstacles.min_distance(c).min() if obstacles is not None and obstacles.count else np.inf
        if clear >= cfg.clearance_margin_m or smooth == 0.0:
            break
        refits += 1
        smooth = 0.0 if refits >= cfg.max_refits else smooth / 4.0
    d1 = np.array(splev(uu, tck, der=1)).T  # dC/du
    d2 = np.array(splev(uu, tck, der=2)).T if k >= 2 else np.zeros_like(d1)
    sp = np.linalg.norm(d1, axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    kappa = np.linalg.norm(np.cross(d1, d2), axis=1) / np.maximum(sp, 1e-9) ** 3
    # tangential and lateral limits a_max/sqrt(2) each, so that |a| <= a_max_mps2 (up to sampling error)
    vel = _speed_profile(s, kappa, cfg.v_max_mps, cfg.a_max_mps2 / np.sqrt(2.0), v0_mps)
    dt = 2.0 * np.diff(s) / np.maximum(vel[:-1] + vel[1:], 1e-9)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    u_dot = vel / np.maximum(sp, 1e-9)
    u_ddot = np.gradient(u_dot, t)
    v = d1 * u_dot[:, None]
    a = d2 * (u_dot**2)[:, None] + d1 * u_ddot[:, None]
    traj = LeaderTrajectory(t, c, v, a)
    dev = np.min(np.linalg.norm(w[:, None, :] - c[None], axis=-1), axis=1).max()
    rep = FitReport(
        min_clearance_m=float(clear), smoothing_used=float(smooth), refits=refits, length_m=float(s[-1]),
        duration_s=float(t[-1]), max_speed_mps=float(np.linalg.norm(v, axis=1).max()),
        max_accel_mps2=float(np.linalg.norm(a, axis=1).max()), max_waypoint_dev_m=float(dev),
    )  # fmt: skip
    return traj, rep
