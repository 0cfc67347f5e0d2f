"""`gcs trials SCENARIO --trials N --seed S`: Monte Carlo runs, per-trial metrics and the aggregate.

Every trial runs through the one trials layer (fleet/trials.py: spawn pool, trials.jsonl writer,
statistics). Race scenarios (world kind "rings") plug in `fleet.trials.RACE`; every other mission plugs
in ANALYSED: the batch runner's run (seed S+k for trial k) through `gcs report`'s analyser of the
scenario's kind (gcs.report.analyse), so trial metrics and report metrics are the same fields.
`--sitl`: each trial is a small lockstep `gcs demo` run (sequential, one run directory per trial).
"""

from __future__ import annotations

import json
import math
import tempfile
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fleet.batch import json_default
from fleet.trials import TrialKind, TrialsLog, describe

HIST_METRICS = ("consensus_time_s", "min_distance_m", "mean_nn_distance_m", "velocity_error_final_mps",
                "kcf_error_final_m", "order", "algebraic_connectivity_min", "collisions", "real_time_factor")
METRIC_FIELDS = ("n", "mean", "std", "min", "p5", "p25", "median", "p75", "p95", "max")


def trial_overrides(overrides: Mapping[str, Any], drones: int | None, duration_s: float | None) -> dict[str, Any]:
    """The --set/--dropout overrides with --drones and --duration as fleet.n_drones / fleet.duration_s."""
    return {**overrides, **({"fleet.n_drones": drones} if drones else {}),
            **({"fleet.duration_s": duration_s} if duration_s else {})}


def run_from_batch(res: Any) -> Any:
    """A gcs.analysis.RunData from a fleet.batch.BatchResult (what `gcs report` reads from series.npz)."""
    from gcs.analysis import RunData
    from gcs.analysis.run_dir import run_kind, scenario_meta

    meta = scenario_meta(res.scenario_flown)  # the trial's overrides applied, not the file's values
    m = res.to_metrics()
    meta.update({"sim_metrics": {k: res.sim_metrics.get(k) for k in ("collisions", "crashed", "min_distance_m",
                                                                     "world", "world_kind")},
                 "bus": m.get("bus"), "delivery_ratio": m.get("delivery_ratio"), "seed": res.seed,
                 "real_time_factor": m.get("real_time_factor")})
    return RunData(run_dir=Path("."), source="batch", kind=run_kind(meta), scenario=res.scenario, times=res.times,
                   pos=res.pos, vel=res.vel, world=dict(res.world_truth), ctrl=dict(res.ctrl_metrics), meta=meta,
                   t0=float(res.times[0]) if len(res.times) else 0.0, flown=res.scenario_flown)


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


def analysed_trial(scenario_path: str, trial: int, seed: int, overrides: Mapping[str, Any] | None = None,
                   keep_samples: bool = False) -> dict[str, Any]:
    """One batch run through the analyser of the scenario's kind -> its metrics row (never raises: errors
    become {"ok": False, "error": ...}). keep_samples: unused (the row holds summary figures only)."""
    from fleet.batch import run_batch
    from gcs.report import analyse

    ov = dict(overrides or {})
    row: dict[str, Any] = {"trial": trial, "seed": seed}
    try:
        res = run_batch(scenario_path, seed=seed, overrides=ov or None)
        run = run_from_batch(res)
        with tempfile.TemporaryDirectory() as tmp:
            metrics, _ = analyse(run, Path(tmp))
        metrics.pop("notes", None)
        metrics.update({"delivery_ratio": res.to_metrics()["delivery_ratio"], "wall_time_s": round(res.wall_time_s, 3),
                        "world": res.sim_metrics.get("world", {})})
        metrics["finished"] = _finished(metrics["world"])
        row.update(metrics)
        row["ok"] = True
    except Exception as exc:  # one bad trial must not stop the others
        row.update(ok=False, error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(limit=3))
    return row


def metrics_aggregate(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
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
        d = describe(vals, METRIC_FIELDS)
        out["metrics"][k] = {"n": d["n"], "missing": missing, **{f: d[f] for f in METRIC_FIELDS[1:]}}
    return out


# every mission but the race: its run through `gcs report`'s analyser
ANALYSED = TrialKind("analysed", analysed_trial, metrics_aggregate)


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


def write_aggregate(rows: list[dict[str, Any]], out: Path, info: dict[str, Any]) -> dict[str, Any]:
    """out/aggregate.json (info + metrics_aggregate + the histogram files) and the histograms."""
    agg = {**info, **metrics_aggregate(rows)}
    agg["histograms"] = histograms(rows, out)
    (out / "aggregate.json").write_text(json.dumps(agg, indent=2, default=json_default) + "\n", encoding="utf-8")
    return agg


def _demo_mission(world_kind: str) -> str:
    """The `gcs demo` mission of a scenario's kind; a kind with no demo of its own flies under the demo's
    default mission name (the scenario gives world and controller; the name only labels run.json)."""
    from gcs.analysis import mission_kind
    from gcs.demo import MISSIONS, DemoOptions

    kind = mission_kind(world_kind)
    return kind if kind in MISSIONS else DemoOptions.mission


def run_sitl_trials(scenario: Path, args: Any, out: Path, overrides: dict[str, Any], progress: Any = None
                    ) -> list[dict[str, Any]]:
    """--sitl: trial k is a lockstep `gcs demo` (seed S+k) in out/trial_<k>; rows from its metrics.json.

    Only fleet.dropout of the overrides applies (the SITL path has no generic override).
    """
    from fleet.scenario import load_scenario
    from gcs.demo import DemoOptions, run_demo

    mission = _demo_mission(load_scenario(scenario).world.kind)
    log = TrialsLog(out)
    rows: list[dict[str, Any]] = []
    for k in range(args.trials):
        seed = args.seed + k
        row: dict[str, Any] = {"trial": k, "seed": seed, "run_dir": str(out / f"trial_{k}")}
        try:
            opt = DemoOptions(mission=mission, scenario=str(scenario), drones=args.drones, duration_s=args.duration,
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
        except Exception as exc:  # report and go on with the next trial
            row.update(ok=False, error=f"{type(exc).__name__}: {exc}")
        rows.append(row)
        log.append(row)
        if progress is not None:
            progress(row)
    log.finish(rows)
    return rows


# ---- race scenarios (ring world): fleet.trials.RACE and the paper's figures ----------------------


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

    log = TrialsLog(out)
    rows: list[dict[str, Any]] = []
    for k in range(args.trials):
        seed, d = args.seed + k, out / f"trial_{k}"
        try:
            run_demo(DemoOptions(mission="race", scenario=str(path), drones=args.drones, duration_s=args.duration,
                                 out=d, lockstep=True, base_port=args.base_port, fleet=args.fleet, seed=seed,
                                 quiet=True))
            sm = json.loads((d / "sim_metrics.json").read_text(encoding="utf-8"))
            row = sitl_trial(k, seed, d, sm, _call_signs(path, int(sm.get("n_drones") or args.drones or 1)))
        except Exception as exc:  # report and go on with the next trial
            row = {"trial": k, "seed": seed, "source": "sitl", "n_drones": 0, "drones": [],
                   "error": f"{type(exc).__name__}: {exc}"}
        rows.append(row)
        log.append(row)
        if progress is not None:
            progress(row)
    log.finish(rows)
    return rows


def run_race_trials(path: Path, args: Any, out: Path, overrides: dict[str, Any], workers: int,
                    progress: Any = None) -> dict[str, Any]:
    """`gcs trials` for a ring-world scenario: fleet.trials rows, aggregate, figures and summary.md in out.

    Default: `args.trials` batch-runner trials, seed S+k. `args.sweep`: one trial per (eta, zeta, rho)
    of the paper's Fig. 1 grid, all on seed S. `args.sitl`: each trial a lockstep `gcs demo race`;
    with `args.compare` the batch runner also flies those seeds and compare.json holds the agreement.
    Returns the aggregate (fleet.trials.race_aggregate keys, plus figures and compare when made).
    """
    from fleet import trials as ft
    from gcs.analysis import racing

    if args.sitl and (overrides or args.sweep):  # before anything is written: a bad command leaves no directory
        raise ValueError("--sitl races take no --set/--dropout/--sweep (the SITL path has no generic override)")
    out.mkdir(parents=True, exist_ok=True)

    def tick(_done: int, _total: int, row: dict[str, Any]) -> None:
        if progress is not None:
            progress(row)

    if args.sweep:
        ovs = racing.sweep_overrides(overrides)
        rows = ft.run_trials(path, len(ovs), args.seed, workers, ovs, tick, seeds=[args.seed] * len(ovs),
                             keep_samples=False, kind=ft.RACE, out=out)
    elif args.sitl:
        rows = _sitl_race_trials(path, args, out, progress)
    else:
        overrides = trial_overrides(overrides, args.drones, args.duration)
        rows = ft.run_trials(path, args.trials, args.seed, workers, overrides or None, tick, kind=ft.RACE, out=out)
    agg = ft.RACE.aggregate(rows)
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
        # the same drones and mission length as the SITL races (--duration too: it compared 40 s SITL races
        # with full-length batch ones)
        same = trial_overrides({}, args.drones, args.duration) or None
        batch = ft.run_trials(path, args.trials, args.seed, workers, same, None, keep_samples=False, kind=ft.RACE)
        cmp = racing.compare_paths(batch, rows)
        (out / "compare.json").write_text(json.dumps(cmp, indent=2) + "\n", encoding="utf-8")
        agg["compare"] = cmp
        text.append(racing.compare_markdown(cmp))
    (out / "summary.md").write_text("\n".join(text), encoding="utf-8")
    agg["figures"] = figs
    return agg
