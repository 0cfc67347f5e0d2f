"""`gcs report RUN_DIR`: metrics.json, PNG plots and report.md from a SITL or batch run directory.

The directory is read into a RunData by gcs.analysis.run_dir (SITL and batch runs on the same
time grid), and the same analysis runs on it, so batch and SITL give the same metrics.
"""

from __future__ import annotations

import importlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from fleet.batch import json_default
from gcs.analysis import ANALYSERS, RunData
from gcs.analysis.common import min_distance_series
from gcs.analysis.run_dir import load_run, read_json
from gcs.analysis.timeline import timeline_events, timeline_lines
from simulator.recorder import read_truth


# ---- analysis ----------------------------------------------------------------------------
def _base_metrics(run: RunData) -> dict[str, Any]:
    sm = run.meta.get("sim_metrics") or {}

    md = min_distance_series(run.pos) if run.n_drones > 1 else np.array([math.inf])
    sampled = float(md.min()) if np.isfinite(md).any() else None
    return {
        "scenario": run.scenario or None,
        "kind": run.kind,
        "source": run.source,
        "n_drones": run.n_drones,
        "duration_s": round(float(run.times[-1] - run.t0), 3),
        "mission_start_t_s": round(run.t0, 3),
        "collisions": sm.get("collisions"),
        "crashed": sm.get("crashed"),
        "min_distance_m": sm.get("min_distance_m") if sm.get("min_distance_m") is not None else
        (None if sampled is None else round(sampled, 4)),
        "dropout": run.meta.get("dropout"),
        "range_m": run.meta.get("range_m"),
        "real_time_factor": run.meta.get("real_time_factor"),
    }


def _analyser(kind: str) -> tuple[Any, tuple[str, ...]]:
    """The kind's analyse function and its module's KEY_METRICS (the generic analysis when it cannot be loaded)."""
    spec = ANALYSERS.get(kind, ANALYSERS["generic"])
    mod, fn = spec.split(":")
    try:
        m = importlib.import_module(mod)
        return getattr(m, fn), tuple(getattr(m, "KEY_METRICS", ()))
    except (ImportError, AttributeError):
        mod, fn = ANALYSERS["generic"].split(":")
        m = importlib.import_module(mod)
        return getattr(m, fn), tuple(getattr(m, "KEY_METRICS", ()))


def bus_notes(bus: dict[str, Any] | None) -> list[str]:
    """Warnings from bus_stats.json: companions whose radio emulation never got ground truth."""
    drones = (bus or {}).get("drones") or {}
    starved = sorted(int(k) for k, v in drones.items() if isinstance(v, dict) and v.get("truth_received") == 0)
    if not starved:
        return []
    dropped = ((bus or {}).get("totals") or {}).get("dropped_no_truth")
    return [f"drone(s) {starved} received no ground truth from the simulator over Zenoh, so their radio emulation "
            f"dropped every neighbour message (dropped_no_truth = {dropped}): they flew without neighbours"]


def analyse(run: RunData, out: Path) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """Base metrics + the mission kind's analyser."""
    out.mkdir(parents=True, exist_ok=True)
    run.notes.extend(bus_notes(run.meta.get("bus")))
    metrics = _base_metrics(run)
    analyser, _ = _analyser(run.kind)
    extra, figs = analyser(run, out)
    metrics.update(extra)
    metrics["notes"] = list(run.notes)
    return metrics, figs


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


# report.md's key-metrics table: these base rows, with the mission analyser's KEY_METRICS between them
KEY_METRICS_HEAD = ("n_drones", "duration_s", "collisions", "min_distance_m")
KEY_METRICS_TAIL = ("dropout", "range_m", "real_time_factor")


def key_metrics(kind: str) -> tuple[str, ...]:
    """The rows of report.md's key-metrics table for a run of this mission kind."""
    return KEY_METRICS_HEAD + _analyser(kind)[1] + KEY_METRICS_TAIL


def write_report(run_dir: str | Path, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Analyse run_dir, write metrics.json, PNGs and report.md into out_dir (default run_dir)."""
    run = load_run(run_dir)
    out = Path(out_dir) if out_dir is not None else run.run_dir
    if run.source == "batch" and out == run.run_dir and not (out / "batch_metrics.json").exists():
        mj = out / "metrics.json"
        if mj.is_file():  # keep the batch runner's own summary beside ours
            (out / "batch_metrics.json").write_text(mj.read_text(encoding="utf-8"), encoding="utf-8")
    metrics, figs = analyse(run, out)
    if run.source == "batch":
        bm = read_json(run.run_dir / "batch_metrics.json") or {}
        for k in ("seed", "delivery_ratio", "bus", "wall_time_s", "world"):
            if k in bm:
                metrics.setdefault(k, bm[k])
    elif run.meta.get("bus"):
        metrics["bus_stats_file"] = "bus_stats.json"
    metrics["figures"] = [f for f, _ in figs]
    metrics["timeline"] = run_timeline(run)
    write_view_file(run.run_dir, out, metrics)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=json_default) + "\n", encoding="utf-8")
    lines = [f"# Run report: {run.scenario or run.run_dir.name}", "",
             f"{run.source} run, {run.n_drones} drone(s), mission kind `{run.kind}`, "
             f"{metrics['duration_s']:g} s of sim time from t = {run.t0:.2f} s.", "", "## Key metrics", "",
             "| metric | value |", "|---|---|"]
    lines += [f"| `{k}` | {_fmt(metrics.get(k))} |" for k in key_metrics(run.kind) if k in metrics]
    lines += ["", "All figures are in `metrics.json` (fields: docs/gcs.md).", "", "## Figures", ""]
    lines += [f"- `{f}`: {cap}\n\n  ![{cap}]({f})" for f, cap in figs]
    if metrics["timeline"]:
        lines += ["", "## Timeline", "", "Absent companions, router outages and every mode change from the mission "
                  "start on (sim time):", ""] + timeline_lines(metrics["timeline"], float(run.times[-1]))
    if run.notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in run.notes]
    (out / "report.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return metrics


def run_timeline(run: RunData) -> list[dict[str, Any]]:
    """timeline_events of a SITL run (truth.npz's modes, sim_metrics.json's absences and router outages)."""
    sm = run.meta.get("sim_metrics") or {}
    tr = read_truth(run.run_dir) if run.source == "sitl" else None
    if tr is None or "mode" not in tr or "armed" not in tr:
        t, mode, armed = np.zeros(0), np.zeros((0, run.n_drones), int), np.zeros((0, run.n_drones), bool)
    else:
        t, mode, armed = tr["t_s"], tr["mode"], tr["armed"]
    return timeline_events(t, mode, armed, sm.get("companion_absences") or [], sm.get("router_outages") or [],
                           run.t0)


def write_view_file(run_dir: Path, out: Path, metrics: dict[str, Any]) -> None:
    """out/run.rrd for `gcs view RUN_DIR` and `rerun run.rrd` (gcs/view/replay.py); a note when it cannot be."""
    from gcs.view import ViewUnavailable

    try:
        from gcs.view.replay import write_rrd

        write_rrd(run_dir, out / "run.rrd")
        metrics["view_file"] = "run.rrd"
    except ViewUnavailable as exc:
        metrics.setdefault("notes", []).append(f"run.rrd not written: {exc}")
    except Exception as exc:  # the 3-D replay never costs the report
        metrics.setdefault("notes", []).append(f"run.rrd not written: {exc!r}")
