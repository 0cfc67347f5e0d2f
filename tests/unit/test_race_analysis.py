"""gcs.analysis.racing (pure functions on trial dicts) and `gcs trials` on a ring-world scenario."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fleet.trials import race_aggregate as aggregate
from gcs.analysis import racing
from gcs.cli import main as gcs_main

ROOT = Path(__file__).resolve().parents[2]


def _trial(seed: int, times: list[float | None], overrides: dict | None = None) -> dict:
    drones = [{"drone": i, "name": f"d{i}", "finished": t is not None, "time_s": t,
               "dnf_reason": None if t is not None else "missed ring 2"} for i, t in enumerate(times)]
    fin = [t for t in times if t is not None]
    return {"trial": seed, "seed": seed, "n_drones": len(times), "overrides": overrides or {}, "error": None,
            "n_finished": len(fin), "all_finished": len(fin) == len(times),
            "finish_time_s": float(np.mean(fin)) if fin else None,
            "collisions": {"drone": 0, "world": 0, "ground": 0, "total": 0}, "min_distance_m": 2.0, "drones": drones}


def test_race_metrics_from_world() -> None:
    world = {"n_rings": 10, "drones": [{"drone": 0, "finished": True, "time_s": 64.0, "rings_passed": 10},
                                       {"drone": 1, "finished": False, "time_s": None, "rings_passed": 3,
                                        "dnf_reason": "hit ring frame"}]}
    m = racing.race_metrics(world)
    assert m["n_finished"] == 1 and m["completion_rate"] == 0.5 and m["finish_time_mean_s"] == 64.0
    assert m["finish_times_s"] == [64.0, None] and m["dnf_reasons"] == [None, "hit ring frame"]
    assert racing.race_metrics({}) == {}


def test_sitl_trial_is_fleet_trials_shaped() -> None:
    sm = {"min_distance_m": 1.3, "collision_events": [{"kind": "drone", "drone": 0, "other": 1}],
          "world": {"drones": [{"drone": 0, "finished": True, "time_s": 64.1},
                               {"drone": 1, "finished": False, "dnf_reason": None}]}}
    r = racing.sitl_trial(3, 7, Path("x"), sm, ["Qwak", "Wark"])
    assert r["seed"] == 7 and r["n_finished"] == 1 and not r["all_finished"] and r["finish_time_s"] == 64.1
    assert r["collisions"]["drone"] == 1 and [d["name"] for d in r["drones"]] == ["Qwak", "Wark"]
    assert r["drones"][1]["dnf_reason"] == "mission ended"
    agg = aggregate([r])  # the fleet.trials aggregate reads it
    assert agg["completion_rate"] == 0.5 and agg["collisions"]["drone_drone"] == 1


def test_compare_paths_pairs_by_seed_and_drone() -> None:
    batch = [_trial(0, [64.0, 78.0]), _trial(1, [65.0, None]), _trial(2, [64.5, 78.5])]
    sitl = [_trial(0, [64.2, 78.1]), _trial(1, [65.3, None]), _trial(5, [1.0, 1.0])]  # seed 5 has no partner
    c = racing.compare_paths(batch, sitl)
    assert c["seeds"] == [0, 1] and c["drone_runs"] == 4 and c["completion_agreement"] == 1.0
    assert len(c["pairs"]) == 3
    assert c["mean_diff_s"] == pytest.approx((0.2 + 0.1 + 0.3) / 3)
    assert c["max_abs_diff_s"] == pytest.approx(0.3)
    assert 0.0 < c["paired_p"] < 1.0
    md = racing.compare_markdown(c)
    assert "completion agreement 1.000 (4 drone runs)" in md and "over 3 drones" in md and "max |diff| 0.300" in md
    c2 = racing.compare_paths(batch, [_trial(1, [65.0, 70.0])])
    assert c2["completion_agreement"] == 0.5


def test_sweep_grid_tables_and_figure(tmp_path: Path) -> None:
    ovs = racing.sweep_overrides({"world.time_limit_s": 100.0})
    assert len(ovs) == 45 and all(o["world.time_limit_s"] == 100.0 for o in ovs)
    assert len({tuple(o[k] for k in racing.SWEEP_KEYS) for o in ovs}) == 45
    rows = [_trial(0, [60.0 + i] if o[racing.SWEEP_KEYS[0]] != 10.0 else [None], o) for i, o in enumerate(ovs[:-1])]
    md = racing.sweep_markdown(rows)
    assert "30/44 configurations finish" in md
    assert md.count("DNF (missed ring 2)") == 14 and md.count("not run") == 1
    racing.sweep_figure(rows, tmp_path / "grid.png")
    assert (tmp_path / "grid.png").stat().st_size > 1000


def test_trial_figures_and_summary(tmp_path: Path) -> None:
    rows = [_trial(s, [64.0 + 0.1 * s, 78.0]) for s in range(5)]
    samples = {"compute_us": np.full(100, 120.0), "compute_cpu_us": np.full(100, 110.0),
               "track_err_m": np.linspace(0, 1, 50), "obs_err_m": np.array([])}
    files = racing.trial_figures(rows, samples, tmp_path)
    assert files == ["fig_completion_time.png", "fig_compute_time.png", "fig_tracking_error.png"]
    text = racing.summary_markdown(rows, aggregate(rows), "test")
    assert "5 randomised trials (seeds 0..4)" in text and "| d1 | 5 | 5 | 100.0 % | 78.0 |" in text


def test_gcs_trials_race_argument_errors(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """Each a clear error (exit 2) that writes nothing."""
    out = tmp_path / "trials"
    assert gcs_main(["trials", "flock8", "--sweep", "--trials", "1", "--out", str(out)]) == 2
    assert "race scenarios" in capsys.readouterr().err
    assert gcs_main(["trials", "race_single", "--compare", "--trials", "1", "--out", str(out)]) == 2
    assert "--compare needs --sitl" in capsys.readouterr().err
    assert gcs_main(["trials", "race_single", "--sitl", "--set", "world.time_limit_s=5", "--trials", "1",
                     "--out", str(out)]) == 2
    assert "no --set" in capsys.readouterr().err
    assert not out.exists()


def test_gcs_trials_race_batch(tmp_path: Path) -> None:
    # a 2 s race clock: the drone takes off and is out on the time limit; the whole output set is written
    out = tmp_path / "t"
    rc = gcs_main(["trials", "race_single", "--trials", "2", "--workers", "1", "--seed", "3", "--out", str(out),
                   "--set", "world.time_limit_s=2", "--set", "fleet.duration_s=5"])
    assert rc == 0
    agg = json.loads((out / "aggregate.json").read_text())
    assert agg["trials"] == 2 and agg["completion_rate"] == 0.0 and agg["dnf_reasons"] == {"time limit": 2}
    assert agg["compute_us"]["n"] > 100
    rows = [json.loads(x) for x in (out / "trials.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in rows] == [3, 4]
    assert (out / "fig_compute_time.png").is_file() and (out / "fig_observer_error.png").is_file()
    assert "2 randomised trials (seeds 3..4)" in (out / "summary.md").read_text()


def test_sitl_compare_flies_the_batch_races_with_the_sitl_duration(tmp_path, monkeypatch) -> None:
    """`gcs trials --sitl --compare --duration 40`: the batch side flies 40 s too (it flew the scenario's
    full length, so a short SITL race never "agreed"). Pure glue: both runners replaced."""
    import argparse

    from fleet import trials as ft
    from gcs import trials as gt

    seen: list = []
    row = {"trial": 0, "seed": 0, "ok": True, "drones": []}
    monkeypatch.setattr(gt, "_sitl_race_trials", lambda *a, **k: [row])
    monkeypatch.setattr(ft, "run_trials", lambda path, n, seed, workers, ov, *a, **k: seen.append(ov) or [row])
    args = argparse.Namespace(sitl=True, compare=True, sweep=False, trials=1, seed=0, drones=None, duration=40.0)
    gt.run_race_trials(tmp_path / "race3.toml", args, tmp_path / "out", {}, 1)
    assert seen == [{"fleet.duration_s": 40.0}]
