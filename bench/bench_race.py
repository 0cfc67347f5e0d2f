"""Paper 001 racing experiments over fleet.trials: the Fig. 1 weight sweep, the single-drone trials
and the 3-drone race; figures (matplotlib Agg) and numbers into bench/results/racing/.

    python bench/bench_race.py sweep  --workers 2            # 45 configs, 1 trial each, seed 0
    python bench/bench_race.py single --trials 100 --workers 2 [--deadline-min M]
    python bench/bench_race.py race3  --trials 100 --workers 2 [--deadline-min M]
    python bench/bench_race.py plot                           # figures from the saved results
    python bench/bench_race.py summary                        # SUMMARY.md tables

With --deadline-min the trials run in chunks of 2 x workers until the wall-clock budget is spent
(the count actually run is what is reported).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleet.trials import aggregate, run_trials, write_results  # noqa: E402

OUT = ROOT / "bench" / "results" / "racing"
ETAS = ZETAS = (0.1, 1.0, 10.0)
RHOS = (1.0, 2.0, 3.0, 4.0, 5.0)


def _prog(done: int, total: int, r: dict[str, Any]) -> None:
    ft = r.get("finish_time_s")
    print(f"[{done}/{total}] trial {r['trial']} seed {r['seed']} {r.get('overrides') or ''}: "
          f"{r.get('n_finished', 0)}/{r['n_drones']} finished{'' if ft is None else f' {ft:.1f} s'} "
          f"dnf={[d['dnf_reason'] for d in r.get('drones', []) if not d['finished']]} "
          f"wall {r.get('wall_time_s')} s", flush=True)


def chunked(scenario: str, trials: int, seed: int, workers: int, deadline_min: float | None,
            overrides: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """run_trials in chunks until `trials` are done or the wall-clock deadline has passed."""
    t_end = time.time() + 60.0 * deadline_min if deadline_min else float("inf")
    out: list[dict[str, Any]] = []
    chunk = max(1, 2 * workers)
    while len(out) < trials and time.time() < t_end:
        k = min(chunk, trials - len(out))
        res = run_trials(scenario, k, seed, workers, overrides, _prog, seeds=[seed + len(out) + j for j in range(k)])
        for j, r in enumerate(res):
            r["trial"] = len(out) + j
        out.extend(res)
    return out


def cmd_sweep(a: argparse.Namespace) -> None:
    combos = list(itertools.product(ETAS, ZETAS, RHOS))
    ovs = [{"controller.params.eta": e, "controller.params.zeta": z, "controller.params.rho": r,
            "world.time_limit_s": a.time_limit, "fleet.duration_s": a.time_limit + 5.0} for e, z, r in combos]
    res = run_trials("scenarios/race_single.toml", len(combos), a.seed, a.workers, ovs, _prog,
                     seeds=[a.seed] * len(combos), keep_samples=False)
    write_results(OUT / "runs" / "sweep", res, aggregate(res))


def cmd_single(a: argparse.Namespace) -> None:
    res = chunked("scenarios/race_single.toml", a.trials, a.seed, a.workers, a.deadline_min)
    write_results(OUT / "runs" / "single", res, aggregate(res))


def cmd_race3(a: argparse.Namespace) -> None:
    res = chunked("scenarios/race3.toml", a.trials, a.seed, a.workers, a.deadline_min)
    write_results(OUT / "runs" / "race3", res, aggregate(res))


def _load(name: str) -> tuple[list[dict[str, Any]], dict[str, Any], Any]:
    d = OUT / "runs" / name
    rows = [json.loads(x) for x in (d / "trials.jsonl").read_text().splitlines() if x.strip()]
    return rows, json.loads((d / "aggregate.json").read_text()), np.load(d / "samples.npz")


def cmd_plot(a: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if (OUT / "runs" / "sweep" / "trials.jsonl").exists():
        rows, _, _ = _load("sweep")
        fig, axes = plt.subplots(1, len(RHOS), figsize=(13, 3.0), sharey=True)
        for ax, rho in zip(axes, RHOS, strict=True):
            grid = np.full((len(ETAS), len(ZETAS)), np.nan)
            for r in rows:
                o = r["overrides"]
                if o["controller.params.rho"] == rho and r.get("finish_time_s") is not None:
                    grid[ETAS.index(o["controller.params.eta"]), ZETAS.index(o["controller.params.zeta"])] = \
                        r["finish_time_s"]
            cmap = matplotlib.colormaps["viridis"].copy()
            cmap.set_bad("lightgrey")
            im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", cmap=cmap, vmin=40, vmax=120)
            for i, j in itertools.product(range(3), range(3)):
                ax.text(j, i, "DNF" if np.isnan(grid[i, j]) else f"{grid[i, j]:.0f}", ha="center", va="center",
                        color="k" if np.isnan(grid[i, j]) or grid[i, j] >= 90 else "w", fontsize=8)
            ax.set_xticks(range(3), [str(z) for z in ZETAS])
            ax.set_yticks(range(3), [str(e) for e in ETAS])
            ax.set_xlabel("zeta (attitude weight)")
            ax.set_title(f"rho = {rho:g}")
        axes[0].set_ylabel("eta (velocity weight)")
        fig.colorbar(im, ax=axes, label="completion time (s)", shrink=0.9)
        fig.suptitle("Fig. 1: completion time per (eta, zeta, rho), seed 0 (DNF = did not finish)", fontsize=10)
        fig.savefig(OUT / "fig1_sweep_grid.png", dpi=80)
        plt.close(fig)
    if (OUT / "runs" / "single" / "trials.jsonl").exists():
        rows, agg, smp = _load("single")
        times = [d["time_s"] for r in rows for d in r["drones"] if d["finished"]]
        panels = [("completion time (s)", np.asarray(times), "fig_single_completion_time.png", 20),
                  ("controller compute per step (us)", smp["compute_us"], "fig_single_compute_time.png", 60),
                  ("tracking error: distance from reference line (m)", smp["track_err_m"],
                   "fig_single_tracking_error.png", 60),
                  ("observer position estimation error (m)", smp["obs_err_m"], "fig_single_observer_error.png", 60)]
        for label, x, fname, bins in panels:
            x = np.asarray(x, dtype=float)
            fig, ax = plt.subplots(figsize=(5, 3))
            if "compute" in label and x.size:
                cpu = np.asarray(smp["compute_cpu_us"] if "compute_cpu_us" in smp else [], dtype=float)
                edges = np.logspace(1.5, np.log10(max(x.max(), 1e3)), bins)
                ax.hist(x, bins=edges, color="C0", alpha=0.7, label="wall (perf_counter)")
                if cpu.size:
                    ax.hist(cpu, bins=edges, color="C1", alpha=0.7, label="thread CPU")
                ax.axvline(500.0, color="k", ls="--", lw=0.8, label="0.5 ms goal")
                ax.set_xscale("log")
                ax.set_yscale("log")
                ax.legend(fontsize=7)
            else:
                ax.hist(x, bins=bins, color="C0")
            ax.set_xlabel(label)
            ax.set_ylabel("count")
            ax.set_title(f"{len(rows)} single-drone trials (n = {x.size})", fontsize=9)
            fig.tight_layout()
            fig.savefig(OUT / fname, dpi=80)
            plt.close(fig)


def _f(v: Any, fmt: str = "{:.1f}") -> str:
    return "-" if v is None else fmt.format(v)


def cmd_summary(a: argparse.Namespace) -> None:
    """Markdown tables of the saved results -> bench/results/racing/SUMMARY.md (and stdout)."""
    lines = ["# Racing (paper 001) - measured 2026-12-14, 2-core shared machine (loaded), batch runner", ""]
    if (OUT / "runs" / "sweep" / "trials.jsonl").exists():
        rows, _, _ = _load("sweep")
        ok = [r for r in rows if r.get("all_finished")]
        lines += [f"## Fig. 1 sweep (eta, zeta in {{0.1, 1, 10}} x rho in {{1..5}}, seed {rows[0]['seed']}, "
                  f"1 trial each, time limit {rows[0]['overrides']['world.time_limit_s']:g} s)", "",
                  f"{len(ok)}/{len(rows)} configurations finish. Completion time (s), DNF = did not finish:", "",
                  "| eta | zeta | " + " | ".join(f"rho={r:g}" for r in RHOS) + " |",
                  "|---|---|" + "---|" * len(RHOS)]
        for e, z in itertools.product(ETAS, ZETAS):
            cells = []
            for rho in RHOS:
                r = next(r for r in rows if (r["overrides"]["controller.params.eta"], r["overrides"]
                                             ["controller.params.zeta"], r["overrides"]["controller.params.rho"])
                         == (e, z, rho))
                d = r["drones"][0] if r.get("drones") else {}
                cells.append(_f(r.get("finish_time_s")) if r.get("all_finished") else f"DNF ({d.get('dnf_reason')})")
            lines.append(f"| {e:g} | {z:g} | " + " | ".join(cells) + " |")
        lines.append("")
    for name, title in (("single", "Single drone, tuned weights (Qwak)"), ("race3", "3-drone race (Qwak, Wark, Kupo)")):
        if not (OUT / "runs" / name / "aggregate.json").exists():
            continue
        rows, agg, _ = _load(name)
        ft, col = agg["finish_time_s"], agg["collisions"]
        lines += [f"## {title}: {agg['trials']} randomised trials (seeds {rows[0]['seed']}..{rows[-1]['seed']})", "",
                  "| config | runs | completions | completion rate | mean finish (s) |", "|---|---|---|---|---|"]
        for cs, b in agg["by_name"].items():
            lines.append(f"| {cs} | {b['runs']} | {b['completions']} | {100 * b['completion_rate']:.1f} % | "
                         f"{_f(b['mean_time_s'])} |")
        cu, oe, te, cc = agg["compute_us"], agg["obs_err_m"], agg["track_err_m"], agg.get("compute_cpu_us", {})
        cpu_rows = [r["compute_cpu_us"] for r in rows if (r.get("compute_cpu_us") or {}).get("n")]
        if not cc.get("n") and cpu_rows:  # older results file: only per-trial CPU stats were saved
            cc = {"n": f"{sum(c['n'] for c in cpu_rows)} steps in {len(cpu_rows)} trials; worst per-trial p99, "
                       f"median p99 {np.median([c['p99'] for c in cpu_rows]):.0f} us",
                  "p50": float(np.median([c["p50"] for c in cpu_rows])), "p99": max(c["p99"] for c in cpu_rows)}
        lines += ["", f"- all drones: completion rate {100 * agg['completion_rate']:.1f} % "
                  f"({agg['completions']}/{agg['drone_runs']}); trials with every drone finished "
                  f"{100 * agg['all_finished_rate']:.1f} %",
                  f"- finish time: mean {_f(ft['mean'])} s, median {_f(ft['median'])} s, p5..p95 "
                  f"{_f(ft['p5'])}..{_f(ft['p95'])} s, min..max {_f(ft['min'])}..{_f(ft['max'])} s",
                  f"- collisions: drone-drone {col['drone_drone']} "
                  f"(trials with one: {col['trials_with_drone_collision']}),"
                  f" ring frame {col['world']}, ground {col['ground']}; DNF reasons {agg['dnf_reasons'] or '-'}",
                  f"- controller compute per step: p50 {_f(cu.get('p50'), '{:.0f}')} us, "
                  f"p99 {_f(cu.get('p99'), '{:.0f}')}"
                  f" us, max {_f(cu.get('max'), '{:.0f}')} us (wall, n = {cu.get('n')}); thread CPU p50 "
                  f"{_f(cc.get('p50'), '{:.0f}')} us, p99 {_f(cc.get('p99'), '{:.0f}')} us (n = {cc.get('n')})",
                  f"- observer position error: mean {_f(oe.get('mean'), '{:.3f}')} m, "
                  f"p95 {_f(oe.get('p95'), '{:.3f}')} m;"
                  f" distance from the reference line: mean {_f(te.get('mean'), '{:.3f}')} m, p95 "
                  f"{_f(te.get('p95'), '{:.3f}')} m"]
        if agg.get("min_distance_m"):
            md = agg["min_distance_m"]
            lines.append(f"- closest approach of two drones: min {md['min']:.2f} m, "
                         f"median of trials {md['median']:.2f} m")
        lines.append("")
    text = "\n".join(lines)
    (OUT / "SUMMARY.md").write_text(text, encoding="utf-8")
    print(text)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("what", choices=["sweep", "single", "race3", "plot", "summary"])
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--deadline-min", type=float, default=None)
    p.add_argument("--time-limit", type=float, default=120.0, help="sweep: race time limit (s)")
    a = p.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    {"sweep": cmd_sweep, "single": cmd_single, "race3": cmd_race3, "plot": cmd_plot, "summary": cmd_summary}[a.what](a)


if __name__ == "__main__":
    main()
