"""A companion host that is away, and comes back: real processes, UDP, Zenoh (issue 32).

The lockstep flock of the README's demo at 8 drones in two companion hosts (drones 0-3, 4-7):

- the host of drones 4-7 stopped (SIGSTOP) and resumed (SIGCONT) five times at varied points of
  one flight, for 2 to 30 s: the simulator waits for it once per absence (one lockstep timeout),
  the other host's drones fly on at full speed meanwhile, and after each return the host's truth
  count grows again, the barrier includes its drones again and the sim-time RTF is back within
  20 % of before within 5 s. Its drones meet the offboard-loss failsafe as a killed companion's do
  (COM_OBL_HOLD_T = 30 s here, so the short absences end in HOLD and the long one in LAND): one
  still holding goes back to OFFBOARD, one that landed stays in LAND. 0 collisions; truth.npz,
  every tlog and every companion record read back whole.
- the same flight through `fleet router` (every part its client): the router killed mid-mission
  and restarted 3 s later; the lockstep clock waits while it is gone (no tick is flown without the
  bus), the flight resumes within 5 s of its return at the RTF of before, no drone fails safe;
  then the router killed for good: each host says so in one line and exits (code 6), as does
  `fleet up`, instead of flying blind.
"""

from __future__ import annotations

import json
import os
import random
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from fleet.launcher import read_state
from simulator.autopilot.modes import FlightMode
from simulator.recorder import read_truth
from swarm_wire.ports import GCS_SLOT_BASE
from swarm_wire.zenoh_session import ZenohConfig, open_session
from tests.integration.fleetflow import Swarm
from tests.integration.mavclient import ModeLog, read_tlog
from tests.waiting import wait_until

pytestmark = pytest.mark.integration

SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "flock50.toml"
N = 8
AWAY = (4, 5, 6, 7)
LOSS_T, HOLD_T = 0.5, 30.0  # COM_OF_LOSS_T (default) and the COM_OBL_HOLD_T these tests set (sim s)
BUS_LOSS_S = 8.0  # how long the router test's hosts ride out a Zenoh bus that is gone (SWARM_BUS_LOSS_S)


class BusWatch:
    """The test's own Zenoh session: every drone's bus stats and the simulator's barrier status."""

    def __init__(self, cfg: ZenohConfig, fleet: str) -> None:
        from swarm_wire.barrier import barrier_key, decode_barrier

        self.session = open_session(cfg)
        self.stats: dict[int, dict] = {}
        self.absent: frozenset[int] | None = None

        def on_stats(sample) -> None:
            try:
                d = json.loads(sample.payload.to_bytes())
                self.stats[int(str(sample.key_expr).split("/")[3])] = d
            except (ValueError, IndexError):
                pass

        def on_barrier(sample) -> None:
            st = decode_barrier(sample.payload.to_bytes())
            if st is not None:
                self.absent = st.absent

        self._subs = [self.session.declare_subscriber(f"swarm/{fleet}/drone/*/stats", on_stats),
                      self.session.declare_subscriber(barrier_key(fleet), on_barrier)]

    def truth_received(self, drone: int) -> int:
        return int(self.stats.get(drone, {}).get("truth_received", -1))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _sim(procs, swarm: Swarm, run: Path, *extra: str):
    sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", str(N), "--world", str(SCENARIO),
                      "--lockstep", "--base-port", str(swarm.base), "--fleet", swarm.fleet, "--out", str(run),
                      "--param", f"COM_OBL_HOLD_T={HOLD_T:g}", *extra)
    procs.wait_log(sim, "sitl:", 60)
    return sim


def _fleet(procs, swarm: Swarm, run: Path, *extra: str):
    up = procs.start("fleet", "-m", "fleet.cli", "up", "--scenario", str(SCENARIO), "--drones", str(N),
                     "--procs", "2", "--base-port", str(swarm.base), "--fleet", swarm.fleet, "--run-dir", str(run),
                     *extra)
    procs.wait_log(up, "companions up", 120)
    return up


def _stop(procs, sim, up) -> None:
    """The fleet first (its hosts put the drones in HOLD), then the simulator (it writes its files)."""
    if up.poll() is None:
        up.send_signal(signal.SIGTERM)
        up.wait(20)
    sim.send_signal(signal.SIGINT)
    sim.wait(30)
    assert sim.returncode == 0, procs.log(sim)[-3000:]


def _recent_rtf(clock: ModeLog, window_s: float) -> float:
    """Sim s per wall s over the last window_s (0 when the clock sent too few states in it)."""
    now = time.monotonic()
    try:
        return clock.rtf(now - window_s, now)
    except AssertionError:
        return 0.0


def _modes(run: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tr = read_truth(run)
    assert tr is not None, f"no truth record in {run}"
    return tr["t_s"], tr["mode"], tr["armed"]


def _mode_at(t: np.ndarray, mode: np.ndarray, armed: np.ndarray, i: int, t_s: float) -> str:
    k = min(int(np.searchsorted(t, t_s)), len(t) - 1)
    return FlightMode(int(mode[k, i])).name if armed[k, i] else "DISARMED"


def _check_records(run: Path, returns_t_s: list[float]) -> None:
    """Nothing recorded is lost: every tlog and companion record reads to its end and goes on past each
    return; truth.npz has every sample (a 0.1 s grid without a hole)."""
    t, _, _ = _modes(run)
    assert np.allclose(np.diff(t), 0.1, atol=1e-6), "truth.npz has a hole"
    for i in range(N):
        frames, _ = read_tlog(run / f"drone_{i + 1}.tlog")
        assert frames > 1000, f"drone {i}'s tlog holds {frames} frames"
        rows = [json.loads(line) for line in (run / "companions" / f"drone_{i}.jsonl").read_text().splitlines()]
        assert rows and max(r["t_s"] for r in rows) >= max(returns_t_s) - 0.5, f"drone {i}'s record stops early"


def _pause_and_return(pid: int, clock: ModeLog, watch: BusWatch, wall_s: float, min_sim_s: float,
                      max_sim_s: float | None) -> float:
    """SIGSTOP the host for at least wall_s and min_sim_s of sim time (at most max_sim_s), SIGCONT it,
    check that it is back (truth, barrier, speed) and return the sim time of its return."""
    before = _recent_rtf(clock, 2.5)
    truth0 = watch.truth_received(4)
    t_stop, w_stop = clock.t_s(), time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    try:
        # the others fly on: one timeout, then the simulator no longer waits for drones 4-7
        wait_until(lambda: clock.t_s() > t_stop + 1.0, 15, "the fleet flying on without drones 4-7",
                   reached=clock.t_s)

        def away_long_enough() -> bool:
            sim_s, wall = clock.t_s() - t_stop, time.monotonic() - w_stop
            return (max_sim_s is not None and sim_s >= max_sim_s) or (wall >= wall_s and sim_s >= min_sim_s)

        wait_until(away_long_enough, wall_s + 120, f"a pause of {wall_s:g} s", reached=clock.t_s)
        during = _recent_rtf(clock, 1.0)
    finally:
        os.kill(pid, signal.SIGCONT)
    assert during >= 0.8 * before, f"the other host's drones slowed down: RTF {during:.2f} vs {before:.2f}"
    w_back = time.monotonic()
    wait_until(lambda: watch.truth_received(4) > truth0 + 50, 15, "host 4's truth count growing again",
               reached=lambda: (truth0, watch.truth_received(4)))
    wait_until(lambda: watch.absent is not None and not watch.absent & set(AWAY), 10,
               "the barrier waiting for drones 4-7 again", reached=lambda: watch.absent)
    t_back = clock.t_s()
    wait_until(lambda: time.monotonic() - w_back > 2.0 and _recent_rtf(clock, 2.0) >= 0.8 * before,
               7.0, f"full speed again within 5 s of the return (RTF {before:.2f} before)",
               reached=lambda: round(_recent_rtf(clock, 2.0), 2))
    return t_back


def test_a_paused_host_rejoins_the_lockstep_fleet_after_every_pause(procs, mav_base_port, tmp_path):
    swarm = Swarm(mav_base_port, f"away{mav_base_port}", N, procs.env)
    run = tmp_path / "run"
    sim = _sim(procs, swarm, run)
    up = _fleet(procs, swarm, run)
    r = swarm.gcs("mission", "start", str(SCENARIO))
    assert r.returncode == 0, r.stdout + r.stderr
    swarm.wait_status(lambda rows: all(row["mode"] == "OFFBOARD" for row in rows), 60, "every drone OFFBOARD")
    pid = int(read_state(swarm.fleet, swarm.base)["hosts"]["4"]["pid"])
    clock = ModeLog(swarm.base, 1)
    watch = BusWatch(ZenohConfig.loopback(int(procs.env["SWARM_ZENOH_BASE_PORT"]), GCS_SLOT_BASE + 7), swarm.fleet)
    rng = random.Random(32)
    # (at least this long, wall s; at least this much sim time; at most this much sim time): the short
    # ones end while the drones hold, the 11 s one after the failsafe's LAND; then two more absences
    pauses = [(2.0, 0.0, 20.0), (2.6, 0.0, 20.0), (11.0, LOSS_T + HOLD_T + 5.0, None), (5.0, 0.0, None),
              (30.0, 0.0, None)]
    returns_t_s = []
    try:
        wait_until(lambda: clock.t_s() > 3.0 and time.monotonic() - clock.lpn[0][0] > 3.0, 60,
                   "3 s of flight, 3 s of it watched", reached=clock.t_s)
        for wall_s, min_sim_s, max_sim_s in pauses:
            time.sleep(1.0 + 2.0 * rng.random())  # a varied point of the host's tick
            returns_t_s.append(_pause_and_return(pid, clock, watch, wall_s, min_sim_s, max_sim_s))
        host_log = (run / "logs" / "host_4.log").read_text()
        assert host_log.count("was away for") == len(pauses), host_log[-3000:]
        assert "reopening the Zenoh session" in host_log
        t_end = clock.t_s()  # (stopping the fleet below times the simulator out on every drone: not counted)
    finally:
        clock.close()
        watch.close()
        _stop(procs, sim, up)

    m = json.loads((run / "sim_metrics.json").read_text())
    assert m["collisions"] == 0, m["collision_events"]
    absences = [a for a in m["companion_absences"] if a["from_t_s"] < t_end]
    assert {a["drone"] for a in absences} <= set(AWAY), absences
    # one timeout per absent drone and pause (two when the host stopped between its drones' setpoints)
    for i in AWAY:
        assert sum(a["drone"] == i for a in absences) == len(pauses), absences
    starts = {a["from_t_s"] for a in absences}
    timeouts = m["lockstep_timeouts"] - (len(m["companion_absences"]) > len(absences))
    assert timeouts == len(starts) <= 2 * len(pauses), (m["lockstep_timeouts"], m["companion_absences"])
    t, mode, armed = _modes(run)
    for a in absences:
        i, f, back = a["drone"], a["from_t_s"], a["to_t_s"]
        assert back is not None, a
        was = _mode_at(t, mode, armed, i, f - 0.1)
        if was == "OFFBOARD":  # the offboard-loss failsafe: HOLD after COM_OF_LOSS_T, LAND after COM_OBL_HOLD_T more
            assert _mode_at(t, mode, armed, i, f + LOSS_T + 0.3) == "HOLD", a
            if back - f > LOSS_T + HOLD_T + 0.5:
                assert _mode_at(t, mode, armed, i, f + LOSS_T + HOLD_T + 0.3) == "LAND", a
        after = [_mode_at(t, mode, armed, i, x) for x in np.arange(back, back + 3.0, 0.1)]
        if _mode_at(t, mode, armed, i, back - 0.1) == "HOLD":
            assert "OFFBOARD" in after, (a, after)  # holding: back to OFFBOARD while the mission runs
        else:
            assert "OFFBOARD" not in after, (a, after)  # landing or landed: stays so
    took_back = [a for a in absences if _mode_at(t, mode, armed, a["drone"], a["to_t_s"] - 0.1) == "HOLD"]
    left = [a for a in absences if _mode_at(t, mode, armed, a["drone"], a["to_t_s"] - 0.1) in ("LAND", "DISARMED")]
    assert took_back and left, absences  # both failsafe outcomes were exercised
    _check_records(run, returns_t_s)


def test_the_lockstep_clock_waits_through_a_router_restart(procs, mav_base_port, tmp_path):
    swarm = Swarm(mav_base_port, f"router{mav_base_port}", N, procs.env)
    run = tmp_path / "run"
    endpoint = f"tcp/127.0.0.1:{int(procs.env['SWARM_ZENOH_BASE_PORT']) + 500}"
    router = procs.start("router", "-m", "fleet.cli", "router", "--listen", endpoint)
    procs.wait_log(router, "fleet router: listening", 20)
    sim = _sim(procs, swarm, run, "--zenoh-connect", endpoint)
    procs.env = {**procs.env, "SWARM_BUS_LOSS_S": str(BUS_LOSS_S)}
    up = _fleet(procs, swarm, run, "--zenoh-connect", endpoint, "--autostart")
    clock = ModeLog(swarm.base, 1)
    watch = BusWatch(ZenohConfig.client([endpoint]), swarm.fleet)
    try:
        wait_until(lambda: clock.t_s() > 5.0 and time.monotonic() - clock.lpn[0][0] > 3.0, 60,
                   "5 s of flight, 3 s of it watched", reached=clock.t_s)
        before = _recent_rtf(clock, 2.5)
        router.send_signal(signal.SIGKILL)
        router.wait(5)
        wait_until(lambda: "lost the Zenoh router" in procs.log(sim), 5, "the simulator noticing the router's loss")
        t_held = clock.t_s()
        time.sleep(3.0)  # the router stays down this long
        assert clock.t_s() == t_held, "sim time went on without the bus"
        router = procs.start("router2", "-m", "fleet.cli", "router", "--listen", endpoint)
        procs.wait_log(router, "fleet router: listening", 20)
        wait_until(lambda: clock.t_s() > t_held + 1.0, 5, "the flight resuming within 5 s of the router's return",
                   reached=clock.t_s)
        truth0 = {i: watch.truth_received(i) for i in (0, 4)}
        wait_until(lambda: all(watch.truth_received(i) > truth0[i] + 50 for i in (0, 4)), 15,
                   "both hosts' truth counts growing again", reached=lambda: (truth0, watch.stats.keys()))
        wait_until(lambda: _recent_rtf(clock, 2.0) >= 0.8 * before, 7.0, f"RTF {before:.2f} again",
                   reached=lambda: round(_recent_rtf(clock, 2.0), 2))
        t_end = clock.t_s()
        # a router that does not come back: the hosts say so and exit (SWARM_BUS_LOSS_S), nobody flies blind
        router.send_signal(signal.SIGKILL)
        router.wait(5)
        wait_until(lambda: up.poll() is not None, BUS_LOSS_S + 20, "fleet up exiting without its bus",
                   reached=lambda: procs.log(up)[-500:])
        assert up.returncode == 6, procs.log(up)[-2000:]
        assert "lost the Zenoh bus" in procs.log(up)
        for h in (0, 4):
            lines = [ln for ln in (run / "logs" / f"host_{h}.log").read_text().splitlines() if "exiting (code 6)" in ln]
            assert len(lines) == 1 and "Traceback" not in (run / "logs" / f"host_{h}.log").read_text(), lines
    finally:
        clock.close()
        watch.close()
        _stop(procs, sim, up)
    m = json.loads((run / "sim_metrics.json").read_text())
    outages = m["router_outages"]  # the restart, and the router that never came back
    assert m["collisions"] == 0 and len(outages) == 2 and outages[1]["wall_s"] is None, outages
    assert outages[0]["wall_s"] >= 3.0
    t, mode, armed = _modes(run)
    offboard = (mode == int(FlightMode.OFFBOARD)) & armed
    k0 = int(np.argmax(offboard.all(axis=1)))  # every drone OFFBOARD from here (autostart)
    assert offboard[k0:np.searchsorted(t, t_end)].all(), "a drone failed safe"
    _check_records(run, [t_end])
