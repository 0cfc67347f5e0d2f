"""B-spline leader trajectory: near the waypoints, limits, clearance refit."""

from __future__ import annotations

import numpy as np

from fleet.planners.bspline import SplineConfig, fit_trajectory
from simulator.worlds.obstacles import ObstacleSet


def zigzag() -> np.ndarray:
    return np.array([[0, 0, -5], [4, 0, -5], [8, 4, -5], [12, 4, -5], [16, 8, -6], [20, 8, -6]], dtype=float)


def test_passes_near_waypoints_and_respects_limits() -> None:
    cfg = SplineConfig(v_max_mps=2.0, a_max_mps2=1.0, smoothing_m2=0.2)
    traj, rep = fit_trajectory(zigzag(), cfg)
    assert rep.max_waypoint_dev_m < 1.0
    assert rep.max_speed_mps <= 2.0 + 1e-6 and rep.max_accel_mps2 < 1.2
    p0, v0, _ = traj.sample(0.0)
    pe, ve, _ = traj.sample(traj.duration_s + 5.0)
    np.testing.assert_allclose(p0, zigzag()[0], atol=0.5)
    np.testing.assert_allclose(pe, zigzag()[-1], atol=0.5)
    assert np.linalg.norm(v0) < 1e-9 and np.linalg.norm(ve) == 0.0
    t = np.linspace(0, traj.duration_s, 400)
    p, v, _ = traj.sample(t)
    np.testing.assert_allclose(np.gradient(p, t, axis=0)[20:-20], v[20:-20], atol=0.1)  # v = dp/dt (ends: coarse table)


def test_refits_until_clear_of_obstacle() -> None:
    cfg = SplineConfig(smoothing_m2=5.0, clearance_margin_m=0.3)
    smooth, _ = fit_trajectory(zigzag(), cfg)
    # a small sphere where the heavily smoothed curve cuts the corner, away from the waypoint polyline
    w = zigzag()
    seg = np.linspace(0, 1, 50)[:, None, None]
    poly = (w[:-1][None] + seg * (w[1:] - w[:-1])[None]).reshape(-1, 3)
    dev = np.min(np.linalg.norm(smooth.p[:, None] - poly[None], axis=-1), axis=1)
    k = int(np.argmax(dev))
    assert dev[k] > 0.8
    obs = ObstacleSet.from_dict({"sphere": [{"center_ned_m": smooth.p[k].tolist(), "radius_m": 0.25 * dev[k]}]})
    traj, rep = fit_trajectory(w, cfg, obs)
    assert obs.min_distance(smooth.p).min() < 0.0  # the first fit would hit it
    assert rep.refits >= 1 and rep.min_clearance_m >= 0.3
    assert obs.min_distance(traj.p).min() >= 0.3
