"""Flocking mission (paper 000: KCF flocking behind a leader): its metrics in one place, and its analyser.

Shapes: times (k,) sim seconds, pos/vel (k, n, 3) NED metres and m/s, leader (k, 9) = [q, p, u]
(position, velocity, acceleration of the virtual leader, NED). The metric functions are pure on arrays
(`gcs report`, `gcs trials` and bench/bench_flock.py all call them); `analyse` is the `gcs report`
analyser of kind "flock" (metrics + five figures), KEY_METRICS its rows of report.md's key-metrics table.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from gcs.analysis.common import mean_nn_distance_series, min_distance_series, pairwise_distances

CONSENSUS_TOL_MPS = 0.5
KEY_METRICS = ("mean_nn_distance_m", "consensus_time_s", "velocity_error_final_mps", "kcf_error_final_m", "order",
               "algebraic_connectivity_min")


def velocity_error(vel: np.ndarray, leader_vel: np.ndarray) -> np.ndarray:
    """(k, n) ||v_i - v_leader||."""
    return np.linalg.norm(vel - leader_vel[:, None, :], axis=-1)


def consensus_time(times: np.ndarray, err_max: np.ndarray, tol: float = CONSENSUS_TOL_MPS,
                   t0: float | None = None) -> float | None:
    """First time (minus t0, default times[0]) after which err_max stays below tol; None if never.

    err_max is (k,), e.g. max_i ||v_i - v_leader|| per sample. The last sample must be below tol.
    """
    times = np.asarray(times, dtype=float)
    err = np.asarray(err_max, dtype=float)
    if times.size == 0:
        return None
    ok = np.isfinite(err) & (err < tol)
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    k = 0 if bad.size == 0 else int(bad[-1]) + 1
    base = times[0] if t0 is None else t0
    return float(times[k] - base)


def order_parameter(pos: np.ndarray, vel: np.ndarray, d_max: float = math.inf) -> float:
    """Mean cosine of the velocities of neighbour pairs (r_ij < d_max) at one instant; nan if no pair.

    pos, vel: (n, 3). 1 means every neighbour pair flies the same direction.
    """
    n = pos.shape[0]
    if n < 2:
        return math.nan
    d = pairwise_distances(pos)
    speed = np.linalg.norm(vel, axis=1)
    moving = speed > 1e-9
    unit = np.where(moving[:, None], vel / np.where(moving, speed, 1.0)[:, None], 0.0)
    cos = unit @ unit.T
    iu = np.triu_indices(n, 1)
    mask = (d[iu] < d_max) & moving[iu[0]] & moving[iu[1]]
    if not np.any(mask):
        return math.nan
    return float(cos[iu][mask].mean())


def order_series(pos: np.ndarray, vel: np.ndarray, d_max: float = math.inf) -> np.ndarray:
    return np.array([order_parameter(p, v, d_max) for p, v in zip(pos, vel, strict=True)])


def adjacency(pos: np.ndarray, d_max: float) -> np.ndarray:
    """(n, n) 0/1 adjacency of the proximity graph: edge iff r_ij < d_max."""
    a = (pairwise_distances(pos) < d_max).astype(float)
    np.fill_diagonal(a, 0.0)
    return a


def algebraic_connectivity(a: np.ndarray) -> float:
    """lambda2 of the graph Laplacian L = D - A (0 for a disconnected graph; 0 for one node)."""
    a = np.asarray(a, dtype=float)
    if a.shape[0] < 2:
        return 0.0
    lap = np.diag(a.sum(axis=1)) - a
    ev = np.linalg.eigvalsh(lap)
    return float(max(ev[1], 0.0))


def lambda2_series(pos: np.ndarray, d_max: float) -> np.ndarray:
    """(k,) lambda2 of G(t) with edges r_ij < d_max."""
    return np.array([algebraic_connectivity(adjacency(p, d_max)) for p in pos])


def kcf_error(q_hat: np.ndarray, leader_pos: np.ndarray) -> np.ndarray:
    """(k, n) ||q_hat_i - q_leader|| from estimates q_hat (k, n, 3) and leader positions (k, 3)."""
    return np.linalg.norm(q_hat - leader_pos[:, None, :], axis=-1)


def _r(v: float | None, nd: int = 4) -> float | None:
    if v is None:
        return None
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


def flocking_series(times: np.ndarray, pos: np.ndarray, vel: np.ndarray, leader: np.ndarray | None,
                    q_hat: np.ndarray | None, d_max: float) -> dict[str, np.ndarray]:
    """Every per-sample curve the report plots (keys: min_dist, mean_nn, lambda2, order, speed, ...)."""
    out: dict[str, np.ndarray] = {
        "times": np.asarray(times, dtype=float),
        "min_dist": min_distance_series(pos),
        "mean_nn": mean_nn_distance_series(pos),
        "lambda2": lambda2_series(pos, d_max),
        "order": order_series(pos, vel, d_max),
        "speed": np.linalg.norm(vel, axis=-1),
    }
    if leader is not None:
        ve = velocity_error(vel, leader[:, 3:6])
        out["vel_err"] = ve
        out["leader_speed"] = np.linalg.norm(leader[:, 3:6], axis=-1)
        if q_hat is not None:
            out["kcf_err"] = kcf_error(q_hat, leader[:, :3])
    return out


def flocking_metrics(times: np.ndarray, pos: np.ndarray, vel: np.ndarray, leader: np.ndarray | None = None,
                     q_hat: np.ndarray | None = None, d_max: float = 60.0, t0: float | None = None,
                     series: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Summary figures of a flocking run (JSON-ready; None where the inputs do not allow a figure).

    t0: mission start (sim s), default times[0]. Final values use the last sample.
    """
    s = series if series is not None else flocking_series(times, pos, vel, leader, q_hat, d_max)
    times = np.asarray(times, dtype=float)
    finite = np.isfinite(s["min_dist"])
    out: dict[str, Any] = {
        "duration_s": _r(times[-1] - (times[0] if t0 is None else t0), 3) if times.size else None,
        "min_distance_sampled_m": _r(s["min_dist"][finite].min()) if finite.any() else None,
        "mean_nn_distance_m": _r(np.nanmean(s["mean_nn"])) if np.isfinite(s["mean_nn"]).any() else None,
        "mean_nn_distance_final_m": _r(s["mean_nn"][-1]) if times.size else None,
        "order": _r(s["order"][-1]) if times.size else None,
        "order_mean": _r(np.nanmean(s["order"])) if np.isfinite(s["order"]).any() else None,
        "algebraic_connectivity_min": _r(s["lambda2"].min()) if times.size else None,
        "algebraic_connectivity_final": _r(s["lambda2"][-1]) if times.size else None,
        "consensus_time_s": None,
        "velocity_error_final_mps": None,
        "velocity_error_final_max_mps": None,
        "kcf_error_final_m": None,
        "kcf_error_mean_m": None,
    }
    if "vel_err" in s:
        ve = s["vel_err"]
        out["consensus_time_s"] = _r(consensus_time(times, ve.max(axis=1), CONSENSUS_TOL_MPS, t0), 3)
        out["velocity_error_final_mps"] = _r(ve[-1].mean())
        out["velocity_error_final_max_mps"] = _r(ve[-1].max())
    if "kcf_err" in s:
        ke = s["kcf_err"]
        last = ke[-1][np.isfinite(ke[-1])]
        out["kcf_error_final_m"] = _r(last.mean()) if last.size else None
        out["kcf_error_mean_m"] = _r(np.nanmean(ke)) if np.isfinite(ke).any() else None
    return out


def batch_flock_metrics(res: Any, tail_s: float = 20.0, d_max_m: float | None = None) -> dict[str, Any]:
    """bench/bench_flock.py's figures (issue 5; definitions in its docstring) from a fleet.batch BatchResult,
    times relative to the mission start. Some names mean other windows than `flocking_metrics`' (the
    report's): mean_nn_distance_m and order here average the last tail_s seconds, kcf_error_final_m
    averages every drone's estimate. d_max_m: default res.extra["d_max_m"], else 60 m."""
    t = res.times - res.mission_start_t_s
    pos, vel = res.pos, res.vel
    leader = res.world_truth["leader_state"]
    d_max = float(d_max_m if d_max_m is not None else res.extra.get("d_max_m", 60.0))
    n = pos.shape[1]
    verr = np.linalg.norm(vel - leader[:, None, 3:6], axis=2)  # (k, n)
    vmax = verr.max(axis=1)
    d = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=3)
    iu = np.triu_indices(n, 1)
    dd = d.copy()
    dd[:, np.arange(n), np.arange(n)] = np.inf
    nn = dd.min(axis=2)  # (k, n)
    tail = t >= t[-1] - tail_s
    sp = np.linalg.norm(vel, axis=2)
    unit = vel / np.where(sp > 1e-9, sp, 1.0)[..., None]
    cos = np.einsum("kid,kjd->kij", unit, unit)[:, iu[0], iu[1]]
    nbr = d[:, iu[0], iu[1]] < d_max
    order = float(cos[tail][nbr[tail]].mean()) if nbr[tail].any() else float("nan")
    qhat = np.stack([res.ctrl_metrics[f"kcf_q_hat_{a}_m"] for a in "ned"], axis=-1)  # (k, n, 3)
    kcf_err = np.linalg.norm(qhat - leader[:, None, :3], axis=2)
    phat = np.stack([res.ctrl_metrics[f"kcf_p_hat_{a}_mps"] for a in "ned"], axis=-1)
    kcf_verr = np.linalg.norm(phat - leader[:, None, 3:6], axis=2)
    lam = lambda2_series(pos, d_max)
    steady = t >= 20.0
    vmean = vel.mean(axis=1)  # (k, 3)
    common = np.linalg.norm(vmean - leader[:, 3:6], axis=1)
    spread = np.linalg.norm(vel - vmean[:, None, :], axis=2).max(axis=1)
    att = res.extra.get("att_err_rad")
    out: dict[str, Any] = {
        "n_drones": n,
        "duration_s": res.duration_s,
        "ATT_CTRL": res.extra.get("ATT_CTRL"),
        "collisions": int(res.sim_metrics["collisions"]),
        "crashed": int(res.sim_metrics["crashed"]),
        "min_distance_m": float(res.sim_metrics["min_distance_m"]),
        "min_distance_sampled_m": float(d[:, iu[0], iu[1]].min()),
        "mean_nn_distance_m": float(nn[tail].mean()),
        "consensus_time_s": consensus_time(t, vmax, CONSENSUS_TOL_MPS, t0=0.0),
        "consensus_time_mean_s": consensus_time(t, verr.mean(axis=1), CONSENSUS_TOL_MPS, t0=0.0),
        "consensus_time_1mps_s": consensus_time(t, vmax, 1.0, t0=0.0),
        "velocity_error_final_mps": float(verr[-1].mean()),
        "velocity_error_final_max_mps": float(vmax[-1]),
        "velocity_error_mean_tail_mps": float(verr[tail].mean()),
        "kcf_error_final_m": float(np.nanmean(kcf_err[-1])),
        "kcf_error_tail_mean_m": float(np.nanmean(kcf_err[tail])),
        "kcf_vel_error_final_mps": float(np.nanmean(kcf_verr[-1])),
        "order": order,
        "algebraic_connectivity_min": float(lam.min()),
        "centroid_leader_offset_final_m": float(np.linalg.norm(pos[-1].mean(axis=0) - leader[-1, :3])),
        "u_norm_mean_tail_mps2": float(np.nanmean(res.ctrl_metrics["u_norm_mps2"][tail])),
        # where the velocity error comes from, after the gathering transient (t >= 20 s): the flock's
        # common error against the leader vs the spread inside the flock, and the KCF's own error
        "consensus_fraction_after_20s": float(np.mean(vmax[steady] < CONSENSUS_TOL_MPS)) if steady.any() else None,
        "velocity_error_common_after_20s_mps": float(np.mean(common[steady])) if steady.any() else None,
        "velocity_spread_max_after_20s_mps": float(np.mean(spread[steady])) if steady.any() else None,
        "kcf_vel_error_after_20s_mps": float(np.nanmean(kcf_verr[steady])) if steady.any() else None,
        "delivery_ratio": res.delivery_ratio,
        "wall_time_s": round(res.wall_time_s, 1),
    }
    if att is not None and len(att):
        out["att_rms_rad"] = float(np.sqrt(np.mean(np.asarray(att) ** 2)))
        out["att_rms_tail_rad"] = float(np.sqrt(np.mean(np.asarray(att)[tail[: len(att)]] ** 2)))
    return out


# ---- the `gcs report` analyser -------------------------------------------------------------


def q_hat_from_ctrl(ctrl: dict[str, np.ndarray]) -> np.ndarray | None:
    """(k, n, 3) KCF leader-position estimates from the kcf_q_hat_{n,e,d}_m controller metrics."""
    keys = [f"kcf_q_hat_{a}_m" for a in ("n", "e", "d")]
    if not all(k in ctrl for k in keys):
        return None
    q = np.stack([ctrl[k] for k in keys], axis=-1)
    init = ctrl.get("kcf_initialised")
    if init is not None:
        q = np.where((init > 0.5)[..., None], q, np.nan)
    return q


def analyse(run: Any, out: Path) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """`gcs report` analyser for kind "flock" (paper 000): consensus, spacing, order, lambda2, KCF error;
    five plots. run: a gcs.analysis.RunData."""
    from gcs.analysis.common import min_distance_plot, pyplot, trajectories

    params = run.meta.get("controller_params") or {}
    d_max = float(params.get("d_max_m") or 60.0)
    r0 = float(params.get("R0_m") or 15.0)
    leader = run.world.get("leader_state")
    if leader is None:
        run.notes.append("no leader truth (world_leader_state): consensus time, velocity and KCF errors are null")
    q_hat = q_hat_from_ctrl(run.ctrl)
    s = flocking_series(run.times, run.pos, run.vel, leader, q_hat, d_max)
    m = flocking_metrics(run.times, run.pos, run.vel, leader, q_hat, d_max, t0=run.t0, series=s)
    m.pop("duration_s", None)
    m.update({"d_max_m": d_max, "R0_m": r0, "consensus_tol_mps": CONSENSUS_TOL_MPS})
    t = run.times - run.t0
    plt = pyplot()
    figs = [trajectories(run, out, None if leader is None else leader[:, :3])]

    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    axes[0].plot(t, s["speed"], lw=0.6, alpha=0.6)
    if "leader_speed" in s:
        axes[0].plot(t, s["leader_speed"], "k-", lw=2, label="leader")
        axes[0].legend()
    axes[0].set_ylabel("speed (m/s)")
    axes[0].grid(alpha=0.3)
    if "vel_err" in s:
        axes[1].plot(t, s["vel_err"].max(axis=1), label="max_i |v_i - v_L|")
        axes[1].plot(t, s["vel_err"].mean(axis=1), label="mean_i |v_i - v_L|")
        axes[1].axhline(CONSENSUS_TOL_MPS, color="k", ls="--", lw=1, label="0.5 m/s")
        if m["consensus_time_s"] is not None:
            axes[1].axvline(m["consensus_time_s"], color="g", ls=":", label=f"consensus {m['consensus_time_s']:.1f} s")
        axes[1].set_yscale("symlog", linthresh=1.0)
        axes[1].legend()
    else:
        axes[1].text(0.5, 0.5, "no leader truth", ha="center", transform=axes[1].transAxes)
    axes[1].set_ylabel("velocity error (m/s)")
    axes[1].set_xlabel("mission time (s)")
    axes[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "velocity.png", dpi=110)
    plt.close(fig)
    figs.append(("velocity.png", "speeds (leader black) and velocity error to the leader, 0.5 m/s consensus band"))

    if run.n_drones > 1:
        figs.append(min_distance_plot(run, out, t, s["min_dist"], s["mean_nn"], r0))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    if "kcf_err" in s and np.isfinite(s["kcf_err"]).any():
        ax.plot(t, s["kcf_err"], lw=0.7)
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "no KCF estimates recorded", ha="center", transform=ax.transAxes)
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("|q_hat_i - q_L| (m)")
    ax.set_title("KCF leader-position estimation error per drone")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "kcf_error.png", dpi=110)
    plt.close(fig)
    figs.append(("kcf_error.png", "KCF leader-position estimation error per drone"))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, s["lambda2"], label="lambda2(G(t))")
    ax.plot(t, s["order"], label="order (mean cos of neighbours' velocities)", alpha=0.8)
    ax.set_xlabel("mission time (s)")
    ax.set_title(f"algebraic connectivity (edges r_ij < {d_max:g} m) and order")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "lambda2.png", dpi=110)
    plt.close(fig)
    figs.append(("lambda2.png", "algebraic connectivity lambda2 of G(t) and the order parameter"))
    return m, figs
