"""`sitl run --hold --lockstep`: the clock stays at t = 0 while held (telemetry repeats, commands act),
and a Zenoh release with hold_at_t_s stops it again at exactly that sim time."""

from __future__ import annotations

import time

import pytest

from simulator import clock_control as cc
from tests.integration.mavclient import Gcs

pytestmark = pytest.mark.integration

ARM = 400


def _zenoh_session(zenoh_env: dict[str, str]):
    from swarm_wire.zenoh_session import ZenohConfig, open_session

    base = int(zenoh_env["SWARM_ZENOH_BASE_PORT"])
    for slot in range(1000, 1010):
        try:
            return open_session(ZenohConfig.loopback(base, slot))
        except Exception:  # slot in use: next
            continue
    pytest.fail("no Zenoh session")


def _query_status(session, fleet: str, timeout_s: float = 10.0) -> cc.ClockStatus:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for r in session.get(cc.status_key(fleet), timeout=1.0):
            if r.ok is not None:
                st = cc.decode_status(r.ok.payload.to_bytes())
                if st is not None:
                    return st
        time.sleep(0.1)
    raise AssertionError("no clock status from the simulator's queryable")


def test_hold_release_and_hold_at_exact_time(procs, mav_base_port, zenoh_env, tmp_path):
    import zenoh

    fleet = f"clk{mav_base_port}"
    out = tmp_path / "run"
    sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", "2", "--base-port", str(mav_base_port),
                      "--fleet", fleet, "--lockstep", "--hold", "--out", str(out))
    procs.wait_log(sim, "clock held at t = 0.000 s", 30)
    gcs = [Gcs(mav_base_port + i, i + 1) for i in range(2)]
    session = _zenoh_session(zenoh_env)
    sub = session.declare_subscriber(cc.status_key(fleet), zenoh.handlers.RingChannel(256))
    pub = session.declare_publisher(cc.clock_key(fleet))
    try:
        for g in gcs:
            g.hello()
        # held: LOCAL_POSITION_NED keeps coming (repeated every 0.2 s), always stamped t = 0
        seen = 0
        for _ in range(6):
            for g in gcs:
                g.last.pop("LOCAL_POSITION_NED", None)
                g.pump(0.3)
                lp = g.last.get("LOCAL_POSITION_NED")
                if lp is not None:
                    seen += 1
                    assert lp.time_boot_ms == 0
        assert seen >= 10, "the held tick's telemetry is repeated"
        st = _query_status(session, fleet)
        assert st.held and st.t_s == 0.0 and st.hold_at_t_s is None
        # a command while held takes effect at once, at t = 0
        assert gcs[0].command(ARM, 1) == 0
        gcs[0].wait(lambda c: c.armed(), 5, "armed while held")
        gcs[0].pump(0.5)
        assert gcs[0].last["LOCAL_POSITION_NED"].time_boot_ms == 0
        # garbage on the clock key is dropped, the simulator keeps serving
        pub.put(b"\xff not json")
        pub.put(b'{"v": 1, "action": "warp"}')
        # release to hold again at t = 1.0 (no companion attached: lockstep paces at real time)
        pub.put(cc.encode_command("release", 1.0))
        deadline = time.monotonic() + 30
        final = None
        while time.monotonic() < deadline and final is None:
            s = sub.try_recv()
            if s is None:
                time.sleep(0.02)
                continue
            st = cc.decode_status(s.payload.to_bytes())
            if st is not None and st.held and st.t_s > 0:
                final = st
        assert final is not None, "the clock never held again"
        assert final.t_s == 1.0 and final.hold_at_t_s is None
        st = _query_status(session, fleet)
        assert st.held and st.t_s == 1.0
        for g in gcs:
            g.pump(0.6)
            assert g.last["LOCAL_POSITION_NED"].time_boot_ms == 1000
        assert gcs[0].armed()
        time.sleep(0.6)
        st = _query_status(session, fleet)
        assert st.held and st.t_s == 1.0, "still held at exactly t = 1.0"
        log = procs.log(sim)
        assert "clock released at t = 0.000 s" in log and "clock held at t = 1.000 s" in log
        assert "dropped malformed clock command" in log
        assert sim.poll() is None
    finally:
        for g in gcs:
            g.close()
        for ent in (sub, pub):
            try:
                ent.undeclare()
            except Exception:
                pass
        session.close()
