"""The trials layer: seeded runs of a scenario over the in-process batch runner, in parallel, for every mission.

One runner, one trials.jsonl writer, one summary-statistics helper; what a mission measures is plugged in::

    run_trials(scenario_path, trials=N, seed=S, workers=W, overrides=None, progress=None, seeds=None,
               keep_samples=True, kind=RACE, out=None) -> list[dict]    # one row per trial, in trial order
    TrialsLog(out_dir)      # out_dir/trials.jsonl: rows appended as trials finish, rewritten in trial order
    describe(values, fields) -> dict   # n, mean, std, min, max, median, pXX of the finite values
    TrialKind(name, run, aggregate)    # a mission's trial function and its aggregate over rows

- Trial k flies seed ``S + k`` (or ``seeds[k]``): the seed moves the spawn, the sensor noise, the wind,
  the radio and the world's randomness (e.g. ring heights), exactly as a ``fleet.batch`` run with that seed.
- ``overrides``: one mapping for every trial or a list of ``trials`` mappings (one per trial, e.g.
  a weight sweep); keys as ``fleet.batch.apply_overrides`` (``controller.params.eta``,
  ``world.time_limit_s``, ``fleet.duration_s``, ``fleet.n_drones``, ``physics_hz``, ...).
- ``workers``: W > 1 runs W processes of a ``spawn`` multiprocessing pool (no fork: the parent may run
  threads, e.g. a progress display); W = 1 runs in-process. Rows do not depend on W.
- ``progress(done, total, row)`` is called in the parent after each finished trial.
- ``out``: the directory of ``trials.jsonl`` (``TrialsLog``), or None for no file.
- ``kind.run(scenario_path, trial, seed, overrides, keep_samples) -> row`` runs in the worker (a
  module-level function: spawned workers import it by name); ``kind.aggregate(rows) -> dict``. ``RACE``
  (below: race metrics, early stop) is this module's; ``gcs.trials.ANALYSED`` (every other mission: the
  run through `gcs report`'s analyser of the scenario's kind) is the ground station's.

The race trial (``RACE``, ``race_trial``): the batch runner's take-off, OFFBOARD and mission
(``BatchRunner`` phases, as in ``run_batch``); the world's ``on_mission_start`` hook starts the race
clock; the mission stops early once every drone has finished, is out of the race (DNF) or has
crashed, else after ``fleet.duration_s``.

A race row (JSON-ready; ``samples`` holds lists):
    trial, seed, scenario, n_drones, overrides, error (None or the BatchError text),
    mission_start_t_s, sim_time_s, wall_time_s, real_time_factor,
    n_finished, completion (finished / n_drones), all_finished (bool), finish_time_s (mean over
    finished drones or None),
    collisions {drone, world, ground, total} (events; "drone" = drone-drone pairs),
    collision_events [...], min_distance_m (closest approach of two flying drones, None if n = 1),
    compute_us, compute_cpu_us, obs_err_m, track_err_m, ref_err_m: stats {n, mean, p50, p95, p99, max}
    pooled over drones,
    drones: per drone {drone, name, finished, time_s, rings_passed, dnf_reason, max_pass_offset_m,
    compute_us, obs_err_m, track_err_m, ref_err_m},
    samples (only with keep_samples): {compute_us, compute_cpu_us, obs_err_m, track_err_m, ref_err_m} lists.

Definitions: compute_us = wall time of each ``lqr_race`` ``update()`` since mission start
(``compute_times_ns``; on a loaded machine it includes preemption), compute_cpu_us = its thread
CPU time (``cpu_times_ns``); obs_err_m = |p_hat - p_true| (observer position estimate against the
true position interpolated at the estimate's telemetry time); track_err_m = distance of the true
position from the reference line (the axis of the drone's next ring) while racing; ref_err_m =
|p_true - p_ref| (p_ref includes the carrot look-ahead). Samples every 0.1 s of sim time.
DNF reason: the drone's first crash (collision event detail) if it crashed, else the world's
reason ("missed ring k", "hit ring frame", "time limit"), else "mission ended".

``race_aggregate``: trials, errors, drone_runs, completions, completion_rate (finished drone-runs /
drone-runs), all_finished_rate (trials where every drone finished), finish_time_s {n, mean,
median, p5, p95, min, max}, collisions {drone_drone, trials_with_drone_collision, world,
ground}, min_distance_m {min, p5, median}, compute_us / obs_err_m / track_err_m (pooled samples
when present, else the per-trial stats' worst p99), dnf_reasons {reason: count}, by_name
{call sign: {runs, completions, completion_rate, mean_time_s}}.

CLI: ``python -m fleet.trials SCENARIO --trials N --seed S --workers W --out DIR [--set K=V]`` (race
trials) writes DIR/trials.jsonl (one trial per line, no samples), DIR/samples.npz and DIR/aggregate.json.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SAMPLE_KEYS = ("compute_us", "compute_cpu_us", "obs_err_m", "track_err_m", "ref_err_m")
SAMPLE_FIELDS = ("n", "mean", "p50", "p95", "p99", "max")  # per-step samples (compute time, errors)
FINISH_FIELDS = ("n", "mean", "median", "p5", "p95", "min", "max")  # finish times over drone-runs
Progress = Callable[[int, int, dict[str, Any]], None]
Row = dict[str, Any]


# ---- the mechanism: statistics, the plug-in, the trials.jsonl writer, the pool runner -------------


def describe(x: Sequence[float | None] | np.ndarray, fields: Sequence[str]) -> dict[str, float | int | None]:
    """The statistics `fields` of the finite values of x, in that order: n, mean, std, min, max, median,
    pXX (percentile XX, linear interpolation); every field but n is None when there is no finite value."""
    a = np.asarray(x if isinstance(x, np.ndarray) else [np.nan if v is None else v for v in x], dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {f: 0 if f == "n" else None for f in fields}
    qs = [f for f in fields if f == "median" or f.startswith("p")]
    pct = dict(zip(qs, np.percentile(a, [50.0 if f == "median" else float(f[1:]) for f in qs]), strict=True)) \
        if qs else {}
    plain = {"n": lambda: int(a.size), "mean": lambda: float(a.mean()), "std": lambda: float(a.std()),
             "min": lambda: float(a.min()), "max": lambda: float(a.max())}
    return {f: float(pct[f]) if f in pct else plain[f]() for f in fields}


def stats(x: Sequence[float] | np.ndarray) -> dict[str, float | int | None]:
    """{n, mean, p50, p95, p99, max} of the finite values (None entries when empty)."""
    return describe(x, SAMPLE_FIELDS)


@dataclass(frozen=True)
class TrialKind:
    """What a mission plugs into the trials layer.

    run(scenario_path, trial, seed, overrides, keep_samples) -> row: one trial, in a worker (a module-level
    function, so that spawned workers import it); the row holds at least "trial" and "seed".
    aggregate(rows) -> dict: the summary over the rows (aggregate.json).
    """

    name: str
    run: Callable[[str, int, int, Mapping[str, Any] | None, bool], Row]
    aggregate: Callable[[Sequence[Mapping[str, Any]]], dict[str, Any]]


class TrialsLog:
    """out_dir/trials.jsonl: one JSON row per trial, appended as trials finish (what finished survives an
    interrupted run), rewritten in trial order by `finish`. Rows go without "samples" (samples.npz holds
    them) and "traceback" (a failed trial's stack, for the console only)."""

    SKIP = ("samples", "traceback")

    def __init__(self, out_dir: str | Path) -> None:
        self.path = Path(out_dir) / "trials.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text("", encoding="utf-8")

    def _line(self, row: Mapping[str, Any]) -> str:
        from fleet.batch import json_default

        return json.dumps({k: v for k, v in row.items() if k not in self.SKIP}, default=json_default) + "\n"

    def append(self, row: Mapping[str, Any]) -> None:
        with self.path.open("a", encoding="utf-8") as fh:
            fh.write(self._line(row))

    def finish(self, rows: Sequence[Mapping[str, Any]]) -> None:
        self.path.write_text("".join(self._line(r) for r in sorted(rows, key=lambda r: r["trial"])), encoding="utf-8")


def _run_task(task: tuple[Callable[..., Row], str, int, int, Mapping[str, Any] | None, bool]) -> Row:
    fn, *args = task
    return fn(*args)


def run_trials(scenario_path: str | Path, trials: int = 10, seed: int = 0, workers: int = 1,
               overrides: Mapping[str, Any] | Sequence[Mapping[str, Any]] | None = None,
               progress: Progress | None = None, seeds: Sequence[int] | None = None,
               keep_samples: bool = True, kind: TrialKind | None = None,
               out: str | Path | None = None) -> list[Row]:
    """Run `trials` trials of `kind` (default RACE; seed + k, or seeds[k]) on `workers` spawn processes,
    appending each row to out/trials.jsonl as it finishes; rows in trial order."""
    kind = RACE if kind is None else kind
    path = str(scenario_path)
    if isinstance(overrides, Mapping) or overrides is None:
        ov_list: list[Mapping[str, Any] | None] = [overrides] * trials
    else:
        ov_list = list(overrides)
        if len(ov_list) != trials:
            raise ValueError(f"overrides: {len(ov_list)} mappings for {trials} trials")
    sd = [seed + k for k in range(trials)] if seeds is None else [int(s) for s in seeds]
    if len(sd) != trials:
        raise ValueError(f"seeds: {len(sd)} seeds for {trials} trials")
    from fleet.batch import _as_scenario

    _as_scenario(path)  # fail fast on a bad scenario, in the parent
    tasks = [(kind.run, path, k, sd[k], ov_list[k], keep_samples) for k in range(trials)]
    log = TrialsLog(out) if out is not None else None
    rows: list[Row] = []

    def keep(row: Row) -> None:
        rows.append(row)
        if log is not None:
            log.append(row)
        if progress is not None:
            progress(len(rows), trials, row)

    if workers <= 1:
        for t in tasks:
            keep(_run_task(t))
    else:
        with mp.get_context("spawn").Pool(processes=min(workers, trials)) as pool:
            for r in pool.imap_unordered(_run_task, tasks):
                keep(r)
    rows.sort(key=lambda r: r["trial"])
    if log is not None:
        log.finish(rows)
    return rows


def collision_counts(events: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """{drone, world, ground, total} event counts of a simulator's collision_events ("drone" = drone-drone)."""
    kinds = [e.get("kind") for e in events]
    return {"drone": kinds.count("drone"), "world": kinds.count("world"), "ground": kinds.count("ground"),
            "total": len(events)}


def pooled_samples(results: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """SAMPLE_KEYS -> every trial's per-step samples concatenated (empty arrays without samples)."""
    return {k: np.asarray([v for r in results for v in r.get("samples", {}).get(k, [])], dtype=float)
            for k in SAMPLE_KEYS}


# ---- the race trial (runs in a worker) --------------------------------------------------------------


def _errors(res: Any, t0: float) -> dict[int, dict[str, np.ndarray]]:
    """Per drone: observer, cross-track and reference errors from the recorded series."""
    out: dict[int, dict[str, np.ndarray]] = {}
    times, pos = res.times, res.pos
    cm, tr = res.ctrl_metrics, res.world_truth
    have_est = all(k in cm for k in ("est_t_s", "p_hat_n", "p_ref_n"))
    racing = np.ones(pos.shape[:2], dtype=bool)
    if "finished" in tr and "dnf" in tr:
        racing = ~(tr["finished"].astype(bool) | tr["dnf"].astype(bool))
    for e in res.sim_metrics.get("collision_events", []):  # a crashed drone is out from its crash on
        for j in (e["drone"], e["other"]):
            if 0 <= j < res.n_drones:
                racing[times >= e["t_s"], j] = False
    for i in range(res.n_drones):
        d: dict[str, np.ndarray] = {"obs_err_m": np.array([]), "track_err_m": np.array([]),
                                    "ref_err_m": np.array([])}
        if have_est:
            te = cm["est_t_s"][:, i]
            ok = np.isfinite(te) & (te >= t0) & racing[:, i]
            te = te[ok]
            p_true = np.stack([np.interp(te, times, pos[:, i, a]) for a in range(3)], axis=1)
            p_hat = np.stack([cm[f"p_hat_{ax}"][ok, i] for ax in "ned"], axis=1)
            p_ref = np.stack([cm[f"p_ref_{ax}"][ok, i] for ax in "ned"], axis=1)
            d["obs_err_m"] = np.linalg.norm(p_hat - p_true, axis=1)
            d["ref_err_m"] = np.linalg.norm(p_true - p_ref, axis=1)
        if "next_ring" in tr and "ring_centres_ned_m" in tr:
            ok = racing[:, i] & (times >= t0)
            k = tr["next_ring"][ok, i].astype(int)
            c = tr["ring_centres_ned_m"][ok][np.arange(k.size), k]
            n = tr["ring_normals_ned"][ok][np.arange(k.size), k]
            dp = pos[ok, i] - c
            s = np.einsum("ij,ij->i", dp, n)
            d["track_err_m"] = np.linalg.norm(dp - s[:, None] * n, axis=1)
        out[i] = d
    return out


def race_trial(scenario_path: str, trial: int, seed: int, overrides: Mapping[str, Any] | None = None,
               keep_samples: bool = True, record_every_s: float = 0.1) -> dict[str, Any]:
    """One race trial: take-off, OFFBOARD, the race (early stop when every drone is done); the race row."""
    from fleet.batch import BatchError, BatchRunner, _as_scenario, apply_overrides

    w0 = time.perf_counter()
    sc, runner = apply_overrides(_as_scenario(scenario_path), overrides)
    n = sc.fleet.n_drones
    base: dict[str, Any] = {"trial": trial, "seed": seed, "scenario": sc.name, "n_drones": n,
                            "overrides": dict(overrides or {}), "error": None}
    alt = float(sc.world.params.get("takeoff_alt_m", 10.0))
    try:
        br = BatchRunner(sc, n, seed, runner, alt, record_every_s)
        br.takeoff()
        br.start_mission()
    except BatchError as exc:
        base.update(error=str(exc), n_finished=0, completion=0.0, all_finished=False, drones=[])
        return base
    world, ph = br.sim.world, br.sim.physics

    def done() -> bool:
        fin = getattr(world, "finished", None)
        dnf = getattr(world, "dnf", None)
        if fin is None or dnf is None:
            return False
        return bool(np.all(fin | dnf | ph.crashed))

    t0 = br.start_recording()
    br.advance_to(t0 + sc.fleet.duration_s, done)
    res = br.result(sc.fleet.duration_s, t0, time.perf_counter() - w0)
    sm = res.sim_metrics
    events = sm.get("collision_events", [])
    wm = sm.get("world", {}) or {}
    wd = {d["drone"]: d for d in wm.get("drones", [])}
    errs = _errors(res, t0)
    pooled: dict[str, list[np.ndarray]] = {k: [] for k in SAMPLE_KEYS}
    drones = []
    for i, c in enumerate(br.controllers):
        w = wd.get(i, {})
        crash = next((e for e in events if e["drone"] == i or (e["kind"] == "drone" and e["other"] == i)), None)
        finished = bool(w.get("finished", False))
        if finished:
            reason = None
        elif crash is not None:
            reason = crash["detail"] or crash["kind"]
            if crash["kind"] == "drone":
                reason = f"collision with drone {crash['other'] if crash['drone'] == i else crash['drone']}"
        else:
            reason = w.get("dnf_reason") or "mission ended"
        ct, cc = getattr(c, "compute_times_ns", None), getattr(c, "cpu_times_ns", None)
        cus = ct() / 1e3 if ct is not None else np.array([])
        e = errs[i]
        per = {"compute_us": cus, "compute_cpu_us": cc() / 1e3 if cc is not None else np.array([]), **e}
        for k in SAMPLE_KEYS:
            pooled[k].append(np.asarray(per[k], dtype=float))
        drones.append({
            "drone": i, "name": str(getattr(c, "p", {}).get("name", "")) or f"drone{i}", "finished": finished,
            "time_s": w.get("time_s"), "rings_passed": w.get("rings_passed"), "dnf_reason": reason,
            "max_pass_offset_m": w.get("max_pass_offset_m"), **{k: stats(per[k]) for k in SAMPLE_KEYS},
        })
    cat = {k: np.concatenate(v) if v else np.array([]) for k, v in pooled.items()}
    times = [d["time_s"] for d in drones if d["finished"]]
    sim_t = float(res.extra.get("sim_time_s", br.sim.t_s))
    base.update(
        mission_start_t_s=round(t0, 3), sim_time_s=round(sim_t, 3), wall_time_s=round(res.wall_time_s, 2),
        real_time_factor=round(res.real_time_factor, 3),
        n_finished=len(times), completion=len(times) / n, all_finished=len(times) == n,
        finish_time_s=float(np.mean(times)) if times else None,
        collisions=collision_counts(events),
        collision_events=events, min_distance_m=sm.get("min_distance_m"),
        **{k: stats(cat[k]) for k in SAMPLE_KEYS}, drones=drones,
    )
    if keep_samples:
        base["samples"] = {k: np.round(v, 4).tolist() for k, v in cat.items()}
    return base


def race_aggregate(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Summary over race trial rows (see the module docstring for the keys)."""
    runs = sum(int(r.get("n_drones", 0)) for r in results)
    drones = [d for r in results for d in r.get("drones", [])]
    comp = sum(1 for d in drones if d.get("finished"))
    reasons: dict[str, int] = {}
    by_name: dict[str, dict[str, Any]] = {}
    for d in drones:
        b = by_name.setdefault(d.get("name") or f"drone{d.get('drone')}", {"runs": 0, "completions": 0, "_t": []})
        b["runs"] += 1
        if d.get("finished"):
            b["completions"] += 1
            b["_t"].append(d.get("time_s"))
        else:
            key = str(d.get("dnf_reason"))
            reasons[key] = reasons.get(key, 0) + 1
    for b in by_name.values():
        t = b.pop("_t")
        b["completion_rate"] = b["completions"] / b["runs"] if b["runs"] else None
        b["mean_time_s"] = float(np.mean(t)) if t else None
    col = [r.get("collisions", {}) for r in results]
    mind = [md for r in results if (md := r.get("min_distance_m")) is not None]
    out: dict[str, Any] = {
        "trials": len(results),
        "errors": sum(1 for r in results if r.get("error")),
        "drone_runs": runs,
        "completions": comp,
        "completion_rate": comp / runs if runs else None,
        "all_finished_rate": (sum(1 for r in results if r.get("all_finished")) / len(results)) if results else None,
        "finish_time_s": describe([d.get("time_s") for d in drones if d.get("finished")], FINISH_FIELDS),
        "collisions": {"drone_drone": sum(c.get("drone", 0) for c in col),
                       "trials_with_drone_collision": sum(1 for c in col if c.get("drone", 0) > 0),
                       "world": sum(c.get("world", 0) for c in col), "ground": sum(c.get("ground", 0) for c in col)},
        "min_distance_m": {"min": float(min(mind)), "p5": float(np.percentile(mind, 5)),
                           "median": float(np.median(mind))} if mind else None,
        "dnf_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
        "by_name": by_name,
    }
    for k in SAMPLE_KEYS:
        pooled = [v for r in results for v in r.get("samples", {}).get(k, [])]
        if pooled:
            out[k] = stats(pooled)
        else:
            p99 = [r[k]["p99"] for r in results if isinstance(r.get(k), Mapping) and r[k].get("p99") is not None]
            out[k] = {"worst_trial_p99": max(p99) if p99 else None, "pooled": False}
    return out


RACE = TrialKind("race", race_trial, race_aggregate)


# ---- CLI -----------------------------------------------------------------------------------


def write_results(out_dir: str | Path, results: Sequence[Mapping[str, Any]], agg: Mapping[str, Any]) -> Path:
    """DIR/samples.npz (the race rows' pooled samples) and DIR/aggregate.json; trials.jsonl is TrialsLog's."""
    from fleet.batch import json_default

    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(d / "samples.npz", **pooled_samples(results))  # type: ignore[arg-type]  # stub's allow_pickle
    (d / "aggregate.json").write_text(json.dumps(agg, indent=2, default=json_default) + "\n", encoding="utf-8")
    return d


def main(argv: list[str] | None = None) -> int:
    from fleet.batch import parse_overrides

    p = argparse.ArgumentParser(prog="python -m fleet.trials", description="randomised trials of a scenario")
    p.add_argument("scenario")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="trial k flies seed + k")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", default=None, help="directory for trials.jsonl, samples.npz, aggregate.json")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override (fleet.batch --set)")
    args = p.parse_args(argv)
    try:
        overrides = parse_overrides(args.set)
    except ValueError as exc:
        p.error(str(exc))

    def prog(done: int, total: int, r: Mapping[str, Any]) -> None:
        ft = r.get("finish_time_s")
        print(f"[{done}/{total}] trial {r['trial']} seed {r['seed']}: {r.get('n_finished', 0)}/{r['n_drones']} finished"
              f"{'' if ft is None else f', {ft:.1f} s'}, collisions {r.get('collisions', {}).get('drone', 0)}"
              f"{'' if not r.get('error') else ', error ' + r['error']}", file=sys.stderr, flush=True)

    try:
        res = run_trials(args.scenario, args.trials, args.seed, args.workers, overrides or None, prog,
                         out=args.out)
    except (ValueError, KeyError, OSError) as exc:
        print(f"fleet.trials: error: {exc}", file=sys.stderr)
        return 2
    from fleet.batch import json_default

    agg = race_aggregate(res)
    if args.out:
        write_results(args.out, res, agg)
    print(json.dumps(agg, indent=2, default=json_default))
    return 0


if __name__ == "__main__":
    sys.exit(main())
