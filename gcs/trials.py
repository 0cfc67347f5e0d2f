"""`gcs trials SCENARIO --trials N --seed S`: Monte Carlo runs, per-trial metrics and the aggregate.

Default: the in-process batch runner (fleet.batch.run_batch, seed S+k for trial k) in a process
pool; each trial's series go through the same analysis as `gcs report` (gcs.report.analyse), so
trial metrics and report metrics are the same fields. `--sitl`: each trial is a small lockstep
`gcs demo` run (sequential, one run directory per trial).
"""

from __future__ import annotations

import json
import math
import tempfile
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fleet.batch import json_default

HIST_METRICS = ("consensus_time_s", "min_distance_m", "mean_nn_distance_m", "velocity_error_final_mps",
                "kcf_error_final_m", "order", "algebraic_connectivity_min", "collisions", "real_time_factor")


@dataclass(frozen=True)
class TrialJob:
    index: int
    scenario: str
    seed: int
    n_drones: int | None
    duration_s: float | None
    overrides: dict[str, Any]


def run_from_batch(res: Any, scenario_file: str | None = None) -> Any:
    """A gcs.analysis.RunData from a fleet.batch.BatchResult (what `gcs report` reads from series.npz)."""
    from gcs.analysis import RunData
    from gcs.report import _kind, _scenario_meta

    meta = _scenario_meta(scenario_file or res.scenario)
    m = res.to_metrics()
    meta.update({"sim_metrics": {k: m.get(k) for k in ("collisions", "crashed", "min_distance_m", "world")},
                 "bus": m.get("bus"), "delivery_ratio": m.get("delivery_ratio"), "seed": res.seed,
                 "real_time_factor": m.get("real_time_factor")})
    world_kind = (meta.get("world_params") or {}).get("kind")
    return RunData(run_dir=Path("."), source="batch", kind=_kind(res.scenario, res.world_truth, world_kind),
                   scenario=res.scenario, times=res.times, pos=res.pos, vel=res.vel, world=dict(res.world_truth),
                   ctrl=dict(res.ctrl_metrics), meta=meta, t0=float(res.times[0]) if len(res.times) else 0.0)


def _finished(world: Any) -> bool | None:
    """Completion from the world's metrics: a `finished`/`completed` flag (bool or per-drone list)."""
    if not isinstance(world, dict):
        return None
    for key in ("finished", "completed", "all_finished", "finished_all"):
        if key in world:
            v = world[key]
            if isinstance(v, list | tuple):
                return bool(v) and all(bool(x) for x in v)
            if isinstance(v, dict):
                return bool(v) and all(bool(x) for x in v.values())
            return bool(v)
    return None


def run_trial(job: TrialJob) -> dict[str, Any]:
    """One batch trial -> its metrics row (never raises: errors become {"error": ...})."""
    from fleet.batch import run_batch
    from gcs.report import analyse

    row: dict[str, Any] = {"trial": job.index, "seed": job.seed}
    try:
        res = run_batch(job.scenario, n_drones=job.n_drones, duration_s=job.duration_s, seed=job.seed,
                        overrides=job.overrides or None)
        run = run_from_batch(res, job.scenario)
        for k, v in (("dropout", job.overrides.get("fleet.dropout")), ("range_m", job.overrides.get("fleet.range_m"))):
            if v is not None:
                run.meta[k] = v
        with tempfile.TemporaryDirectory() as tmp:
            metrics, _ = analyse(run, Path(tmp))
        metrics.pop("notes", None)
        metrics.update({"delivery_ratio": res.to_metrics()["delivery_ratio"], "wall_time_s": round(res.wall_time_s, 3),
                        "world": res.sim_metrics.get("world", {})})
        metrics["finished"] = _finished(metrics["world"])
        row.update(metrics)
        row["ok"] = True
    except Exception as exc:  # noqa: BLE001 - one bad trial must not stop the others
        row.update(ok=False, error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(limit=3))
    return row


def aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Completion/success rates and mean/median/percentiles of every numeric top-level metric."""
    ok = [r for r in rows if r.get("ok")]
    fin = [r["finished"] for r in ok if r.get("finished") is not None]
    out: dict[str, Any] = {
        "trials": len(rows),
        "succeeded": len(ok),
        "success_rate": len(ok) / len(rows) if rows else None,
        "completion_rate": (sum(fin) / (len(fin) + len(rows) - len(ok))) if fin else None,
        "completion_known": len(fin),
        "errors": [{"trial": r["trial"], "seed": r["seed"], "error": r.get("error")} for r in rows if not r.get("ok")],
        "metrics": {},
    }
    keys = sorted({k for r in ok for k, v in r.items()
                   if isinstance(v, int | float) and not isinstance(v, bool) and k not in ("trial", "seed")})
    for k in keys:
        vals = np.array([float(r[k]) for r in ok if isinstance(r.get(k), int | float) and r.get(k) is not None
                         and math.isfinite(float(r[k]))])
        missing = len(ok) - vals.size
        if vals.size == 0:
            out["metrics"][k] = {"n": 0, "missing": missing}
            continue
        p = np.percentile(vals, [5, 25, 50, 75, 95])
        out["metrics"][k] = {"n": int(vals.size), "missing": missing, "mean": float(vals.mean()),
                             "std": float(vals.std()), "min": float(vals.min()), "p5": float(p[0]),
                             "p25": float(p[1]), "median": float(p[2]), "p75": float(p[3]), "p95": float(p[4]),
                             "max": float(vals.max())}
    return out


def histograms(rows: list[dict[str, Any]], out: Path) -> list[str]:
    """hist_<metric>.png for the main metrics that have values; returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for k in HIST_METRICS:
        vals = [float(r[k]) for r in rows if r.get("ok") and isinstance(r.get(k), int | float)
                and math.isfinite(float(r[k]))]
        if not vals:
            continue
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.hist(vals, bins=min(30, max(5, len(vals) // 3)))
        ax.set_xlabel(k)
        ax.set_ylabel("trials")
        ax.set_title(f"{k} over {len(vals)} trials")
        fig.tight_layout()
        fig.savefig(out / f"hist_{k}.png", dpi=100)
        plt.close(fig)
        files.append(f"hist_{k}.png")
    return files


def run_trials(jobs: list[TrialJob], workers: int, out: Path, progress: Any = None) -> list[dict[str, Any]]:
    """Run the jobs in a Pool(workers) (in-process for 1), appending each row to out/trials.jsonl."""
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    path = out / "trials.jsonl"
    path.write_text("", encoding="utf-8")

    def keep(row: dict[str, Any]) -> None:
        rows.append(row)
        with path.open("a", encoding="utf-8") as fh:
            fh.write(json.dumps({k: v for k, v in row.items() if k != "traceback"}, default=json_default) + "\n")
        if progress is not None:
            progress(row)

    if workers <= 1:
        for j in jobs:
            keep(run_trial(j))
    else:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(workers) as pool:
            for row in pool.imap_unordered(run_trial, jobs):
                keep(row)
    rows.sort(key=lambda r: r["trial"])
    return rows


def write_aggregate(rows: list[dict[str, Any]], out: Path, info: dict[str, Any]) -> dict[str, Any]:
    agg = {**info, **aggregate(rows)}
    agg["histograms"] = histograms(rows, out)
    (out / "aggregate.json").write_text(json.dumps(agg, indent=2, default=json_default) + "\n", encoding="utf-8")
    return agg


def run_sitl_trials(scenario: Path, args: Any, out: Path, overrides: dict[str, Any], progress: Any = None
                    ) -> list[dict[str, Any]]:
    """--sitl: trial k is a lockstep `gcs demo` (seed S+k) in out/trial_<k>; rows from its metrics.json.

    Only fleet.dropout of the overrides applies (the SITL path has no generic override).
    """
    from gcs.demo import DemoOptions, run_demo

    out.mkdir(parents=True, exist_ok=True)
    path = out / "trials.jsonl"
    path.write_text("", encoding="utf-8")
    rows: list[dict[str, Any]] = []
    for k in range(args.trials):
        seed = args.seed + k
        row: dict[str, Any] = {"trial": k, "seed": seed, "run_dir": str(out / f"trial_{k}")}
        try:
            opt = DemoOptions(mission="flock", scenario=str(scenario), drones=args.drones, duration_s=args.duration,
                              out=out / f"trial_{k}", dropout=overrides.get("fleet.dropout"), lockstep=True,
                              base_port=args.base_port, fleet=args.fleet, seed=seed, quiet=True)
            _, metrics = run_demo(opt)
            metrics = dict(metrics or {})
            metrics.pop("notes", None)
            sm = json.loads((out / f"trial_{k}" / "sim_metrics.json").read_text()) if \
                (out / f"trial_{k}" / "sim_metrics.json").is_file() else {}
            metrics["world"] = sm.get("world", {})
            metrics["finished"] = _finished(metrics["world"])
            row.update(metrics)
            row["ok"] = True
        except Exception as exc:  # noqa: BLE001 - report and go on with the next trial
            row.update(ok=False, error=f"{type(exc).__name__}: {exc}")
        rows.append(row)
        with path.open("a", encoding="utf-8") as fh:
            fh.write(json.dumps(row, default=json_default) + "\n")
        if progress is not None:
            progress(row)
    return rows


# ---- race scenarios (ring world): fleet.trials and the paper's figures ---------------------------


def _call_signs(scenario: Path, n: int) -> list[str]:
    """Per-drone lqr_race call signs (drone_presets), drone<i> where none is set."""
    from fleet.batch import _as_scenario
    from fleet.controllers.lqr_race import params_for_drone

    params = _as_scenario(scenario).controller.params
    return [str(params_for_drone(params, i).get("name") or f"drone{i}") for i in range(n)]


def _sitl_race_trials(path: Path, args: Any, out: Path, progress: Any = None) -> list[dict[str, Any]]:
    """Trial k = a lockstep `gcs demo race` with seed S+k in out/trial_<k>; fleet.trials-shaped rows."""
    from gcs.analysis.racing import sitl_trial
    from gcs.demo import DemoOptions, run_demo

    rows: list[dict[str, Any]] = []
    for k in range(args.trials):
        seed, d = args.seed + k, out / f"trial_{k}"
        try:
            run_demo(DemoOptions(mission="race", scenario=str(path), drones=args.drones, duration_s=args.duration,
                                 out=d, lockstep=True, base_port=args.base_port, fleet=args.fleet, seed=seed,
                                 quiet=True))
            sm = json.loads((d / "sim_metrics.json").read_text(encoding="utf-8"))
            row = sitl_trial(k, seed, d, sm, _call_signs(path, int(sm.get("n_drones") or args.drones or 1)))
        except Exception as exc:  # noqa: BLE001 - report and go on with the next trial
            row = {"trial": k, "seed": seed, "source": "sitl", "n_drones": 0, "drones": [],
                   "error": f"{type(exc).__name__}: {exc}"}
        rows.append(row)
        if progress is not None:
            progress(row)
    return rows


def run_race_trials(path: Path, args: Any, out: Path, overrides: dict[str, Any], workers: int,
                    progress: Any = None) -> dict[str, Any]:
    """`gcs trials` for a ring-world scenario: fleet.trials rows, aggregate, figures and summary.md in out.

    Default: `args.trials` batch-runner trials, seed S+k. `args.sweep`: one trial per (eta, zeta, rho)
    of the paper's Fig. 1 grid, all on seed S. `args.sitl`: each trial a lockstep `gcs demo race`;
    with `args.compare` the batch runner also flies those seeds and compare.json holds the agreement.
    Returns the aggregate (fleet.trials.aggregate keys, plus figures and compare when made).
    """
    from fleet import trials as ft
    from gcs.analysis import racing

    out.mkdir(parents=True, exist_ok=True)
    partial = out / "trials.jsonl"  # appended as trials finish (kept if the run is interrupted), rewritten sorted
    partial.write_text("", encoding="utf-8")

    def tick(_done: int, _total: int, row: dict[str, Any]) -> None:
        with partial.open("a", encoding="utf-8") as fh:
            fh.write(json.dumps({k: v for k, v in row.items() if k != "samples"}, default=json_default) + "\n")
        if progress is not None:
            progress(row)

    if args.sitl and (overrides or args.sweep):
        raise ValueError("--sitl races take no --set/--dropout/--sweep (the SITL path has no generic override)")
    if args.sweep:
        ovs = racing.sweep_overrides(overrides)
        rows = ft.run_trials(path, len(ovs), args.seed, workers, ovs, tick, seeds=[args.seed] * len(ovs),
                             keep_samples=False)
    elif args.sitl:
        rows = _sitl_race_trials(path, args, out, lambda row: tick(0, 0, row))
    else:
        if args.drones or args.duration:
            overrides = {**overrides, **({"fleet.n_drones": args.drones} if args.drones else {}),
                         **({"fleet.duration_s": args.duration} if args.duration else {})}
        rows = ft.run_trials(path, args.trials, args.seed, workers, overrides or None, tick)
    agg = ft.aggregate(rows)
    ft.write_results(out, rows, agg)
    figs = racing.trial_figures(rows, ft.pooled_samples(rows), out)
    text = [f"# gcs trials {path.name}", ""]
    if args.sweep:
        racing.sweep_figure(rows, out / "fig1_sweep_grid.png")
        figs.append("fig1_sweep_grid.png")
        text.append(racing.sweep_markdown(rows))
    else:
        text.append(racing.summary_markdown(rows, agg, "SITL (lockstep)" if args.sitl else "batch runner"))
    if args.sitl and args.compare:
        same = {"fleet.n_drones": args.drones} if args.drones else None
        batch = ft.run_trials(path, args.trials, args.seed, workers, same, None, keep_samples=False)
        cmp = racing.compare_paths(batch, rows)
        (out / "compare.json").write_text(json.dumps(cmp, indent=2) + "\n", encoding="utf-8")
        agg["compare"] = cmp
        text.append(racing.compare_markdown(cmp))
    (out / "summary.md").write_text("\n".join(text), encoding="utf-8")
    agg["figures"] = figs
    return agg
