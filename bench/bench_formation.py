"""Formation (paper 002) experiments on the batch runner and a point-mass closed loop.

    python bench/bench_formation.py mission [--att-ctrl 2] [--out DIR]   # 6-DOF batch run + metrics + figures
    python bench/bench_formation.py maps --n 20 [--model pm|6dof]          # random maps: collisions, clearances
    python bench/bench_formation.py pointmass [--out DIR]                  # point-mass closed loop, default map
    python bench/bench_formation.py stall                                  # drone 0 update wall time: sync vs budget

Results: JSON on stdout and in --out (metrics.json, series.npz, PNGs).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleet.batch import BatchRunner, _as_scenario, apply_overrides, json_default  # noqa: E402
from fleet.controllers import load_all  # noqa: E402
from fleet.controllers.base import Neighbour, Observation, VehicleInfo, make  # noqa: E402
from fleet.controllers.formation_pointmass import point_mass_step  # noqa: E402
from gcs.analysis import formation as fa  # noqa: E402
from simulator.physics.quaternion import angle_between  # noqa: E402
from simulator.worlds.grid import GridWorld  # noqa: E402

load_all()
SCENARIO = ROOT / "scenarios" / "formation.toml"


class RecordingRunner(BatchRunner):
    """BatchRunner that also records the ESO estimate, the true torque disturbance and attitude error."""

    def _record(self, t: float) -> None:
        super()._record(t)
        ap, ph = self.sim.autopilot, self.sim.physics
        extra = self.rec_truth[-1]
        extra["torque_disturbance_body_Nm"] = np.array(ph.torque_disturbance_body_Nm, dtype=float).copy()
        for ctrl in ap.att_ctrls.values():  # AttitudeController.TRUTH_KEYS (the ESO's eso_disturbance_Nm)
            tel = ctrl.telemetry() if ctrl.TRUTH_KEYS else {}
            for k in ctrl.TRUTH_KEYS:
                extra[k] = np.array(tel[k], dtype=float).reshape(self.n, -1)
        extra["att_err_rad"] = np.asarray(angle_between(ap.q_sp, ph.quat_wxyz), dtype=float)


def run_mission(overrides: dict[str, Any], duration_s: float | None, seed: int | None = None,
                record_every_s: float = 0.05) -> tuple[dict[str, Any], Any]:  # fmt: skip
    """One 6-DOF batch mission; returns (analysis run dict, BatchRunner)."""
    sc, runner = apply_overrides(_as_scenario(SCENARIO), overrides)
    n = sc.fleet.n_drones
    sd = sc.fleet.seed if seed is None else seed
    dur = sc.fleet.duration_s if duration_s is None else duration_s
    w0 = time.perf_counter()
    br = RecordingRunner(sc, n, sd, runner, float(sc.world.params.get("takeoff_alt_m", 5.0)), record_every_s)
    br.takeoff()
    br.start_mission()
    t0 = br.run_mission(dur)
    res = br.result(dur, t0, time.perf_counter() - w0)
    c0 = br.controllers[0]
    run = {"times": res.times, "pos": res.pos, "vel": res.vel, "ctrl": res.ctrl_metrics, "truth": res.world_truth,
           "collisions": res.sim_metrics["collisions"], "t_mission_s": t0 + 0.0,
           "offsets_ned_m": c0.offsets[:n], "obstacles": br.sim.world.obstacles,
           "raw_path_ned_m": c0.grid.centers(c0.initial_train.path),
           "spline_ned_m": c0.traj.sample(np.arange(0.0, c0.traj.duration_s, 0.5))[0],
           "wall_s": res.wall_time_s, "rtf": res.real_time_factor,
           "sim_min_distance_m": res.sim_metrics["min_distance_m"]}
    return run, br


def point_mass(world_cfg: dict[str, Any], params: dict[str, Any], dt: float = 0.05, seed: int = 1,
               t_margin_s: float = 20.0) -> dict[str, Any]:  # fmt: skip
    """The unit test's double-integrator closed loop (`point_mass_step`: true sensor, all-to-all neighbours)."""
    n = 5
    vi = VehicleInfo(1.3, 25.0)
    shared: dict[str, Any] = {}
    ctrls = [make("formation", i, n, params, vi, shared) for i in range(n)]
    world = GridWorld(world_cfg, n, 0)
    pos = world.spawn(np.random.default_rng(0)).pos_ned_m.copy()
    pos[:, 2] = world.start_ned_m[2]
    vel = np.zeros((n, 3))
    rng = np.random.default_rng(seed)
    t = 0.0
    rec: dict[str, list] = {"times": [], "pos": [], "clear": [], "ref": []}
    while t < ctrls[0].traj_t0 + ctrls[0].traj.duration_s + t_margin_s and t < 600.0:
        rec["times"].append(t)
        rec["pos"].append(pos.copy())  # the state the controllers see at t (before the step)
        rec["clear"].append(world.obstacles.min_distance(pos))
        point_mass_step(ctrls, world, t, dt, pos, vel, rng)
        rec["ref"].append(ctrls[0].block()[9:12].copy())  # leader reference of the update at t
        t += dt
    ref = np.array(rec["ref"])
    ctrl = {f"leader_ref_{a}_m": np.repeat(ref[:, k : k + 1], n, axis=1) for k, a in enumerate("ned")}
    m0 = ctrls[0].metrics()
    for key in ("plan_episodes", "replan_episodes", "plan_train_wall_s", "replan_wall_s", "replans"):
        ctrl[key] = np.full((len(ref), n), m0[key])
    return {"times": np.array(rec["times"]), "pos": np.array(rec["pos"]), "ctrl": ctrl,
            "truth": {"obstacle_clearance_m": np.array(rec["clear"])}, "offsets_ned_m": ctrls[0].offsets[:n],
            "goal_dist_m": float(np.linalg.norm(pos[0] - world.goal_ned_m)),
            "max_update_wall_s": max(c.max_update_wall_s for c in ctrls), "world": world}


def cmd_mission(args: argparse.Namespace) -> dict[str, Any]:
    ov: dict[str, Any] = {"autopilot.ATT_CTRL": args.att_ctrl}
    for kv in args.set:
        k, _, v = kv.partition("=")
        ov[k] = json.loads(v)
    run, br = run_mission(ov, args.duration)
    m = fa.metrics(run)
    m.update(att_ctrl=args.att_ctrl, t_mission_s=run["t_mission_s"],
             wall_s=round(run["wall_s"], 1), rtf=round(run["rtf"], 3),
             sim_min_distance_m=run["sim_min_distance_m"],
             max_update_wall_s=float(np.nanmax(run["ctrl"]["max_update_wall_s"])),
             goal_dist_m=float(np.linalg.norm(run["pos"][-1, 0] - br.sim.world.goal_ned_m)))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(m, indent=2, default=json_default) + "\n")
        arrays = {"times": run["times"], "pos": run["pos"]}
        arrays.update({f"truth_{k}": v for k, v in run["truth"].items()})
        arrays.update({f"ctrl_{k}": v for k, v in run["ctrl"].items()})
        np.savez_compressed(out / "series.npz", **arrays)
        if args.plots:
            fa.plots(run, out)
    return m


def cmd_pointmass(args: argparse.Namespace) -> dict[str, Any]:
    run = point_mass({}, {})
    m = fa.metrics(run)
    m.update(goal_dist_m=run["goal_dist_m"], max_update_wall_s=run["max_update_wall_s"])
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics_pointmass.json").write_text(json.dumps(m, indent=2, default=json_default) + "\n")
        np.savez_compressed(out / "series_pointmass.npz", times=run["times"], pos=run["pos"])
    return m


def cmd_maps(args: argparse.Namespace) -> dict[str, Any]:
    rows = []
    for k in range(args.first, args.first + args.n):
        gen = {"seed": 1000 + k, "n_columns": 8, "n_boxes": 3, "n_spheres": 3}
        wcfg = {"generate": gen}
        params = {"world": {"generate": gen}, "replan": False}  # prior = truth: every obstacle known
        w0 = time.perf_counter()
        try:
            if args.model == "pm":
                run = point_mass(wcfg, params)
                m = fa.metrics(run)
                m["goal_dist_m"] = run["goal_dist_m"]
            else:
                ov: dict[str, Any] = {"world.generate": gen}
                ov.update({f"controller.params.world_generate_{a}": b for a, b in gen.items()})
                ov["controller.params.replan"] = False
                run, br = run_mission(ov, args.duration, record_every_s=0.1)
                m = fa.metrics(run)
                m["goal_dist_m"] = float(np.linalg.norm(run["pos"][-1, 0] - br.sim.world.goal_ned_m))
        except Exception as exc:  # a map the planner cannot solve is reported, not hidden
            m = {"error": repr(exc)}
        m.update(seed=gen["seed"], wall_s=round(time.perf_counter() - w0, 1))
        rows.append(m)
        print(json.dumps(m, default=json_default), flush=True)
    ok = [r for r in rows if "error" not in r]
    summary = {
        "model": args.model, "maps": args.n, "failed": len(rows) - len(ok),
        "collisions_total": int(sum(r["collisions"] for r in ok)),
        "maps_with_collision": int(sum(r["collisions"] > 0 for r in ok)),
        "min_obstacle_clearance_m": min((r["min_obstacle_clearance_m"] for r in ok), default=None),
        "min_distance_m": min((r["min_distance_m"] for r in ok), default=None),
        "planner_time_s_max": max((r["planner_time_s"] for r in ok), default=None),
        "goal_reached": int(sum(r["goal_dist_m"] < 2.0 for r in ok)),
        "rows": rows,
    }  # fmt: skip
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        tag = "" if args.first == 0 else f"_from{args.first}"
        (out / f"maps_{args.model}{tag}.json").write_text(json.dumps(summary, indent=2, default=json_default) + "\n")
    return summary


def cmd_stall(args: argparse.Namespace) -> dict[str, Any]:
    """Per-update wall time of the planner drone in the point-mass loop: synchronous vs budgeted replans."""
    from fleet.controllers.formation import FormationController

    orig = FormationController.update
    log: list[tuple[float, float, bool]] = []

    def timed(self: FormationController, obs: Observation, nbs: list[Neighbour]) -> Any:
        w = time.perf_counter()
        sp = orig(self, obs, nbs)
        if self.drone_id == 0:
            log.append((obs.t_s, time.perf_counter() - w, self._session is not None))
        return sp

    FormationController.update = timed  # type: ignore[method-assign]
    out: dict[str, Any] = {}
    try:
        for rate in (0.0, 3000.0):
            log.clear()
            run = point_mass({}, {"replan_iters_per_s": rate})
            a = np.array([x[1] for x in log])
            m = fa.metrics(run)
            out[f"iters_per_s_{rate:g}"] = {
                "updates": len(a), "p50_ms": 1e3 * float(np.median(a)), "p99_ms": 1e3 * float(np.percentile(a, 99)),
                "max_ms": 1e3 * float(a.max()), "replans": m["replans"], "planner_time_s": m["planner_time_s"],
                "collisions": m["collisions"], "min_obstacle_clearance_m": m["min_obstacle_clearance_m"],
            }  # fmt: skip
            print(json.dumps(out[f"iters_per_s_{rate:g}"]), flush=True)
    finally:
        FormationController.update = orig  # type: ignore[method-assign]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("mission")
    a.add_argument("--att-ctrl", type=int, default=2)
    a.add_argument("--duration", type=float, default=None)
    a.add_argument("--set", action="append", default=[])
    a.add_argument("--plots", action="store_true")
    a.add_argument("--out")
    b = sub.add_parser("maps")
    b.add_argument("--n", type=int, default=20)
    b.add_argument("--first", type=int, default=0, help="first map index (seed 1000 + index)")
    b.add_argument("--model", choices=("pm", "6dof"), default="pm")
    b.add_argument("--duration", type=float, default=None)
    b.add_argument("--out")
    c = sub.add_parser("pointmass")
    c.add_argument("--out")
    sub.add_parser("stall")
    args = p.parse_args(argv)
    fn = {"mission": cmd_mission, "maps": cmd_maps, "pointmass": cmd_pointmass, "stall": cmd_stall}[args.cmd]
    res = fn(args)
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}, indent=2, default=json_default))
    return 0


if __name__ == "__main__":
    sys.exit(main())
