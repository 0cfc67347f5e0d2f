"""Clock-control contract (simulator/clock_control.py) and the runner's hold/release logic."""

from __future__ import annotations

import json

import numpy as np
import pytest

from simulator import clock_control as cc
from simulator.runner import SitlRunner
from simulator.sim import Simulation


def test_keys_and_grid():
    assert cc.clock_key("f1") == "swarm/f1/sim/clock"
    assert cc.status_key("f1") == "swarm/f1/sim/clock_status"
    assert cc.on_grid(1.0) == 1.0 and cc.on_grid(1.009) == 1.0 and cc.on_grid(1.011) == 1.02
    assert cc.next_tick_at_or_after(1.0) == 1.0
    assert cc.next_tick_at_or_after(1.001) == 1.02
    assert cc.next_tick_at_or_after(0.0) == 0.0


def test_command_round_trip():
    for action, t in (("release", None), ("release", 1.0), ("release", 2.013), ("hold", None)):
        cmd = cc.parse_command(cc.encode_command(action, t))
        assert cmd.action == action
        assert cmd.hold_at_t_s == (None if t is None else cc.on_grid(t))
    # hold ignores a hold_at_t_s
    assert cc.parse_command(json.dumps({"v": 1, "action": "hold", "hold_at_t_s": 3.0})).hold_at_t_s is None
    assert cc.parse_command(b'{"v": 1, "action": "release"}') == cc.ClockCommand("release", None)


def test_status_round_trip():
    for st in (cc.ClockStatus(0.0, True, None), cc.ClockStatus(1.02, False, 5.0)):
        assert cc.decode_status(cc.encode_status(st)) == st
    assert json.loads(cc.encode_status(cc.ClockStatus(1.0, True))) == {"v": 1, "t_s": 1.0, "held": True,
                                                                       "hold_at_t_s": None}


@pytest.mark.parametrize("payload", [
    b"", b"\xff\xfe", b"[]", b"null", b"nope", b'{"v": 2, "action": "release"}', b'{"action": "release"}',
    b'{"v": true, "action": "release"}', b'{"v": 1, "action": "stop"}', b'{"v": 1, "action": 3}',
    b'{"v": 1, "action": "release", "hold_at_t_s": "1"}', b'{"v": 1, "action": "release", "hold_at_t_s": -1}',
    b'{"v": 1, "action": "release", "hold_at_t_s": true}', b'{"v": 1, "action": "release", "hold_at_t_s": 1e999}',
    b'{"v": 1, "action": "release", "hold_at_t_s": NaN}', b'{"v": 1, "action": "release"' + b" " * 2000 + b"}",
])
def test_garbage_commands_rejected(payload):
    assert cc.decode_command(payload) is None
    with pytest.raises(cc.ClockPayloadError):
        cc.parse_command(payload)


@pytest.mark.parametrize("payload", [b"", b"{}", b'{"v": 1, "t_s": 1.0}', b'{"v": 1, "t_s": 1.0, "held": 1}',
                                     b'{"v": 1, "held": true}', b'{"v": 1, "t_s": -3, "held": true}'])
def test_garbage_status_rejected(payload):
    assert cc.decode_status(payload) is None


def test_encode_rejects_bad_commands():
    with pytest.raises(cc.ClockPayloadError):
        cc.encode_command("pause")
    with pytest.raises(cc.ClockPayloadError):
        cc.encode_command("release", float("nan"))


class FakeLink:
    def __init__(self) -> None:
        self.inbox: list[bytes] = []
        self.published: list[cc.ClockStatus] = []
        self.queries = 0

    def poll(self) -> list[bytes]:
        out, self.inbox = self.inbox, []
        return out

    def publish(self, status: cc.ClockStatus) -> None:
        self.published.append(status)

    def answer_queries(self, status: cc.ClockStatus) -> None:
        self.queries += 1


def _runner(lines: list[str], **kw) -> tuple[SitlRunner, FakeLink]:
    link = FakeLink()
    r = SitlRunner(Simulation(2, seed=1), None, speed=20.0, hold=True, clock_link=link, log=lines.append, **kw)
    return r, link


def test_runner_holds_releases_and_holds_again_exactly():
    lines: list[str] = []
    r, link = _runner(lines)
    script = {"passes": 0, "released": False, "done_at": None}

    def on_tick(run: SitlRunner) -> None:
        script["passes"] += 1
        if script["passes"] == 5:
            assert run.held and run.sim.t_s == 0.0 and run.sim.steps == 0
            assert run.sim.autopilot.arm(0).ok  # a command while held takes effect at t = 0
            link.inbox += [b"garbage", cc.encode_command("release", 0.5)]
        if run.held and run.sim.t_s > 0 and script["done_at"] is None:
            script["done_at"] = run.sim.t_s
            run.stop()

    r.on_tick = on_tick
    r.run(duration_s=5.0)
    assert script["done_at"] == pytest.approx(0.5, abs=1e-12)
    assert r.sim.steps == 250  # exactly 0.5 s of 2 ms steps
    assert r.clock_drops == 1
    assert link.published[-1] == cc.ClockStatus(0.5, True, None)
    assert any(not s.held and s.hold_at_t_s == 0.5 for s in link.published)
    assert "sitl: clock held at t = 0.000 s" in lines
    assert any(ln.startswith("sitl: clock released at t = 0.000 s") for ln in lines)
    assert "sitl: clock held at t = 0.500 s" in lines
    assert any("dropped malformed clock command" in ln for ln in lines)


def test_runner_hold_command_stops_on_the_grid_and_drop_logging_is_rate_limited():
    lines: list[str] = []
    r, link = _runner(lines)
    state = {"n": 0}

    def on_tick(run: SitlRunner) -> None:
        state["n"] += 1
        if state["n"] == 2:
            link.inbox += [b"x"] * 250 + [cc.encode_command("release")]
        if not run.held and run.sim.t_s > 0.13 and run.hold_at_t_s is None:
            link.inbox.append(cc.encode_command("hold"))
        if run.held and run.sim.t_s > 0:
            run.stop()

    r.on_tick = on_tick
    r.run(duration_s=5.0)
    t = r.sim.t_s
    assert r.held and abs(t / 0.02 - round(t / 0.02)) < 1e-6 and t > 0.13
    assert r.clock_drops == 250
    assert sum("dropped malformed clock command" in ln for ln in lines) == 3  # drops 1, 101, 201


def test_release_to_a_past_time_stays_held():
    lines: list[str] = []
    r, _ = _runner(lines)
    r.release(0.0)
    assert r.held and r.hold_at_t_s is None
    assert np.isfinite(r.sim.t_s)


def test_held_lockstep_never_times_out_or_detaches():
    """A companion attached at the held t = 0 and then silent: while the clock is held the barrier
    neither waits nor times out nor detaches it; once released, the barrier does wait for it."""
    import socket
    import time

    from pymavlink.dialects.v20 import ardupilotmega as M

    from simulator.mavlink.endpoint import MavlinkEndpoints
    from simulator.mavlink.framing import Encoder, Parser

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    sim = Simulation(1, seed=0)
    ep = MavlinkEndpoints(sim.autopilot, base_port=port)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.connect(("127.0.0.1", port))
    enc = Encoder(Parser(None, srcSystem=200, srcComponent=191))
    lines: list[str] = []
    link = FakeLink()
    r = SitlRunner(sim, ep, lockstep=True, hold=True, clock_link=link, log=lines.append)
    assert sim.autopilot.arm(0).ok
    state = {"t0": None, "answered": False, "released_wall": None}

    def on_tick(run: SitlRunner) -> None:
        now = time.monotonic()
        if state["t0"] is None:
            state["t0"] = now
        if not state["answered"] and now - state["t0"] > 0.3:  # answer the held t = 0 tick once
            client.send(enc.pack(M.MAVLink_set_attitude_target_message, (0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                                         0.5, 1, 1, 7)))
            state["answered"] = True
        if state["answered"] and state["released_wall"] is None and now - state["t0"] > 1.8:
            assert run.held and run.sim.t_s == 0.0
            assert run._any_attached() and run.stats.lockstep_timeouts == 0 and run.stats.lockstep_waits == 0
            link.inbox.append(cc.encode_command("release", 0.04))
            state["released_wall"] = now
        if run.held and run.sim.t_s > 0:
            run.stop()

    r.on_tick = on_tick
    try:
        r.run(duration_s=5.0)
    finally:
        ep.close()
        client.close()
    assert r.sim.t_s == pytest.approx(0.04)
    assert r.stats.lockstep_waits >= 1 and r.stats.lockstep_timeouts == 1  # waited for the silent companion once
