"""gcs report on synthetic run directories (SITL layout and batch layout) and gcs trials aggregation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs.cli import main
from gcs.report import write_report

FLOCK_FIGS = {"trajectories_3d.png", "velocity.png", "min_distance.png", "kcf_error.png", "lambda2.png"}
REQUIRED = ("n_drones", "duration_s", "collisions", "min_distance_m", "mean_nn_distance_m", "consensus_time_s",
            "velocity_error_final_mps", "kcf_error_final_m", "order", "algebraic_connectivity_min", "dropout",
            "range_m")


def _flock(n: int = 4, t_end: float = 12.0):
    t = np.round(np.arange(0.0, t_end, 0.1), 3)
    k = t.size
    leader = np.zeros((k, 9))
    leader[:, 3] = 2.0
    leader[:, 0] = 2.0 * t
    leader[:, 2] = -100.0
    offs = np.array([[0.0, 0, 0], [15, 0, 0], [0, 15, 0], [15, 15, 0]])[:n]
    pos = leader[:, None, :3] + offs[None]
    vel = leader[:, None, 3:6] + np.exp(-t / 1.5)[:, None, None] * np.array([1.0, -1.0, 0.5]) * np.ones((1, n, 1))
    return t, pos, vel, leader


def _sitl_dir(d: Path, mission_start: float = 2.0) -> Path:
    t, pos, vel, leader = _flock()
    np.savez(d / "truth.npz", t_s=t, pos_ned_m=pos, vel_ned_mps=vel, world_leader_state=leader,
             world_leader_nominal=leader)
    (d / "sim_metrics.json").write_text(json.dumps({"collisions": 0, "crashed": 0, "min_distance_m": 14.9,
                                                    "real_time_factor": 1.0, "world": {}}))
    (d / "run.json").write_text(json.dumps({"scenario": "flock50", "mission_start_t_s": mission_start,
                                            "dropout": 0.2, "range_m": 60.0}))
    comp = d / "companions"
    comp.mkdir()
    for i in range(pos.shape[1]):
        with (comp / f"drone_{i}.jsonl").open("w") as fh:
            for j, tt in enumerate(t):
                q = leader[j, :3] + 0.3 + np.array([2.0 * 0.01, 0, 0])  # estimate at t + 0.01 (leader 2 m/s north)
                m = {"kcf_initialised": 1.0, "kcf_q_hat_n_m": q[0], "kcf_q_hat_e_m": q[1], "kcf_q_hat_d_m": q[2]}
                row = {"t_s": float(tt) + 0.01, "mission": bool(tt >= mission_start), "metrics": m}
                fh.write(json.dumps(row) + "\n")
            fh.write('{"t_s": 99, "mis')  # torn last line
    return d


def test_report_sitl_layout(tmp_path: Path) -> None:
    d = _sitl_dir(tmp_path)
    m = write_report(d)
    for k in REQUIRED:
        assert k in m, k
    assert m["kind"] == "flock" and m["n_drones"] == 4 and m["collisions"] == 0
    assert m["mission_start_t_s"] == pytest.approx(2.0)
    assert m["duration_s"] == pytest.approx(9.9, abs=0.11)
    assert m["dropout"] == 0.2 and m["range_m"] == 60.0
    assert m["kcf_error_final_m"] == pytest.approx(np.sqrt(3 * 0.09), rel=1e-3)
    assert m["consensus_time_s"] is not None and m["order"] == pytest.approx(1.0, abs=1e-3)
    assert m["algebraic_connectivity_min"] == pytest.approx(4.0)
    for f in FLOCK_FIGS:
        assert (d / f).stat().st_size > 1000, f
    assert json.loads((d / "metrics.json").read_text())["figures"]
    md = (d / "report.md").read_text()
    assert "consensus_time_s" in md and "lambda2.png" in md


def test_report_uses_the_run_s_scenario_record_not_the_file_today(tmp_path: Path) -> None:
    """With RUN_DIR/scenario.json (what gcs demo writes) the report takes the run's parameters from it
    (the flock analyser's proximity-graph edge d_max_m, the radio range), not from the file today."""
    from fleet.scenario import find_scenario, load_scenario, with_overrides, write_scenario_record
    from gcs.analysis.run_dir import load_run

    sc = with_overrides(load_scenario(find_scenario("flock50")), {"controller.params.d_max_m": 10.0,
                                                                   "fleet.range_m": 33.0})
    d = _sitl_dir(tmp_path)
    write_scenario_record(d, sc)
    run = load_run(d)
    assert run.meta["controller_params"]["d_max_m"] == 10.0 and run.flown == sc
    assert run.meta["range_m"] == 60.0  # run.json's own figure wins over the scenario's
    assert not any("scenario.json" in note for note in run.notes)
    (d / "scenario.json").unlink()
    run = load_run(d)
    assert run.meta["controller_params"]["d_max_m"] == 60.0
    assert any("no scenario.json" in note for note in run.notes)


def test_report_of_a_killed_simulator_reads_the_truth_parts(tmp_path: Path) -> None:
    """No truth.npz, only the recorder's truth.parts/ (the simulator was killed before joining them):
    the same metrics as from truth.npz, and a note that says where the truth came from."""
    from simulator.recorder import parts_dir, write_npz

    (tmp_path / "a").mkdir()
    whole = write_report(_sitl_dir(tmp_path / "a"))
    d = tmp_path / "k"
    d.mkdir()
    _sitl_dir(d)
    with np.load(d / "truth.npz") as z:
        arrays = {k: z[k] for k in z.files}
    (d / "truth.npz").unlink()
    parts = parts_dir(d / "truth.npz")
    parts.mkdir()
    k = len(arrays["t_s"])
    write_npz(parts / "part-000000.npz", {n: a[:60] for n, a in arrays.items()})
    write_npz(parts / "part-000001.tail.npz", {n: a[60:] for n, a in arrays.items()})
    killed = write_report(d)
    assert k > 60 and killed["duration_s"] == whole["duration_s"]
    for key in ("kcf_error_final_m", "consensus_time_s", "order", "algebraic_connectivity_min"):
        assert killed[key] == pytest.approx(whole[key]), key
    assert any("truth.parts" in n for n in killed["notes"])


def test_report_batch_layout_same_metrics(tmp_path: Path) -> None:
    """A batch run directory of the same flight gives the same figures as the SITL one."""
    t, pos, vel, leader = _flock()
    keep = t >= 2.0 - 1e-9
    (tmp_path / "s").mkdir()
    sitl = _sitl_dir(tmp_path / "s")
    batch = tmp_path / "b"
    batch.mkdir()
    q = np.repeat((leader[keep, :3] + 0.3)[:, None, :], 4, axis=1)
    np.savez(batch / "series.npz", times=t[keep], pos=pos[keep], vel=vel[keep], truth_leader_state=leader[keep],
             ctrl_kcf_initialised=np.ones(q.shape[:2]), ctrl_kcf_q_hat_n_m=q[..., 0], ctrl_kcf_q_hat_e_m=q[..., 1],
             ctrl_kcf_q_hat_d_m=q[..., 2])
    (batch / "metrics.json").write_text(json.dumps({"scenario": "flock50", "n_drones": 4, "seed": 3, "collisions": 0,
                                                    "crashed": 0, "min_distance_m": 14.9, "bus": {"sent": 1}}))
    assert main(["report", str(batch)]) == 0
    mb = json.loads((batch / "metrics.json").read_text())
    ms = write_report(sitl)
    for k in ("consensus_time_s", "kcf_error_final_m", "order", "algebraic_connectivity_min", "mean_nn_distance_m",
              "min_distance_m", "n_drones", "collisions"):
        assert mb[k] == pytest.approx(ms[k], abs=0.02), k
    assert mb["source"] == "batch" and mb["seed"] == 3
    assert (batch / "batch_metrics.json").is_file()
    assert main(["report", str(batch)]) == 0  # idempotent: batch summary kept aside
    assert json.loads((batch / "metrics.json").read_text())["seed"] == 3


def test_report_errors(tmp_path: Path) -> None:
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert main(["report", str(tmp_path)]) == 2  # empty directory


def test_trials_batch_consensus(tmp_path: Path) -> None:
    sc = tmp_path / "ring.toml"
    sc.write_text('[scenario]\nname = "ring"\n[fleet]\nn_drones = 2\nduration_s = 1.0\n'
                  '[world]\nkind = "empty"\n[controller]\nname = "consensus"\n')
    out = tmp_path / "trials"
    assert main(["trials", str(sc), "--trials", "2", "--seed", "5", "--out", str(out)]) == 0  # the pool: test_trials.py
    rows = [json.loads(x) for x in (out / "trials.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in rows) == [5, 6] and all(r["ok"] for r in rows)
    agg = json.loads((out / "aggregate.json").read_text())
    assert agg["trials"] == 2 and agg["success_rate"] == 1.0
    assert agg["metrics"]["n_drones"]["mean"] == 2.0
    assert "min_distance_m" in agg["metrics"]
    assert any((out / h).stat().st_size > 0 for h in agg["histograms"])


def test_bus_notes_name_companions_without_ground_truth(tmp_path: Path) -> None:
    from gcs.report import bus_notes

    d = _sitl_dir(tmp_path)
    bus = {"totals": {"dropped_no_truth": 1234}, "drones": {"0": {"truth_received": 50}, "3": {"truth_received": 0}}}
    (d / "bus_stats.json").write_text(json.dumps(bus))
    m = write_report(d)
    assert any("drone(s) [3] received no ground truth" in n and "1234" in n for n in m["notes"])
    assert bus_notes({"drones": {"0": {"truth_received": 5}}}) == [] and bus_notes(None) == []


def _table(md: str) -> dict[str, str]:
    """report.md's key-metrics table as {metric: printed value}, in row order."""
    return {ln.split("`")[1]: ln.rsplit("|", 2)[1].strip() for ln in md.splitlines() if ln.startswith("| `")}


def test_formation_report_key_metrics_table(tmp_path: Path) -> None:
    """A formation run's report.md lists the formation's own figures (formation error, obstacle clearance,
    planner time), and the kind comes from the recorded world kind, not from the scenario's name."""
    from gcs.analysis.formation import DEFAULT_OFFSETS
    from gcs.report import key_metrics

    t = np.round(np.arange(0.0, 5.0, 0.1), 3)
    k, n = t.size, 3
    ref = np.stack([t, np.zeros(k), np.full(k, -5.0)], axis=1)  # virtual leader: 1 m/s north at 5 m
    pos = ref[:, None, :] + DEFAULT_OFFSETS[None, :n]
    pos[:, 1, 0] += 0.2  # drone 1 flies 0.2 m ahead of its slot: shape errors 2/3 * 0.2 and 1/3 * 0.2 m
    vel = np.zeros_like(pos)
    vel[..., 0] = 1.0
    one = np.ones((k, n))
    d = tmp_path / "b"
    d.mkdir()
    np.savez(d / "series.npz", times=t, pos=pos, vel=vel, truth_obstacle_clearance_m=(4.0 - 0.1 * t)[:, None] * one,
             ctrl_plan_episodes=300 * one, ctrl_replan_episodes=50 * one, ctrl_plan_train_wall_s=1.5 * one,
             ctrl_replan_wall_s=0.25 * one, **{f"ctrl_leader_ref_{a}_m": ref[:, j, None] * one
                                              for j, a in enumerate("ned")})
    (d / "metrics.json").write_text(json.dumps({"scenario": "flock_lookalike", "world_kind": "grid", "n_drones": n,
                                                "seed": 1, "collisions": 0, "crashed": 0, "min_distance_m": 4.2}))
    m = write_report(d)
    assert m["kind"] == "formation"
    rows = _table((d / "report.md").read_text())
    assert list(rows)[:4] == ["n_drones", "duration_s", "collisions", "min_distance_m"]
    assert rows["formation_error_rms_m"] == "0.09428"  # sqrt((0.1333^2 + 2 * 0.0667^2) / 3) = 0.2 sqrt(2) / 3
    assert rows["tracking_error_rms_m"] == "0.1155"  # drone 1 only: sqrt(0.2^2 / 3)
    assert rows["min_obstacle_clearance_m"] == "3.51" and rows["planner_time_s"] == "1.75"
    assert rows["planner_episodes"] == "350"
    assert "consensus_time_s" not in rows
    # the flock report's table is the one it always was
    assert key_metrics("flock") == REQUIRED[:-2] + ("dropout", "range_m", "real_time_factor")


def test_timeline_groups_absences_outages_and_mode_changes() -> None:
    """The report's timeline (gcs/analysis/timeline.py): which drones were away from when to when, the
    router's outage, and each drone's modes from the mission start on, drones with the same event on one line."""
    from gcs.analysis.timeline import timeline_events, timeline_lines
    from simulator.autopilot.modes import FlightMode as F

    t = np.round(np.arange(0.0, 10.0, 0.1), 3)
    mode = np.full((t.size, 3), int(F.OFFBOARD))
    mode[t < 1.0] = int(F.HOLD)  # before the mission start (t0 = 0.5): the entry at 1.0 s is an event, these not
    mode[(t >= 3.0) & (t < 6.0), 2] = int(F.HOLD)
    mode[t >= 6.0, 2] = int(F.LAND)
    armed = np.ones((t.size, 3), dtype=bool)
    armed[t >= 9.0, 2] = False
    absences = [{"drone": 2, "from_t_s": 2.5, "to_t_s": 7.0}, {"drone": 1, "from_t_s": 8.0, "to_t_s": None}]
    outages = [{"t_s": 4.0, "wall_s": 3.2}]
    ev = timeline_events(t, mode, armed, absences, outages, t0_s=0.5)
    assert [(e["t_s"], e["event"], e["drones"]) for e in ev] == [
        (1.0, "mode", [0, 1, 2]), (2.5, "away", [2]), (3.0, "mode", [2]), (4.0, "router_outage", []),
        (6.0, "mode", [2]), (8.0, "away", [1]), (9.0, "mode", [2])]
    assert (ev[2]["from"], ev[2]["to"]) == ("OFFBOARD", "HOLD") and (ev[6]["from"], ev[6]["to"]) == ("LAND", "DISARMED")
    lines = timeline_lines(ev, end_t_s=9.9)
    assert lines[0] == "- t = 1.00 s: drones 0-2 HOLD -> OFFBOARD"
    assert "drone 2 away" in lines[1] and "to t = 7.00 s (4.50 s)" in lines[1]
    assert "for 3.2 s of wall time" in lines[3]
    assert "drone 1 away" in lines[5] and "to the end of the run (1.90 s)" in lines[5]
