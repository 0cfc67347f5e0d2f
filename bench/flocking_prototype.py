"""Double-integrator check of paper 000's flocking law with ideal leader knowledge.

    python bench/flocking_prototype.py                       # 50 agents, paper parameters
    python bench/flocking_prototype.py --potential near      # the near-neighbour spring variant
    python bench/flocking_prototype.py --alpha 0.1 --dt 0.005 --duration 120

Agents: q' = p, p' = u_i (semi-implicit Euler: p first, then q with the new p), u_i limited to
--a-max (10 m/s^2), spawned by LeaderWorld.spawn (80 m cube around the leader start, speeds
uniform in +-1 m/s per axis, min separation 2 m, seeded). The leader is the noiseless paper helix
(NED); every agent knows it exactly, gamma_i = 1 iff ||q_i - q_leader|| <= R_max.
Reports: consensus time (first time after which max_i ||p_i - p_leader|| < --v-tol for the rest
of the run), minimum pairwise distance over the run, mean nearest-neighbour distance over the
last 20 s, and the centroid-to-leader distance at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet.controllers.flocking import FlockingParams, flocking_accel_all
from simulator.worlds.leader import LeaderWorld


def run(
    n: int = 50,
    duration_s: float = 120.0,
    dt_s: float = 0.005,
    seed: int = 1,
    v_tol: float = 0.5,
    **flock: float | str,
) -> dict[str, float]:
    """Simulate and return the measured figures (see module docstring)."""
    prm = FlockingParams(**flock)  # type: ignore[arg-type]
    world = LeaderWorld({"kind": "leader", "noise_mode": "none"}, n, seed)
    sp = world.spawn(np.random.default_rng(seed))
    q, p = sp.pos_ned_m.copy(), sp.vel_ned_mps.copy()
    steps = int(round(duration_s / dt_s))
    iu = np.triu_indices(n, 1)
    d_min = np.inf
    t_last_bad = 0.0
    nn_tail: list[float] = []
    for k in range(steps):
        t = k * dt_s
        x = world.nominal(t)
        gamma = (np.linalg.norm(q - x[:3], axis=1) <= prm.R_max_m).astype(float)
        u = flocking_accel_all(q, p, x[:3], x[3:6], x[6:9], gamma, prm)
        p = p + u * dt_s
        q = q + p * dt_s
        if not np.all(np.isfinite(q)):
            return {"diverged_at_s": t}
        if k % 10 == 0:
            d = np.linalg.norm(q[:, None] - q[None], axis=2)
            d_min = min(d_min, float(d[iu].min()))
            verr = float(np.max(np.linalg.norm(p - world.nominal(t + dt_s)[3:6], axis=1)))
            if verr >= v_tol:
                t_last_bad = t + dt_s
            if t >= duration_s - 20.0:
                np.fill_diagonal(d, np.inf)
                nn_tail.append(float(d.min(axis=1).mean()))
    x = world.nominal(duration_s)
    return {
        "consensus_time_s": t_last_bad,
        "min_distance_m": d_min,
        "mean_nn_distance_m": float(np.mean(nn_tail)),
        "centroid_to_leader_m": float(np.linalg.norm(q.mean(axis=0) - x[:3])),
        "final_max_vel_err_mps": float(np.max(np.linalg.norm(p - x[3:6], axis=1))),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--dt", type=float, default=0.005)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--alpha", type=float, default=0.5)
    ap.add_argument("--beta", type=float, default=1.0)
    ap.add_argument("--a-max", type=float, default=10.0)
    ap.add_argument("--potential", choices=["paper", "near"], default="paper")
    ap.add_argument("--v-tol", type=float, default=0.5)
    ap.add_argument("--coupling-cap", action="store_true", help="cap velocity coupling for --dt (variant)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    res = run(
        a.n, a.duration, a.dt, a.seed, a.v_tol,
        alpha=a.alpha, beta=a.beta, a_max_mps2=a.a_max, potential=a.potential,
        coupling_dt_s=a.dt if a.coupling_cap else 0.0,
    )
    res["wall_s"] = round(time.perf_counter() - t0, 2)
    print(json.dumps({"args": vars(a), "result": res}, indent=2))


if __name__ == "__main__":
    main()
