"""Paper 000 flocking on the 6-DOF stack through the batch runner, with the issue-5 metrics.

    python bench/bench_flock.py --drones 8 --duration 40 --att 1            # BELBIC
    python bench/bench_flock.py --drones 50 --duration 120 --att 0 --dropout 0.2 --out bench/results/flocking/x.json

Metrics (pure numpy on the BatchResult arrays, `flock_metrics`):
  collisions; min_distance_m (simulator's min over every physics step); mean_nn_distance_m (mean
  nearest-neighbour distance over the last 20 s); consensus_time_s (first time after mission start
  after which max_i ||v_i - v_leader|| < 0.5 m/s stays true); consensus_time_mean_s (same, mean_i);
  consensus_time_1mps_s (max_i, 1 m/s); velocity_error_final_mps (mean_i at the end; _max_mps:
  max_i); kcf_error_final_m (mean_i ||q_hat_i - q_leader|| at the end, truth from world_truth);
  order (mean cosine between the velocities of neighbour pairs r_ij < d_max, last 20 s);
  algebraic_connectivity_min (min over time of lambda2 of the graph with edges r_ij < d_max);
  att_rms_rad (RMS of the angle between the autopilot's attitude setpoint and the attitude);
  after 20 s: consensus_fraction (share of samples with max_i error < 0.5 m/s), velocity_error_common
  (||mean_i v_i - v_leader||), velocity_spread_max (max_i ||v_i - mean_j v_j||), kcf_vel_error (mean_i).

The runner is fleet.batch.BatchRunner (the same as run_batch) plus a record of the attitude
tracking error. (Until commit 461e55f the autopilot refused ATT_CTRL for the air-started drones of
the leader world, so run_batch on flock50.toml raised ParamError; now fixed there.)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet.batch import BatchResult, BatchRunner, _as_scenario, apply_overrides  # noqa: E402
from fleet.gc_quiet import quiet_gc  # noqa: E402

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "flock50.toml"
CONSENSUS_MPS = 0.5


class _AttRecordingRunner(BatchRunner):
    """BatchRunner that also records the autopilot's attitude setpoint error at each sample."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.rec_att_err: list[np.ndarray] = []

    def _record(self, t: float) -> None:
        super()._record(t)
        q_sp = self.sim.autopilot.q_sp
        q = self.sim.physics.quat_wxyz
        dot = np.abs(np.sum(q_sp * q, axis=1)) / (np.linalg.norm(q_sp, axis=1) * np.linalg.norm(q, axis=1))
        self.rec_att_err.append(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))


def run_flock(scenario: str | Path = SCENARIO, n_drones: int = 8, duration_s: float = 40.0, seed: int = 1,
              overrides: Mapping[str, Any] | None = None, record_every_s: float = 0.1) -> BatchResult:
    """run_batch equivalent (same runner and phases) that also records the attitude tracking error."""
    sc, runner = apply_overrides(_as_scenario(scenario), overrides)
    att = sc.autopilot.get("ATT_CTRL")
    w0 = time.perf_counter()
    br = _AttRecordingRunner(sc, n_drones, seed, runner, 10.0, record_every_s)
    ap = br.sim.autopilot
    if att is not None and any(int(ap.params[i]["ATT_CTRL"]) != int(att) for i in range(n_drones)):
        raise RuntimeError("ATT_CTRL not applied")
    with quiet_gc():
        br.takeoff()
        br.start_mission()
        t0 = br.run_mission(duration_s)
    res = br.result(duration_s, t0, time.perf_counter() - w0)
    res.extra["att_err_rad"] = np.array(br.rec_att_err)
    res.extra["ATT_CTRL"] = att
    res.extra["d_max_m"] = float(sc.controller.params.get("d_max_m", 60.0))
    return res


def lambda2(pos: np.ndarray, d_max: float) -> float:
    """Algebraic connectivity of the graph with edges r_ij < d_max, pos (n, 3)."""
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    a = (d < d_max).astype(float)
    np.fill_diagonal(a, 0.0)
    lap = np.diag(a.sum(axis=1)) - a
    return float(np.sort(np.linalg.eigvalsh(lap))[1]) if len(pos) > 1 else 0.0


def consensus_time(t: np.ndarray, err: np.ndarray, thr: float = CONSENSUS_MPS) -> float | None:
    """First time after which err < thr holds to the end (None if the last sample is above)."""
    bad = np.flatnonzero(~(err < thr))
    if bad.size == 0:
        return float(t[0])
    return None if bad[-1] + 1 >= len(t) else float(t[bad[-1] + 1])


def flock_metrics(res: BatchResult, tail_s: float = 20.0) -> dict[str, Any]:
    """The issue-5 metrics from a BatchResult (times relative to the mission start)."""
    t = res.times - res.mission_start_t_s
    pos, vel = res.pos, res.vel
    leader = res.world_truth["leader_state"]
    d_max = float(res.extra.get("d_max_m", 60.0))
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
    lam = np.array([lambda2(pos[k], d_max) for k in range(len(t))])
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
        "consensus_time_s": consensus_time(t, vmax),
        "consensus_time_mean_s": consensus_time(t, verr.mean(axis=1)),
        "consensus_time_1mps_s": consensus_time(t, vmax, 1.0),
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
        "consensus_fraction_after_20s": float(np.mean(vmax[steady] < CONSENSUS_MPS)) if steady.any() else None,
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


def load_run(run_dir: str | Path, metrics_json: str | Path | None = None) -> BatchResult:
    """A BatchResult rebuilt from a run directory written by BatchResult.save (plus our metrics JSON)."""
    d = Path(run_dir)
    z = np.load(d / "series.npz")
    m = json.loads((d / "metrics.json").read_text(encoding="utf-8"))
    old = json.loads(Path(metrics_json).read_text(encoding="utf-8")) if metrics_json else {}
    times = z["times"]
    return BatchResult(
        scenario=m["scenario"], n_drones=m["n_drones"], seed=m["seed"], duration_s=m["duration_s"],
        mission_start_t_s=float(times[0]), times=times, pos=z["pos"], vel=z["vel"],
        ctrl_metrics={k[5:]: z[k] for k in z.files if k.startswith("ctrl_")},
        world_truth={k[6:]: z[k] for k in z.files if k.startswith("truth_")},
        sim_metrics={"collisions": m["collisions"], "crashed": m["crashed"], "min_distance_m": m["min_distance_m"]},
        bus={"totals": m["bus"]}, wall_time_s=m["wall_time_s"], real_time_factor=m["real_time_factor"],
        extra={"ATT_CTRL": old.get("ATT_CTRL"), "d_max_m": 60.0},
    )


def compare_with_gcs(res: BatchResult, mine: dict[str, Any]) -> dict[str, Any]:
    """The same run through gcs.analysis.flocking.flocking_metrics; returns {key: (mine, gcs)}."""
    from gcs.analysis import flocking as gf

    qhat = np.stack([res.ctrl_metrics[f"kcf_q_hat_{a}_m"] for a in "ned"], axis=-1)
    g = gf.flocking_metrics(res.times, res.pos, res.vel, res.world_truth["leader_state"], qhat,
                            d_max=float(res.extra.get("d_max_m", 60.0)), t0=res.mission_start_t_s)
    keys = ("consensus_time_s", "velocity_error_final_mps", "velocity_error_final_max_mps", "kcf_error_final_m",
            "algebraic_connectivity_min", "min_distance_sampled_m")
    return {k: (mine.get(k), g.get(k)) for k in keys}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default=str(SCENARIO))
    p.add_argument("--drones", type=int, default=8)
    p.add_argument("--duration", type=float, default=40.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--att", type=int, default=None, help="ATT_CTRL (1 BELBIC, 0 PID); default: scenario")
    p.add_argument("--dropout", type=float, default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra run_batch override")
    p.add_argument("--out", default=None, help="write the metrics JSON here")
    p.add_argument("--save", default=None, help="also save the BatchResult run directory here")
    p.add_argument("--compare", action="store_true", help="also compute gcs.analysis.flocking's figures")
    a = p.parse_args(argv)
    ov: dict[str, Any] = {}
    if a.att is not None:
        ov["autopilot.ATT_CTRL"] = a.att
    if a.dropout is not None:
        ov["fleet.dropout"] = a.dropout
    for kv in a.set:
        key, _, val = kv.partition("=")
        try:
            ov[key] = json.loads(val)
        except json.JSONDecodeError:
            ov[key] = val
    res = run_flock(a.scenario, a.drones, a.duration, a.seed, ov)
    m = flock_metrics(res)
    m["overrides"] = ov
    m["seed"] = a.seed
    if a.compare:
        m["gcs_analysis_compare"] = compare_with_gcs(res, m)
    txt = json.dumps(m, indent=2)
    print(txt)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(txt + "\n", encoding="utf-8")
    if a.save:
        res.save(a.save)
    return 0


if __name__ == "__main__":
    sys.exit(main())
