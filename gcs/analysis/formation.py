"""Formation mission (paper 002) metrics and figures: pure functions on a dict of arrays.

Input `run` (a plain dict; NED metres, sim seconds; k samples, n drones). Required:
    times   (k,)        sample times
    pos     (k, n, 3)   true positions
Optional (a metric whose inputs are missing is None):
    vel                  (k, n, 3) true velocities
    offsets_ned_m        (n, 3) formation slots (default: the formation controller's default slots)
    ctrl                 {name: (k, n)} controller metrics per drone (fleet BatchResult.ctrl_metrics or the
                         companions' JSON lines): formation_err_m, leader_ref_{n,e,d}_m, plan_episodes,
                         replan_episodes, plan_train_wall_s, replan_wall_s
    truth                {name: (k, n[, 3])} world/physics truth: obstacle_clearance_m (k, n),
                         torque_disturbance_body_Nm (k, n, 3), eso_disturbance_Nm (k, n, 3) (the ESO's J D_hat, its
                         AttitudeController.telemetry() as truth.npz records it), att_err_rad (k, n)
    collisions           int (simulator count); else counted as clearance < drone_radius_m or pair
                         distance < 2 drone_radius_m (events, per drone / pair)
    drone_radius_m       float, default 0.25
    obstacles            simulator.worlds.obstacles.ObstacleSet (for the 3-D plot)
    raw_path_ned_m       (L, 3) Q-learning cell-centre path;  spline_ned_m (m, 3) sampled leader spline
    t_mission_s          only samples at or after this time count (default times[0])

metrics(run) -> dict with collisions, min_obstacle_clearance_m, min_distance_m, formation_error_rms_m,
tracking_error_rms_m, eso_error_rms, planner_episodes, planner_time_s (+ a few extras).
formation error: per drone |(P_i - o_i) - mean_j (P_j - o_j)| (shape only); tracking error: per drone
|P_i - P_0(t) - o_i| against the virtual leader reference P_0 (leader_ref_*_m of the planner drone 0).
eso_error_rms: RMS over samples and drones of |D_hat - D| (N m); eso_error_rms_lowpass_0p5s the same after
a 0.5 s moving average of D_hat - D (the raw estimate carries high-frequency model mismatch).
plots(run, out_dir) writes small PNGs and returns their paths.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

# report.md's formation rows: shape error, obstacle clearance, planner cost, ESO estimate
KEY_METRICS = ("formation_error_rms_m", "formation_error_max_m", "tracking_error_rms_m", "min_obstacle_clearance_m",
               "planner_episodes", "planner_time_s", "eso_error_rms")
DEFAULT_OFFSETS = np.array([[0.0, 0.0, 0.0], [-3.0, -3.0, 0.0], [-3.0, 3.0, 0.0], [3.0, -3.0, 0.0], [3.0, 3.0, 0.0]])


def _mask(run: dict[str, Any]) -> np.ndarray:
    t = np.asarray(run["times"], dtype=float)
    return t >= float(run.get("t_mission_s", t[0] if len(t) else 0.0)) - 1e-9


def _offsets(run: dict[str, Any], n: int) -> np.ndarray:
    o = np.asarray(run.get("offsets_ned_m", DEFAULT_OFFSETS), dtype=float).reshape(-1, 3)
    out = np.zeros((n, 3))
    out[: min(n, len(o))] = o[:n]
    return out


def formation_error(run: dict[str, Any]) -> np.ndarray:
    """(k, n) shape error |(P_i - o_i) - mean_j (P_j - o_j)| (m)."""
    pos = np.asarray(run["pos"], dtype=float)
    rel = pos - _offsets(run, pos.shape[1])[None]
    return np.linalg.norm(rel - rel.mean(axis=1, keepdims=True), axis=-1)


def leader_reference(run: dict[str, Any]) -> np.ndarray | None:
    """(k, 3) virtual-leader reference P_0(t) from drone 0's controller metrics, or None."""
    c = run.get("ctrl") or {}
    if not all(f"leader_ref_{a}_m" in c for a in "ned"):
        return None
    return np.stack([np.asarray(c[f"leader_ref_{a}_m"], dtype=float)[:, 0] for a in "ned"], axis=1)


def tracking_error(run: dict[str, Any]) -> np.ndarray | None:
    """(k, n) |P_i - P_0(t) - o_i| (m), or None without the leader reference."""
    ref = leader_reference(run)
    if ref is None:
        return None
    pos = np.asarray(run["pos"], dtype=float)
    return np.linalg.norm(pos - ref[:, None] - _offsets(run, pos.shape[1])[None], axis=-1)


def pair_distance_min(run: dict[str, Any]) -> np.ndarray:
    """(k,) minimum inter-drone distance (m) per sample (inf for one drone)."""
    pos = np.asarray(run["pos"], dtype=float)
    n = pos.shape[1]
    if n < 2:
        return np.full(len(pos), np.inf)
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1) + np.where(np.eye(n, dtype=bool), np.inf, 0.0)
    return d.reshape(len(pos), -1).min(axis=1)


def eso_error(run: dict[str, Any]) -> np.ndarray | None:
    """(k, n) |D_hat - D| (N m), or None without both series."""
    tr = run.get("truth") or {}
    if "eso_disturbance_Nm" not in tr or "torque_disturbance_body_Nm" not in tr:
        return None
    return np.linalg.norm(np.asarray(tr["eso_disturbance_Nm"], float) - np.asarray(tr["torque_disturbance_body_Nm"],
                                                                                   float), axis=-1)  # fmt: skip


def eso_error_lowpass(run: dict[str, Any], window_s: float = 0.5) -> np.ndarray | None:
    """(k, n) |lp(D_hat) - lp(D)| (N m) with a centred moving average of window_s on both series."""
    tr = run.get("truth") or {}
    if "eso_disturbance_Nm" not in tr or "torque_disturbance_body_Nm" not in tr:
        return None
    t = np.asarray(run["times"], float)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    w = max(1, int(round(window_s / dt)))
    ker = np.ones(w) / w
    diff = np.asarray(tr["eso_disturbance_Nm"], float) - np.asarray(tr["torque_disturbance_body_Nm"], float)
    lp = np.apply_along_axis(lambda x: np.convolve(x, ker, mode="same"), 0, diff)
    return np.linalg.norm(lp, axis=-1)


def _rms(x: np.ndarray | None, m: np.ndarray) -> float | None:
    if x is None:
        return None
    v = np.asarray(x, dtype=float)[m]
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v**2))) if v.size else None


def _last(c: dict[str, Any], name: str, drone: int = 0) -> float:
    a = np.asarray(c.get(name, [[np.nan]]), dtype=float)
    col = a[:, drone] if a.ndim == 2 and a.shape[1] > drone else a.reshape(-1)
    col = col[np.isfinite(col)]
    return float(col[-1]) if col.size else 0.0


def metrics(run: dict[str, Any]) -> dict[str, Any]:
    """The formation mission's metrics.json fields (see the module docstring)."""
    m = _mask(run)
    tr = run.get("truth") or {}
    c = run.get("ctrl") or {}
    r = float(run.get("drone_radius_m", 0.25))
    clear = np.asarray(tr["obstacle_clearance_m"], float)[m] if "obstacle_clearance_m" in tr else None
    dmin = pair_distance_min(run)[m]
    if "collisions" in run and run["collisions"] is not None:
        coll = int(run["collisions"])
    else:
        coll = int(np.any(clear < r, axis=0).sum()) if clear is not None else 0
        pos = np.asarray(run["pos"], float)[m]
        d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
        iu = np.triu_indices(pos.shape[1], 1)
        coll += int(np.any(d[:, iu[0], iu[1]] < 2 * r, axis=0).sum())
    fe = formation_error(run)
    te = tracking_error(run)
    ee = eso_error(run)
    att = tr.get("att_err_rad")
    episodes = _last(c, "plan_episodes") + _last(c, "replan_episodes")
    ptime = _last(c, "plan_train_wall_s") + _last(c, "replan_wall_s")
    return {
        "collisions": coll,
        "min_obstacle_clearance_m": None if clear is None or not np.isfinite(clear).any() else float(np.nanmin(clear)),
        "min_distance_m": float(dmin.min()) if dmin.size and np.isfinite(dmin).any() else None,
        "formation_error_rms_m": _rms(fe, m),
        "formation_error_max_m": float(fe[m].max()) if m.any() else None,
        "tracking_error_rms_m": _rms(te, m),
        "eso_error_rms": _rms(ee, m),
        "eso_error_rms_lowpass_0p5s": _rms(eso_error_lowpass(run), m),
        "disturbance_rms_Nm": _rms(None if "torque_disturbance_body_Nm" not in tr else
                                   np.linalg.norm(np.asarray(tr["torque_disturbance_body_Nm"], float), axis=-1), m),
        "attitude_error_rms_rad": _rms(None if att is None else np.asarray(att, float), m),
        "planner_episodes": int(episodes),
        "planner_time_s": round(ptime, 3),
        "replans": int(_last(c, "replans")),
    }


def plots(run: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """3-D scene, error/clearance time series, ESO estimate vs truth -> PNGs in out_dir."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(run["times"], float)
    pos = np.asarray(run["pos"], float)
    paths: list[Path] = []

    fig = plt.figure(figsize=(6, 4.5), dpi=90)
    ax = fig.add_subplot(projection="3d")
    obs = run.get("obstacles")
    if obs is not None:
        _draw_obstacles(ax, obs)
    if run.get("raw_path_ned_m") is not None:
        p = np.asarray(run["raw_path_ned_m"], float)
        ax.plot(p[:, 1], p[:, 0], -p[:, 2], "k.--", lw=0.8, ms=3, label="Q-learning path")
    if run.get("spline_ned_m") is not None:
        p = np.asarray(run["spline_ned_m"], float)
        ax.plot(p[:, 1], p[:, 0], -p[:, 2], "m-", lw=1.5, label="B-spline")
    for i in range(pos.shape[1]):
        ax.plot(pos[:, i, 1], pos[:, i, 0], -pos[:, i, 2], lw=0.8, label=f"drone {i}")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("alt (m)")
    ax.legend(fontsize=6, loc="upper left")
    paths.append(_save(fig, out / "formation_3d.png"))

    fig, axs = plt.subplots(4, 1, figsize=(6, 7), dpi=90, sharex=True)
    axs[0].plot(t, formation_error(run), lw=0.8)
    axs[0].set_ylabel("formation err (m)")
    te = tracking_error(run)
    if te is not None:
        axs[1].plot(t, te, lw=0.8)
    axs[1].set_ylabel("tracking err (m)")
    tr = run.get("truth") or {}
    if "obstacle_clearance_m" in tr:
        axs[2].plot(t, np.asarray(tr["obstacle_clearance_m"], float).min(axis=1), lw=0.8)
    axs[2].set_ylabel("min clearance (m)")
    axs[3].plot(t, pair_distance_min(run), lw=0.8)
    axs[3].set_ylabel("min pair dist (m)")
    axs[3].set_xlabel("t (s)")
    paths.append(_save(fig, out / "formation_errors.png"))

    if "eso_disturbance_Nm" in tr and "torque_disturbance_body_Nm" in tr:
        est = np.asarray(tr["eso_disturbance_Nm"], float)
        true = np.asarray(tr["torque_disturbance_body_Nm"], float)
        i = int(run.get("eso_plot_drone", 1))
        fig, axs = plt.subplots(3, 1, figsize=(6, 5), dpi=90, sharex=True)
        for k, nm in enumerate(("roll", "pitch", "yaw")):
            axs[k].plot(t, true[:, i, k], "k-", lw=0.8, label="true D")
            axs[k].plot(t, est[:, i, k], "r-", lw=0.6, label="ESO estimate")
            axs[k].set_ylabel(f"{nm} (N m)")
        axs[0].legend(fontsize=7)
        axs[2].set_xlabel("t (s)")
        paths.append(_save(fig, out / "formation_eso.png"))
    return paths


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _draw_obstacles(ax: Any, obs: Any) -> None:
    """Obstacles as point clouds of their surfaces (cheap, works for any ObstacleSet)."""
    lo = np.array([0.0, 0.0, -30.0])
    hi = np.array([80.0, 60.0, 0.0])
    rng = np.random.default_rng(0)
    pts = lo + rng.random((150000, 3)) * (hi - lo)
    d = obs.min_distance(pts)
    sel = np.abs(d) < 0.4
    p = pts[sel]
    ax.scatter(p[:, 1], p[:, 0], -p[:, 2], s=0.3, c="0.5", alpha=0.4)


def analyse(run: Any, out_dir: str | Path) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """`gcs report` entry point: gcs.analysis.RunData (SITL or batch run) -> (metrics, figures)."""
    params = run.meta.get("controller_params") or {}
    d: dict[str, Any] = {"times": run.times, "pos": run.pos, "vel": run.vel, "ctrl": dict(run.ctrl),
                         "truth": dict(run.world), "t_mission_s": run.t0}
    flat = params.get("offsets_ned_m")
    if flat and len(flat) % 3 == 0 and len(flat) // 3 >= run.pos.shape[1]:
        d["offsets_ned_m"] = np.asarray(flat, float).reshape(-1, 3)[: run.pos.shape[1]]
    if params:  # the version-0 plan is deterministic: recompute it for the 3-D figure (obstacles, path, spline)
        try:
            from fleet.controllers.formation import plan_leader, validate_params

            _, res, traj, _, world = plan_leader(validate_params(params), run.pos.shape[1])
            assert res.path is not None  # plan_leader raises when Q-learning found none
            d["obstacles"] = world.obstacles
            d["raw_path_ned_m"] = world.grid.centers(res.path)
            d["spline_ned_m"] = traj.sample(np.arange(0.0, traj.duration_s, 0.5))[0]
        except (KeyError, ValueError, RuntimeError) as exc:
            run.notes.append(f"formation plan not recomputed for the 3-D figure: {exc}")
    collisions = (run.meta.get("sim_metrics") or {}).get("collisions")
    if collisions is not None:
        d["collisions"] = int(collisions)
    m = metrics(d)
    figures = [(p.name, p.stem.replace("_", " ")) for p in plots(d, out_dir)]
    return m, figures
