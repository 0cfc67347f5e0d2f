"""A run directory -> RunData: what `gcs report`, `gcs view RUN_DIR` and the trials read.

SITL run directory (docs/gcs.md): truth.npz (else the truth.parts/ a killed simulator left, else the
drones' tlogs), sim_metrics.json, companions/drone_<i>.jsonl, run.json (written by `gcs demo`),
bus_stats.json. Batch run directory (fleet.batch BatchResult.save): metrics.json + series.npz. Both
become a RunData on the same time grid, so batch and SITL give the same metrics.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from gcs.analysis import RunData, mission_kind
from simulator.recorder import read_truth

JSONL_MAX_AGE_S = 0.25  # a grid time this far from every companion sample counts as missing
TLOG_RATE_HZ = 10.0


class ReportError(ValueError):
    """The run directory has nothing to report on."""


# ---- loading -----------------------------------------------------------------------------
def read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def scenario_meta(sc: Any) -> dict[str, Any]:
    """dropout, range_m, controller params and world params of a fleet.scenario.Scenario (empty for None)."""
    if sc is None:
        return {}
    return {"scenario": sc.name, "scenario_file": sc.source, "dropout": sc.fleet.dropout,
            "range_m": sc.fleet.range_m, "controller": sc.controller.name,
            "controller_params": dict(sc.controller.params), "world_params": dict(sc.world.params)}


def run_scenario(run_dir: Path, name_or_path: str | None, notes: list[str]) -> Any:
    """The scenario a run flew: its RUN_DIR/scenario.json (written by gcs demo and the batch runner, flags
    and overrides applied), else the file it names read today (said in notes); None when neither."""
    from fleet.scenario import ScenarioError, find_scenario, load_scenario, read_scenario_record

    try:
        sc = read_scenario_record(run_dir)
    except ScenarioError as exc:
        notes.append(f"{exc}; the scenario file is used instead")
        sc = None
    if sc is not None or not name_or_path:
        return sc
    try:
        sc = load_scenario(find_scenario(name_or_path))
    except (ValueError, OSError):
        return None
    notes.append(f"no scenario.json in the run directory: scenario parameters from {sc.source} as it is today")
    return sc


def _resample_jsonl(path: Path, times: np.ndarray) -> tuple[dict[str, np.ndarray], float | None]:
    """Companion metrics on the grid (last sample at or before each time, NaN if older than 0.25 s)."""
    ts: list[float] = []
    rows: list[dict[str, float]] = []
    t_mission: float | None = None
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return {}, None
    for line in lines:
        try:
            d = json.loads(line)
            t = float(d["t_s"])
            m = d.get("metrics", {}) or {}
        except (ValueError, KeyError, TypeError):
            continue  # a torn last line or junk: skip it
        if not math.isfinite(t) or not isinstance(m, dict):
            continue
        if d.get("mission") and t_mission is None:
            t_mission = t
        ts.append(t)
        rows.append({k: float(v) for k, v in m.items() if isinstance(v, int | float)})
    if not ts:
        return {}, t_mission
    order = np.argsort(ts, kind="stable")
    t_arr = np.asarray(ts)[order]
    rows = [rows[i] for i in order]
    # linear interpolation between the companion's samples (the estimate at the grid time, not up to
    # 0.1 s older); grid times farther than JSONL_MAX_AGE_S from every sample are missing
    j = np.clip(np.searchsorted(t_arr, times), 1, max(1, t_arr.size - 1))
    gap = np.minimum(np.abs(times - t_arr[j - 1]), np.abs(t_arr[np.minimum(j, t_arr.size - 1)] - times))
    valid = (gap <= JSONL_MAX_AGE_S) & (times >= t_arr[0] - JSONL_MAX_AGE_S) & (times <= t_arr[-1] + JSONL_MAX_AGE_S)
    out: dict[str, np.ndarray] = {}
    for name in sorted({k for r in rows for k in r}):
        col = np.array([r.get(name, np.nan) for r in rows])
        ok = np.isfinite(col)
        v = np.full(times.shape, np.nan)
        if ok.any():
            v[valid] = np.interp(times[valid], t_arr[ok], col[ok])
        out[name] = v
    return out, t_mission


def _tlog_series(run_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Positions/velocities from the drones' tlogs (LOCAL_POSITION_NED), resampled at 10 Hz."""
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    paths = sorted(run_dir.glob("drone_*.tlog"), key=lambda p: int(p.stem.split("_")[1]))
    if not paths:
        return None
    per: list[np.ndarray] = []
    for p in paths:
        rows = []
        try:
            mlog = mavutil.mavlink_connection(str(p), dialect="ardupilotmega")
            while True:
                m = mlog.recv_match(type="LOCAL_POSITION_NED")
                if m is None:
                    break
                rows.append((m.time_boot_ms / 1000.0, m.x, m.y, m.z, m.vx, m.vy, m.vz))
        except Exception:  # a truncated tlog keeps what was read
            pass
        per.append(np.array(rows).reshape(-1, 7))
    if any(a.shape[0] < 2 for a in per):
        return None
    t_lo = max(a[0, 0] for a in per)
    t_hi = min(a[-1, 0] for a in per)
    if t_hi <= t_lo:
        return None
    times = np.arange(t_lo, t_hi + 1e-9, 1.0 / TLOG_RATE_HZ)
    data = np.stack([np.stack([np.interp(times, a[:, 0], a[:, c]) for c in range(1, 7)], axis=-1) for a in per],
                    axis=1)  # (k, n, 6)
    return times, data[..., :3], data[..., 3:]


def run_kind(meta: dict[str, Any]) -> str:
    """The run's mission kind from its metadata: the world kind the simulator recorded (sim_metrics.json, the
    batch metrics.json), else the scenario's [world] kind; "generic" when neither is known."""
    recorded = (meta.get("sim_metrics") or {}).get("world_kind")
    return mission_kind(recorded or (meta.get("world_params") or {}).get("kind"))


def load_run(run_dir: str | Path) -> RunData:
    """Read a SITL or batch run directory into a RunData cut to the mission window."""
    d = Path(run_dir)
    if not d.is_dir():
        raise ReportError(f"{d}: no such run directory")
    run_json = read_json(d / "run.json")
    notes: list[str] = []
    t0: float | None  # the mission start (sim s); a float by the end of either branch
    if (d / "series.npz").is_file():
        src = "batch"
        z = np.load(d / "series.npz")
        bm = read_json(d / "batch_metrics.json") or read_json(d / "metrics.json")
        times, pos, vel = z["times"], z["pos"], z["vel"]
        world = {k[6:]: z[k] for k in z.files if k.startswith("truth_")}
        ctrl = {k[5:]: z[k] for k in z.files if k.startswith("ctrl_")}
        scenario = str(run_json.get("scenario") or bm.get("scenario") or "")
        meta: dict[str, Any] = {"sim_metrics": {k: bm.get(k) for k in ("collisions", "crashed", "min_distance_m",
                                                                          "collision_events", "world",
                                                                          "world_kind")},
                                "bus": bm.get("bus"), "delivery_ratio": bm.get("delivery_ratio"),
                                "seed": bm.get("seed"), "real_time_factor": bm.get("real_time_factor")}
        t0 = float(times[0]) if times.size else 0.0
        t_end = None
    else:
        src = "sitl"
        sim_metrics = read_json(d / "sim_metrics.json")
        if not sim_metrics:
            notes.append("sim_metrics.json missing (simulator still running or killed): collisions unknown")
        world = {}
        z = read_truth(d)
        if z is not None:
            times, pos, vel = z["t_s"], z["pos_ned_m"], z["vel_ned_mps"]
            world = {k[6:]: v for k, v in z.items() if k.startswith("world_")}
            for k in ("torque_disturbance_body_Nm", "eso_disturbance_Nm"):  # physics truth and the ESO estimate
                if k in z:
                    world[k] = z[k]
            if not (d / "truth.npz").is_file():
                notes.append("truth.npz missing (simulator killed): truth from the recorder's truth.parts/")
        else:
            tl = _tlog_series(d)
            if tl is None:
                raise ReportError(f"{d}: neither truth.npz, series.npz nor readable drone_<k>.tlog files")
            times, pos, vel = tl
            notes.append("truth.npz missing: positions from telemetry (tlogs), no leader truth")
        scenario = str(run_json.get("scenario") or "")
        meta = {"sim_metrics": sim_metrics, "bus": read_json(d / "bus_stats.json") or None,
                "real_time_factor": sim_metrics.get("real_time_factor")}
        n = pos.shape[1]
        ctrl_lists: dict[str, list[np.ndarray]] = {}
        t_starts = []
        comp_dir = d / "companions"
        for i in range(n):
            m, t_m = _resample_jsonl(comp_dir / f"drone_{i}.jsonl", times)
            if t_m is not None:
                t_starts.append(t_m)
            for k, v in m.items():
                ctrl_lists.setdefault(k, [np.full(times.shape, np.nan) for _ in range(n)])[i] = v
        ctrl = {k: np.stack(v, axis=1) for k, v in ctrl_lists.items()}
        if not ctrl:
            notes.append("companions/drone_<i>.jsonl missing: no controller metrics (KCF error)")
        t0 = run_json.get("mission_start_t_s")
        if t0 is None and t_starts:
            t0 = min(t_starts)
        if t0 is None:
            t0 = float(times[0]) if times.size else 0.0
            notes.append("mission start unknown: the whole recording is used")
        t0 = float(t0)
        t_end = run_json.get("mission_end_t_s")
    keep = times >= t0 - 1e-6
    if t_end is not None:
        keep &= times <= float(t_end) + 1e-6
    if not keep.any():
        raise ReportError(f"{d}: no samples in the mission window [{t0}, {t_end}]")
    times, pos, vel = times[keep], pos[keep], vel[keep]
    world = {k: v[keep] for k, v in world.items() if v.shape[:1] == keep.shape}
    ctrl = {k: v[keep] for k, v in ctrl.items() if v.shape[:1] == keep.shape}
    flown = run_scenario(d, run_json.get("scenario_file") or scenario, notes)
    sc_meta = scenario_meta(flown)
    meta.update({k: v for k, v in sc_meta.items() if k not in meta})
    for k in ("dropout", "range_m", "n_drones", "seed", "lockstep", "mission"):
        if k in run_json and run_json[k] is not None:
            meta[k] = run_json[k]
    scenario = scenario or str(meta.get("scenario", ""))
    return RunData(run_dir=d, source=src, kind=run_kind(meta), scenario=scenario, times=times,
                   pos=pos, vel=vel, world=world, ctrl=ctrl, meta=meta, t0=t0, notes=notes, flown=flown)
