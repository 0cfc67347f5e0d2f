"""Batch runner (fleet/batch.py): formation convergence, determinism, radio dropout. In-process, no sockets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fleet.batch import BatchResult, run_batch
from fleet.controllers.consensus import drone_slots
from fleet.scenario import parse_scenario


def _scenario(n: int, duration_s: float, radius_m: float = 6.0, dropout: float = 0.0, seed: int = 0):
    return parse_scenario({
        "fleet": {"n_drones": n, "duration_s": duration_s, "seed": seed, "dropout": dropout},
        "world": {"kind": "empty"},
        "controller": {"name": "consensus", "params": {"radius_m": radius_m}},
    })


@pytest.fixture(scope="module")
def ring5() -> BatchResult:
    return run_batch(_scenario(5, 20.0), takeoff_alt_m=3.0)


def test_consensus_ring_converges(ring5: BatchResult) -> None:
    res = ring5
    assert res.pos.shape == (len(res.times), 5, 3)
    assert res.times[-1] == pytest.approx(res.mission_start_t_s + 20.0, abs=0.05)
    assert res.sim_metrics["collisions"] == 0
    p = res.pos[-1]
    err = np.linalg.norm(p - p.mean(axis=0) - drone_slots(5, {"radius_m": 6.0}), axis=1)
    assert np.all(err < 0.5), err
    m = res.to_metrics()
    assert m["n_drones"] == 5 and m["collisions"] == 0
    assert 0.99 <= m["delivery_ratio"] <= 1.0
    assert m["rejected_setpoints"] == 0
    assert "centroid_n_m" in res.ctrl_metrics and res.ctrl_metrics["centroid_n_m"].shape == (len(res.times), 5)


def test_save_writes_metrics_and_series(ring5: BatchResult, tmp_path) -> None:
    d = ring5.save(tmp_path / "run")
    m = json.loads((d / "metrics.json").read_text())
    assert m["n_drones"] == 5 and "real_time_factor" in m and "collision_events" in m
    with np.load(d / "series.npz") as z:
        assert z["pos"].shape == ring5.pos.shape
        np.testing.assert_array_equal(z["times"], ring5.times)


def test_same_seed_is_bit_identical() -> None:
    sc = _scenario(3, 2.0, radius_m=4.0, seed=7)
    a = run_batch(sc, takeoff_alt_m=2.0)
    b = run_batch(sc, takeoff_alt_m=2.0)
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.vel, b.vel)
    assert a.bus["totals"] == b.bus["totals"]
    c = run_batch(sc, takeoff_alt_m=2.0, seed=8)
    assert not np.array_equal(a.pos, c.pos)


def test_full_dropout_delivers_nothing() -> None:
    res = run_batch(_scenario(3, 2.0, radius_m=4.0, dropout=1.0), takeoff_alt_m=2.0)
    t = res.bus["totals"]
    assert t["sent"] > 0 and t["published"] > 0
    assert t["delivered"] == 0
    assert t["dropped_loss"] == t["sent"]
    assert res.delivery_ratio == 0.0
    assert int(res.bus["links"]["delivered"].sum()) == 0


def test_bus_auto_skips_the_radio_for_hover_without_changing_trajectories() -> None:
    """hover with the separation layer off never reads neighbours: bus_mode auto skips the radio."""
    sc = parse_scenario({"fleet": {"n_drones": 4, "duration_s": 2.0, "seed": 3}, "world": {"kind": "empty"},
                         "controller": {"name": "hover", "params": {"separation": False}}})
    a = run_batch(sc, takeoff_alt_m=2.0)
    b = run_batch(sc, takeoff_alt_m=2.0, overrides={"bus_mode": 1})
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.vel, b.vel)
    assert a.bus["emulated"] is False and a.bus["totals"]["sent"] == 0 and a.delivery_ratio is None
    assert a.bus["links"]["delivered"].shape == (4, 4)
    assert b.bus["emulated"] is True and b.bus["totals"]["sent"] > 0


def test_one_host_receiver_equals_one_bus_receiver_per_drone(monkeypatch) -> None:
    """The runner's HostReceiver (all pairs at once) gives the same run as n BusReceivers."""
    import fleet.batch as fb
    from fleet.bus.receiver import BusReceiver
    from swarm_wire.codec import decode_state

    class PerDrone:  # the HostReceiver API the runner uses, on one BusReceiver per drone
        def __init__(self, ids, n, fleet, link):
            self.n, self.rxs = n, [BusReceiver(i, n, fleet, link) for i in ids]

        def counters(self, i):
            return self.rxs[i].counters

        def deliver(self, t):
            for rx in self.rxs:
                rx.deliver(t)

        def neighbours(self, i, t):
            return self.rxs[i].neighbours(t)

        def ingest(self, key, payload, t):
            sender = decode_state(payload, self.n)[0].drone_id
            for j, rx in enumerate(self.rxs):
                if j != sender:
                    rx.ingest(key, payload, t)

        def ingest_truth(self, payload):
            for rx in self.rxs:
                rx.ingest_truth(payload)

    sc = _scenario(4, 2.0, radius_m=4.0, dropout=0.3, seed=5)
    a = run_batch(sc, takeoff_alt_m=2.0)
    monkeypatch.setattr(fb, "HostReceiver", PerDrone)
    b = run_batch(sc, takeoff_alt_m=2.0)
    np.testing.assert_array_equal(a.pos, b.pos)
    assert a.bus["totals"] == b.bus["totals"] and a.bus["totals"]["dropped_loss"] > 0
    for f, m in a.bus["links"].items():
        np.testing.assert_array_equal(m, b.bus["links"][f])


def test_mission_start_and_offboard_follow_the_agent() -> None:
    from fleet.batch import BatchRunner, apply_overrides
    from simulator.autopilot.modes import FlightMode

    sc, runner = apply_overrides(_scenario(3, 1.0, radius_m=4.0), None)
    br = BatchRunner(sc, 3, 0, runner, 2.0, 0.1)
    assert len(br.agents) == 3 and all(a.controller is c for a, c in zip(br.agents, br.controllers, strict=True))
    br.takeoff()
    t_hold = br.sim.t_s
    assert not any(a.mission_active for a in br.agents)
    br.start_mission()
    # ground start: setpoints have streamed since t = 0, so OFFBOARD is asked for (and entered) at
    # the first tick of the mission, the tick where every drone holds
    assert br.sim.t_s == t_hold
    assert all(a.mission_active for a in br.agents)
    assert np.all(br.sim.autopilot.mode == int(FlightMode.OFFBOARD))
    assert all(a.first_setpoint_t_s == 0.0 and a.last_command is not None for a in br.agents)


def test_offboard_refused_raises_after_the_deadline() -> None:
    from fleet.batch import OFFBOARD_DEADLINE_S, BatchError, BatchRunner, apply_overrides

    sc, runner = apply_overrides(_scenario(2, 1.0, radius_m=4.0), None)
    br = BatchRunner(sc, 2, 0, runner, 2.0, 0.1)
    br.takeoff()
    t0 = br.sim.t_s
    asked: list[float] = []
    ap = br.sim.autopilot
    real = ap.set_mode

    def refuse(i, main, sub):
        asked.append(br.sim.t_s)
        return real(i, 4, 3)  # stays in AUTO (LOITER) instead

    ap.set_mode = refuse
    with pytest.raises(BatchError, match="OFFBOARD"):
        br.start_mission()
    assert br.sim.t_s == pytest.approx(t0 + OFFBOARD_DEADLINE_S, abs=0.05)
    # each drone asked again every MODE_RETRY_S (0.5 s) of sim time
    assert len(asked) == 2 * len(np.unique(np.round(asked, 6)))
    assert np.allclose(np.diff(np.unique(np.round(asked, 6))), 0.5)


def test_batched_publish_equals_encode_state_per_drone(monkeypatch) -> None:
    """The runner packs the due drones' bus messages with one encode_states call: the run equals one
    with the per-drone encode_state (trajectories, metrics, bus counters and link matrices)."""
    import fleet.batch as fb
    from swarm_wire.codec import encode_state

    scen = Path(__file__).resolve().parents[2] / "scenarios" / "flock8.toml"
    ov = {"fleet.dropout": 0.2, "fleet.latency_ms": 30, "fleet.jitter_ms": 10}
    a = run_batch(scen, n_drones=6, duration_s=2.0, seed=5, overrides=ov)

    def per_drone(ids, seqs, t, pos, vel, blk, status):
        out = []
        for args in zip(ids, seqs, pos, vel, blk, status, strict=True):
            try:
                out.append(encode_state(args[0], args[1], t, *args[2:]))
            except ValueError:
                out.append(None)
        return out

    monkeypatch.setattr(fb, "encode_states", per_drone)
    b = run_batch(scen, n_drones=6, duration_s=2.0, seed=5, overrides=ov)
    assert a.pos.tobytes() == b.pos.tobytes() and a.vel.tobytes() == b.vel.tobytes()
    for k in a.ctrl_metrics:
        np.testing.assert_array_equal(a.ctrl_metrics[k], b.ctrl_metrics[k])
    assert a.bus["totals"] == b.bus["totals"] and a.bus["totals"]["sent"] > 0
    for f in a.bus["links"]:
        np.testing.assert_array_equal(a.bus["links"][f], b.bus["links"][f])


@pytest.mark.parametrize("name", ["flock8", "race_single"])
def test_shared_sensor_arrays_equal_fresh_copies(monkeypatch, name: str) -> None:
    """The runner offers one read-only array per world sensor reading on every tick until the next
    (as the companion's sensors_at does); a run equals one with a fresh copy per tick (the old way)."""
    from fleet.batch import BatchRunner

    scen = Path(__file__).resolve().parents[2] / "scenarios" / f"{name}.toml"
    a = run_batch(scen, n_drones=4, duration_s=2.0, seed=3)
    shared = BatchRunner._sensors_for

    def fresh(self, i, t):
        return {k: np.array(v, dtype=float) for k, v in shared(self, i, t).items()}

    monkeypatch.setattr(BatchRunner, "_sensors_for", fresh)
    b = run_batch(scen, n_drones=4, duration_s=2.0, seed=3)
    assert a.pos.tobytes() == b.pos.tobytes() and a.vel.tobytes() == b.vel.tobytes()
    for k in a.ctrl_metrics:
        if "compute" not in k and "wall" not in k:  # timings
            assert a.ctrl_metrics[k].tobytes() == b.ctrl_metrics[k].tobytes(), k


def test_observation_sensors_equal_sensors_for_per_drone() -> None:
    """_observations builds every drone's sensor dict at once: the same dicts (keys, order, the very
    arrays) as `_sensors_for(i, t)` per drone, with one kind, two kinds and a stale kind."""
    from fleet.batch import RUNNER_DEFAULTS, BatchRunner
    from fleet.scenario import load_scenario

    sc = load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / "flock8.toml")
    br = BatchRunner(sc, 4, 1, dict(RUNNER_DEFAULTS), 10.0, 0.1)
    a, b, c = (np.arange(9.0) + k for k in range(3))
    for sensors, stamps in (({"leader": {0: a, 2: b}}, {"leader": 0.0}),
                            ({"leader": {0: a, 2: b}, "obstacles": {1: c, 2: a}}, {"leader": 0.0, "obstacles": 0.05}),
                            ({"leader": {0: a, 2: b}, "obstacles": {1: c}}, {"leader": -1.0, "obstacles": 0.0})):
        br._sensors, br._sensor_t = sensors, stamps
        got = [o.sensors for o in br._observations(0.1)]
        want = [br._sensors_for(i, 0.1) for i in range(4)]
        assert [list(g) for g in got] == [list(w) for w in want]
        assert all(g[k] is w[k] for g, w in zip(got, want, strict=True) for k in w)
