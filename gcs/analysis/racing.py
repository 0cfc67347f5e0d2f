"""Racing (paper 001) analysis: `gcs report` for a race run, and the `gcs trials` sweep, figures and tables.

Inputs: the ring world's metrics (sim_metrics.json "world": n_rings, ring_centres_ned_m, drones
[{drone, finished, time_s, rings_passed, ring_times_s, dnf_reason}]) and `fleet.trials` trial dicts
(see its docstring). NED metres, sim seconds; compute times in microseconds.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

# the paper's Fig. 1 grid: eta (velocity weight), zeta (attitude weight), rho (thrust weight)
ETAS: tuple[float, ...] = (0.1, 1.0, 10.0)
ZETAS: tuple[float, ...] = (0.1, 1.0, 10.0)
RHOS: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
COMPUTE_GOAL_US = 500.0
SWEEP_KEYS = ("controller.params.eta", "controller.params.zeta", "controller.params.rho")
SWEEP_SIZE = len(ETAS) * len(ZETAS) * len(RHOS)


KEY_METRICS = ("n_finished", "completion_rate", "finish_time_mean_s")  # report.md's race rows


def _plt():
    from gcs.analysis.common import pyplot

    return pyplot()


def _f(v: Any, fmt: str = "{:.1f}") -> str:
    return "-" if v is None else fmt.format(v)


# ---- one race run (`gcs report`) --------------------------------------------------------------


def race_metrics(world: Mapping[str, Any]) -> dict[str, Any]:
    """Completion and timing fields from the ring world's metrics (empty dict when it has none)."""
    drones = list(world.get("drones") or [])
    if not drones:
        return {}
    times = [d["time_s"] for d in drones if d.get("finished")]
    return {
        "n_rings": world.get("n_rings"),
        "n_finished": len(times),
        "completion_rate": len(times) / len(drones),
        "finish_time_mean_s": float(np.mean(times)) if times else None,
        "finish_times_s": [round(d["time_s"], 3) if d.get("finished") else None for d in drones],
        "rings_passed": [d.get("rings_passed") for d in drones],
        "dnf_reasons": [d.get("dnf_reason") for d in drones],
    }


def analyse(run: Any, out: Path) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """`gcs report` analyser for kind "race": the generic figures, race metrics and a top view with the rings."""
    from gcs.analysis.common import analyse as analyse_generic

    metrics, figs = analyse_generic(run, out)
    world = (run.meta.get("sim_metrics") or {}).get("world") or {}
    metrics.update(race_metrics(world))
    centres = np.asarray(world.get("ring_centres_ned_m") or [], dtype=float).reshape(-1, 3)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 5.5))
    for i in range(run.n_drones):
        ax.plot(run.pos[:, i, 1], run.pos[:, i, 0], lw=0.8, label=f"drone {i}")
    if len(centres):
        ax.plot(centres[:, 1], centres[:, 0], "ko", mfc="none", ms=9, label="rings")
        for k, c in enumerate(centres):
            ax.annotate(str(k + 1), (c[1], c[0]), textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("race course, top view (NED)")
    fig.tight_layout()
    fig.savefig(out / "race_top_view.png", dpi=110)
    plt.close(fig)
    figs.append(("race_top_view.png", "top view of the paths and the ring centres (numbered in race order)"))
    return metrics, figs


def sitl_trial(trial: int, seed: int, run_dir: Path, sim_metrics: Mapping[str, Any],
               names: Sequence[str]) -> dict[str, Any]:
    """A `fleet.trials`-shaped trial dict from one SITL race run (no compute or error samples)."""
    world = sim_metrics.get("world") or {}
    from fleet.trials import collision_counts

    drones = []
    for d in world.get("drones") or []:
        i = int(d["drone"])
        drones.append({"drone": i, "name": names[i] if i < len(names) else f"drone{i}",
                       "finished": bool(d.get("finished")), "time_s": d.get("time_s"),
                       "rings_passed": d.get("rings_passed"),
                       "dnf_reason": None if d.get("finished") else (d.get("dnf_reason") or "mission ended")})
    times = [d["time_s"] for d in drones if d["finished"]]
    n = len(drones)
    return {"trial": trial, "seed": seed, "source": "sitl", "run_dir": str(run_dir), "n_drones": n, "error": None,
            "n_finished": len(times), "completion": len(times) / n if n else 0.0, "all_finished": n > 0 and
            len(times) == n, "finish_time_s": float(np.mean(times)) if times else None,
            "collisions": collision_counts(sim_metrics.get("collision_events") or []),
            "min_distance_m": sim_metrics.get("min_distance_m"), "drones": drones}


def compare_paths(batch: Sequence[Mapping[str, Any]], sitl: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Batch runner vs full SITL on the same seeds: per-drone finish-time differences and a paired t-test."""
    from scipy import stats

    by_seed = {r["seed"]: r for r in batch}
    pairs, agree, total = [], 0, 0
    for s in sitl:
        b = by_seed.get(s["seed"])
        if b is None:
            continue
        for ds, db in zip(s.get("drones", []), b.get("drones", []), strict=False):
            total += 1
            agree += bool(ds["finished"]) == bool(db["finished"])
            if ds["finished"] and db["finished"]:
                pairs.append((s["seed"], ds["drone"], float(db["time_s"]), float(ds["time_s"])))
    out: dict[str, Any] = {"seeds": sorted({s["seed"] for s in sitl if s["seed"] in by_seed}),
                           "drone_runs": total, "completion_agreement": agree / total if total else None,
                           "pairs": [{"seed": p[0], "drone": p[1], "batch_s": round(p[2], 3), "sitl_s": round(p[3], 3)}
                                     for p in pairs]}
    if pairs:
        tb, ts = np.array([p[2] for p in pairs]), np.array([p[3] for p in pairs])
        d = ts - tb
        out.update(mean_diff_s=float(d.mean()), max_abs_diff_s=float(np.abs(d).max()),
                   std_diff_s=float(d.std(ddof=1)) if d.size > 1 else None)
        if d.size > 1 and np.ptp(d) > 0:
            t = stats.ttest_rel(ts, tb)
            out.update(paired_t=float(t.statistic), paired_p=float(t.pvalue))
    return out


def compare_markdown(cmp: Mapping[str, Any]) -> str:
    """compare_paths' result as a short section of summary.md."""
    return ("## SITL vs batch runner on the same seeds\n\n"
            f"completion agreement {_f(cmp['completion_agreement'], '{:.3f}')} ({cmp['drone_runs']} drone runs); "
            f"finish time SITL - batch over {len(cmp['pairs'])} drones that finished in both: mean "
            f"{_f(cmp.get('mean_diff_s'), '{:.3f}')} s, max |diff| {_f(cmp.get('max_abs_diff_s'), '{:.3f}')} s, "
            f"paired t-test p = {_f(cmp.get('paired_p'), '{:.3f}')}\n")


# ---- many trials (`gcs trials`) ---------------------------------------------------------------


def sweep_overrides(base: Mapping[str, Any] | None = None) -> list[dict[str, Any]]:
    """One override mapping per (eta, zeta, rho) of the paper's grid, on top of `base`."""
    return [{**(base or {}), SWEEP_KEYS[0]: e, SWEEP_KEYS[1]: z, SWEEP_KEYS[2]: r}
            for e, z, r in itertools.product(ETAS, ZETAS, RHOS)]


def _sweep_cell(rows: Sequence[Mapping[str, Any]], e: float, z: float, rho: float) -> Mapping[str, Any] | None:
    for r in rows:
        o = r.get("overrides") or {}
        if (o.get(SWEEP_KEYS[0]), o.get(SWEEP_KEYS[1]), o.get(SWEEP_KEYS[2])) == (e, z, rho):
            return r
    return None


def sweep_figure(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """Fig. 1: completion time over (eta, zeta), one panel per rho; grey = did not finish."""
    import matplotlib

    plt = _plt()
    fig, axes = plt.subplots(1, len(RHOS), figsize=(13, 3.0), sharey=True)
    im = None
    for ax, rho in zip(axes, RHOS, strict=True):
        grid = np.full((len(ETAS), len(ZETAS)), np.nan)
        for (i, e), (j, z) in itertools.product(enumerate(ETAS), enumerate(ZETAS)):
            r = _sweep_cell(rows, e, z, rho)
            if r is not None and r.get("all_finished"):
                grid[i, j] = r["finish_time_s"]
        cmap = matplotlib.colormaps["viridis"].with_extremes(bad="lightgrey")
        im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", cmap=cmap, vmin=40, vmax=120)
        for i, j in itertools.product(range(len(ETAS)), range(len(ZETAS))):
            ax.text(j, i, "DNF" if np.isnan(grid[i, j]) else f"{grid[i, j]:.0f}", ha="center", va="center",
                    color="k" if np.isnan(grid[i, j]) or grid[i, j] >= 90 else "w", fontsize=8)
        ax.set_xticks(range(len(ZETAS)), [f"{z:g}" for z in ZETAS])
        ax.set_yticks(range(len(ETAS)), [f"{e:g}" for e in ETAS])
        ax.set_xlabel("zeta (attitude weight)")
        ax.set_title(f"rho = {rho:g}")
    axes[0].set_ylabel("eta (velocity weight)")
    fig.colorbar(im, ax=axes, label="completion time (s)", shrink=0.9)
    fig.suptitle("Fig. 1: completion time per (eta, zeta, rho) (DNF = did not finish)", fontsize=10)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def sweep_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """The sweep as a table: completion time or DNF with the reason."""
    ok = sum(1 for r in rows if r.get("all_finished"))
    lines = [f"{ok}/{len(rows)} configurations finish. Completion time (s), DNF = did not finish:", "",
             "| eta | zeta | " + " | ".join(f"rho={r:g}" for r in RHOS) + " |", "|---|---|" + "---|" * len(RHOS)]
    for e, z in itertools.product(ETAS, ZETAS):
        cells = []
        for rho in RHOS:
            r = _sweep_cell(rows, e, z, rho)
            if r is None:
                cells.append("not run")
            elif r.get("all_finished"):
                cells.append(_f(r.get("finish_time_s")))
            else:
                d = (r.get("drones") or [{}])[0]
                cells.append(f"DNF ({d.get('dnf_reason') or r.get('error')})")
        lines.append(f"| {e:g} | {z:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def trial_figures(rows: Sequence[Mapping[str, Any]], samples: Mapping[str, np.ndarray], out: Path) -> list[str]:
    """The paper's four histograms: completion time, compute per step, tracking error, observer error."""
    plt = _plt()
    times = np.asarray([d["time_s"] for r in rows for d in r.get("drones", []) if d.get("finished")], dtype=float)
    panels = [("completion time (s)", times, "fig_completion_time.png"),
              ("controller compute per step (us)", samples.get("compute_us"), "fig_compute_time.png"),
              ("tracking error: distance from the reference line (m)", samples.get("track_err_m"),
               "fig_tracking_error.png"),
              ("observer position estimation error (m)", samples.get("obs_err_m"), "fig_observer_error.png")]
    files = []
    for label, x, fname in panels:
        x = np.asarray(x if x is not None else [], dtype=float)
        x = x[np.isfinite(x)]
        if x.size == 0:
            continue
        fig, ax = plt.subplots(figsize=(5, 3))
        if fname == "fig_compute_time.png":
            edges = np.logspace(1.0, np.log10(max(x.max(), 2 * COMPUTE_GOAL_US)), 60)
            ax.hist(x, bins=edges, color="C0", alpha=0.7, label="wall (perf_counter)")
            cpu = np.asarray(samples.get("compute_cpu_us", []), dtype=float)
            if cpu.size:
                ax.hist(cpu, bins=edges, color="C1", alpha=0.7, label="thread CPU")
            ax.axvline(COMPUTE_GOAL_US, color="k", ls="--", lw=0.8, label="0.5 ms goal")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.legend(fontsize=7)
        else:
            ax.hist(x, bins=20 if x.size < 500 else 60, color="C0")
        ax.set_xlabel(label)
        ax.set_ylabel("count")
        ax.set_title(f"{len(rows)} trials (n = {x.size})", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=80)
        plt.close(fig)
        files.append(fname)
    return files


def summary_markdown(rows: Sequence[Mapping[str, Any]], agg: Mapping[str, Any], title: str) -> str:
    """Completion table per call sign and the aggregate figures, as in BENCHMARKS.md."""
    seeds = [r["seed"] for r in rows]
    ft, col = agg["finish_time_s"], agg["collisions"]
    lines = [f"## {title}: {agg['trials']} randomised trials (seeds {min(seeds)}..{max(seeds)})", "",
             "| config | runs | completions | completion rate | mean finish (s) |", "|---|---|---|---|---|"]
    for cs, b in agg["by_name"].items():
        lines.append(f"| {cs} | {b['runs']} | {b['completions']} | {100 * b['completion_rate']:.1f} % | "
                     f"{_f(b['mean_time_s'])} |")
    rate = agg["completion_rate"]
    lines += ["", f"- all drones: completion rate {_f(None if rate is None else 100 * rate)} % "
              f"({agg['completions']}/{agg['drone_runs']}); trials with every drone finished "
              f"{_f(None if agg['all_finished_rate'] is None else 100 * agg['all_finished_rate'])} %",
              f"- finish time: mean {_f(ft['mean'])} s, median {_f(ft['median'])} s, p5..p95 "
              f"{_f(ft['p5'])}..{_f(ft['p95'])} s, min..max {_f(ft['min'])}..{_f(ft['max'])} s",
              f"- collisions: drone-drone {col['drone_drone']} (trials with one: {col['trials_with_drone_collision']}),"
              f" ring frame {col['world']}, ground {col['ground']}; DNF reasons {agg['dnf_reasons'] or '-'}"]
    cu, cc = agg.get("compute_us") or {}, agg.get("compute_cpu_us") or {}
    if cu.get("n"):
        lines.append(f"- controller compute per step: wall p50 {_f(cu.get('p50'), '{:.0f}')} us, p99 "
                     f"{_f(cu.get('p99'), '{:.0f}')} us, max {_f(cu.get('max'), '{:.0f}')} us (n = {cu['n']}); "
                     f"thread CPU p50 {_f(cc.get('p50'), '{:.0f}')} us, p99 {_f(cc.get('p99'), '{:.0f}')} us "
                     f"(goal p99 < {COMPUTE_GOAL_US:.0f} us)")
    oe, te = agg.get("obs_err_m") or {}, agg.get("track_err_m") or {}
    if oe.get("n"):
        lines.append(f"- observer position error: mean {_f(oe.get('mean'), '{:.3f}')} m, p95 "
                     f"{_f(oe.get('p95'), '{:.3f}')} m; distance from the reference line: mean "
                     f"{_f(te.get('mean'), '{:.3f}')} m, p95 {_f(te.get('p95'), '{:.3f}')} m")
    md = agg.get("min_distance_m")
    if md:
        lines.append(f"- closest approach of two drones: min {md['min']:.2f} m, median of trials {md['median']:.2f} m")
    return "\n".join(lines) + "\n"

