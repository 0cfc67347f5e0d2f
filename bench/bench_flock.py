"""Paper 000 flocking on the 6-DOF stack through the batch runner, with the issue-5 metrics.

    python bench/bench_flock.py --drones 8 --duration 40 --att 1            # BELBIC
    python bench/bench_flock.py --drones 50 --duration 120 --att 0 --dropout 0.2 --out bench/results/flocking/x.json

Metrics (pure numpy on the BatchResult arrays, gcs.analysis.flocking.batch_flock_metrics, built on the
lambda2 and consensus-time definitions `gcs report` uses):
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

from fleet.batch import BatchResult, BatchRunner, _as_scenario, apply_overrides
from fleet.gc_quiet import quiet_gc
from gcs.analysis import flocking as fl  # the flock metrics live in the library

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "flock50.toml"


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
    qhat = np.stack([res.ctrl_metrics[f"kcf_q_hat_{a}_m"] for a in "ned"], axis=-1)
    g = fl.flocking_metrics(res.times, res.pos, res.vel, res.world_truth["leader_state"], qhat,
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
    m = fl.batch_flock_metrics(res)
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
