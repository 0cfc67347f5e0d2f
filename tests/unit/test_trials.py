"""fleet.trials: two tiny race trials (short race clock) in-process and on a spawn pool, the trials.jsonl
writer, the statistics helper and race_aggregate() on synthetic results."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fleet.trials import SAMPLE_KEYS, TrialsLog, describe, run_trials
from fleet.trials import race_aggregate as aggregate

ROOT = Path(__file__).resolve().parents[2]
TRIAL_KEYS = {"trial", "seed", "scenario", "n_drones", "overrides", "error", "mission_start_t_s", "sim_time_s",
              "wall_time_s", "real_time_factor", "n_finished", "completion", "all_finished", "finish_time_s",
              "collisions", "collision_events", "min_distance_m", "drones", "samples", *SAMPLE_KEYS}
DRONE_KEYS = {"drone", "name", "finished", "time_s", "rings_passed", "dnf_reason", "max_pass_offset_m", *SAMPLE_KEYS}


@pytest.fixture(scope="module")
def tiny() -> list[dict]:
    # a 2 s race clock: the drone takes off, starts racing and gets "time limit" long before ring 0
    ov = {"world.time_limit_s": 2.0, "fleet.duration_s": 5.0}
    return run_trials(ROOT / "scenarios" / "race_single.toml", trials=2, seed=5, workers=1, overrides=ov)


def test_tiny_trials_have_documented_keys(tiny: list[dict]) -> None:
    assert [r["trial"] for r in tiny] == [0, 1] and [r["seed"] for r in tiny] == [5, 6]
    for r in tiny:
        assert TRIAL_KEYS <= set(r), TRIAL_KEYS - set(r)
        assert r["error"] is None and r["n_drones"] == 1
        assert r["mission_start_t_s"] > 0.0  # took off first; the race clock starts at mission start
        assert r["sim_time_s"] < r["mission_start_t_s"] + 3.0  # stopped early once the drone was out
        (d,) = r["drones"]
        assert DRONE_KEYS <= set(d)
        assert not d["finished"] and d["dnf_reason"] == "time limit" and d["rings_passed"] == 0
        assert r["compute_us"]["n"] > 50 and r["compute_us"]["p50"] > 0.0
        assert r["obs_err_m"]["n"] > 5 and r["obs_err_m"]["mean"] < 1.0
        assert len(r["samples"]["compute_us"]) == r["compute_us"]["n"]
    agg = aggregate(tiny)
    assert agg["trials"] == 2 and agg["completion_rate"] == 0.0 and agg["dnf_reasons"] == {"time limit": 2}


def _synthetic(trial: int, finished: list[bool], times: list[float | None], drone_col: int = 0) -> dict:
    pairs = enumerate(zip(finished, times, strict=True))
    drones = [{"drone": i, "name": ["Qwak", "Wark", "Kupo"][i], "finished": f, "time_s": t,
               "dnf_reason": None if f else "missed ring 3"} for i, (f, t) in pairs]
    return {"trial": trial, "n_drones": len(drones), "drones": drones, "all_finished": all(finished),
            "collisions": {"drone": drone_col, "world": 0, "ground": 0}, "min_distance_m": 1.0 + trial,
            "samples": {"compute_us": [100.0 * (trial + 1)] * 10}}


def test_aggregate_completion_rate() -> None:
    res = [_synthetic(0, [True, True, True], [50.0, 60.0, 70.0]),
           _synthetic(1, [True, False, True], [55.0, None, 65.0], drone_col=1),
           _synthetic(2, [False, False, True], [None, None, 80.0])]
    agg = aggregate(res)
    assert agg["drone_runs"] == 9 and agg["completions"] == 6
    assert agg["completion_rate"] == pytest.approx(6 / 9)
    assert agg["all_finished_rate"] == pytest.approx(1 / 3)
    assert agg["finish_time_s"]["n"] == 6 and agg["finish_time_s"]["mean"] == pytest.approx(63.333, abs=1e-3)
    assert agg["finish_time_s"]["median"] == pytest.approx(62.5)
    assert agg["collisions"]["drone_drone"] == 1 and agg["collisions"]["trials_with_drone_collision"] == 1
    assert agg["by_name"]["Wark"] == {"runs": 3, "completions": 1, "completion_rate": pytest.approx(1 / 3),
                                      "mean_time_s": 60.0}
    assert agg["dnf_reasons"] == {"missed ring 3": 3}
    assert agg["min_distance_m"]["min"] == 1.0
    assert agg["compute_us"]["n"] == 30 and agg["compute_us"]["max"] == 300.0


def test_overrides_list_length_checked() -> None:
    with pytest.raises(ValueError, match="overrides"):
        run_trials(ROOT / "scenarios" / "race_single.toml", trials=2, overrides=[{}])


WALL_KEYS = {"wall_time_s", "real_time_factor", "compute_us", "compute_cpu_us"}  # wall-clock figures


def _sim_only(row: dict) -> dict:
    """A row without its wall-clock figures (they vary run to run; everything else is sim-time determined)."""
    out = {k: v for k, v in row.items() if k not in WALL_KEYS}
    out["drones"] = [{k: v for k, v in d.items() if k not in WALL_KEYS} for d in row["drones"]]
    out["samples"] = {k: v for k, v in row["samples"].items() if k not in WALL_KEYS}
    return out


def test_rows_do_not_depend_on_workers(tiny: list[dict], tmp_path: Path) -> None:
    """The one runner: the same seeds give the same rows in-process (workers=1) and on a 2-process spawn pool,
    and trials.jsonl holds them in trial order without their samples."""
    ov = {"world.time_limit_s": 2.0, "fleet.duration_s": 5.0}
    two = run_trials(ROOT / "scenarios" / "race_single.toml", trials=2, seed=5, workers=2, overrides=ov,
                     out=tmp_path)
    assert [_sim_only(r) for r in two] == [_sim_only(r) for r in tiny]
    assert two[0]["obs_err_m"]["n"] > 5 and two[0]["samples"]["track_err_m"]  # compared something non-trivial
    lines = [json.loads(x) for x in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert [r["trial"] for r in lines] == [0, 1]
    assert lines == [json.loads(json.dumps({k: v for k, v in r.items() if k != "samples"})) for r in two]


def test_trials_log_appends_then_rewrites_in_trial_order(tmp_path: Path) -> None:
    log = TrialsLog(tmp_path)
    rows = [{"trial": 2, "seed": 7, "samples": [1.0], "traceback": "x"}, {"trial": 0, "seed": 5}]
    for r in rows:
        log.append(r)
    first = [json.loads(x) for x in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert first == [{"trial": 2, "seed": 7}, {"trial": 0, "seed": 5}]  # as they finished, without samples/traceback
    log.finish(rows)
    final = [json.loads(x) for x in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert final == [{"trial": 0, "seed": 5}, {"trial": 2, "seed": 7}]


def test_describe_fields_and_empty_input() -> None:
    d = describe([3.0, None, 1.0, float("nan"), 2.0, 4.0], ("n", "mean", "median", "p25", "min", "max", "std"))
    assert list(d) == ["n", "mean", "median", "p25", "min", "max", "std"]
    assert d == {"n": 4, "mean": 2.5, "median": 2.5, "p25": 1.75, "min": 1.0, "max": 4.0,
                 "std": pytest.approx(1.118034, abs=1e-6)}
    assert describe([None, float("inf")], ("n", "mean", "p95")) == {"n": 0, "mean": None, "p95": None}
