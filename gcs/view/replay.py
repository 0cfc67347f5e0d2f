"""A run directory as a Rerun recording: RUN_DIR/run.rrd, replayable with `gcs view RUN_DIR` or `rerun run.rrd`.

Reads what `gcs report` reads (gcs.analysis.run_dir.load_run: truth.npz or series.npz, run.json, the companions'
controller metrics, sim_metrics.json) plus truth.npz's attitude, mode, armed and crash arrays, and
computes the time series with the report's own analysis functions (gcs.analysis), on the whole
recording (takeoff included), so the plots match the report's figures over the mission window.
What a run directory does not hold is not shown: neighbour-link deliveries are only in the live view
(`gcs view`, saved with --save), the bus_stats.json of a run holds end totals only.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from gcs.view import rrd
from gcs.view.scene import Scene, ring_centres_from_world, scene_from_scenario
from simulator.recorder import read_truth

RRD_NAME = "run.rrd"
OFFBOARD = 5  # simulator.autopilot.modes.FlightMode.OFFBOARD: batch runs record no mode


def _full_truth(run: Any) -> dict[str, Any]:
    """The whole recording (not cut to the mission window): times, pos, vel, quat, mode, armed, crashed, world."""
    d = Path(run.run_dir)
    out: dict[str, Any] = {}  # arrays, and "world": a dict of arrays
    z = read_truth(d) if run.source == "sitl" else None
    if z is not None:
        out = {"times": z["t_s"], "pos": z["pos_ned_m"], "vel": z["vel_ned_mps"]}
        for src, dst in (("quat_wxyz", "quat"), ("mode", "mode"), ("armed", "armed"), ("crashed", "crashed")):
            if src in z:
                out[dst] = z[src]
        out["world"] = {k[6:]: v for k, v in z.items() if k.startswith("world_")}
    else:
        out = {"times": run.times, "pos": run.pos, "vel": run.vel, "world": dict(run.world)}
    k, n = out["pos"].shape[:2]
    out.setdefault("quat", np.tile([1.0, 0.0, 0.0, 0.0], (k, n, 1)))
    out.setdefault("mode", np.full((k, n), OFFBOARD))
    out.setdefault("armed", np.ones((k, n), bool))
    out.setdefault("crashed", np.zeros((k, n), bool))
    return out


def log_run(rec: Any, run_dir: str | Path) -> Scene:
    """Everything a run directory holds, into rec (static scene, drones, world, series, events)."""
    from gcs.analysis.flocking import q_hat_from_ctrl
    from gcs.analysis.run_dir import load_run

    run = load_run(run_dir)
    full = _full_truth(run)
    scene = scene_from_scenario(run.flown, run.n_drones, run.meta.get("seed"), kind=run.kind)
    scene = ring_centres_from_world(full["world"], scene)
    t, pos = full["times"], full["pos"]
    rec.send_blueprint(rrd.blueprint(scene, rrd.eye_for(pos[len(pos) // 2:])))
    rrd.log_static(rec, scene)
    rrd.log_drones(rec, t, pos, full["quat"], full["mode"], full["armed"], full["crashed"])
    trail_t = np.arange(t[0], t[-1] + 1e-9, rrd.TRAIL_EVERY_S) if len(t) else np.zeros(0)
    rrd.log_trails(rec, trail_t, [rrd.trail_strips(t, pos, tt) for tt in trail_t])
    world = full["world"]
    leader = world.get("leader_state")
    if leader is not None and np.ndim(leader) == 2 and len(leader) == len(t):
        rrd.log_leader(rec, t, leader)
    q_hat = q_hat_from_ctrl(run.ctrl)
    if q_hat is not None:
        rrd.log_leader_estimates(rec, run.times, q_hat)
    nr = world.get("next_ring")
    if nr is not None and np.ndim(nr) == 2 and len(nr) == len(t):
        rrd.log_next_rings(rec, t, nr, scene)
    if scene.offsets_ned_m is not None:
        from gcs.analysis.formation import leader_reference

        ref = leader_reference({"ctrl": run.ctrl})
        if ref is not None:
            rrd.log_slots(rec, run.times, ref, scene.offsets_ned_m)
    for name, v in rrd.metric_series(t, pos, full["vel"], world, scene).items():
        rrd.log_series(rec, name, t, v)
    events = (run.meta.get("sim_metrics") or {}).get("collision_events") or []
    rrd.log_collisions(rec, events, t, pos)
    if run.meta.get("mission_start_t_s", run.t0) is not None:
        rrd.log_text(rec, run.t0, f"mission {run.scenario or run.kind} starts ({run.n_drones} drones)")
    for note in (*scene.notes, *run.notes):
        rrd.log_text(rec, float(t[0]) if len(t) else 0.0, f"note: {note}", "DEBUG")
    return scene


def write_rrd(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write RUN_DIR/run.rrd (or out) and return its path; ViewUnavailable without rerun-sdk."""
    d = Path(run_dir)
    path = Path(out) if out is not None else d / RRD_NAME
    rec = rrd.new_recording(recording_id=f"run-{d.resolve().name}")
    tmp = path.with_suffix(".tmp.rrd")
    rec.save(tmp)
    try:
        log_run(rec, d)
        rec.flush()
    finally:
        rec.disconnect()
    tmp.replace(path)
    return path


def view_run(run_dir: str | Path, web: bool = False, grpc_port: int | None = None, web_port: int | None = None,
             say: Any = print, wait: bool = True, screenshot: Path | None = None) -> Path:
    """`gcs view RUN_DIR`: write run.rrd when missing or older than the run's truth, open it in a viewer.

    Web: serves it on 127.0.0.1 and, with wait, blocks until Ctrl-C (the server dies with it).
    Native: the window is left open; with screenshot, waits until the viewer saved it and quit.
    Returns the .rrd path."""
    from gcs.view import ViewUnavailable
    from gcs.view.live import DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT, open_viewer

    d = Path(run_dir)
    path = d / RRD_NAME if d.is_dir() else d
    sources = [d / f for f in ("truth.npz", "truth.parts", "series.npz", "run.json")] if d.is_dir() else []
    newest = max((p.stat().st_mtime for p in sources if p.exists()), default=0.0)
    if d.is_dir() and (not path.is_file() or path.stat().st_mtime < newest):
        say(f"view: writing {write_rrd(d)}")
    if not path.is_file():
        raise ValueError(f"{run_dir}: neither a run directory nor an .rrd file")
    v = open_viewer(web, grpc_port or DEFAULT_GRPC_PORT, web_port or DEFAULT_WEB_PORT, paths=(str(path),), say=say,
                    screenshot=screenshot)
    if screenshot is not None:
        try:
            code = v.proc.wait(timeout=300)
        except subprocess.TimeoutExpired:
            v.stop()
            raise ViewUnavailable(f"the viewer did not save {screenshot} within 300 s") from None
        if code != 0 or not Path(screenshot).is_file():
            raise ViewUnavailable(f"the viewer exited with code {code} without saving {screenshot}")
        say(f"view: screenshot of {path} in {screenshot}")
        return path
    if not v.web:
        say(f"view: {path} in the native viewer (pid {v.proc.pid}); also `rerun {path}`")
        return path
    say(f"view: {path} at {v.url}  (Ctrl-C to stop)")
    if wait:
        import time

        try:
            while v.proc.poll() is None:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            v.stop()
    return path
