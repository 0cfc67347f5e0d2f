"""Ring channel and NeighbourBus over an ISOLATED in-process Zenoh session (no sockets opened)."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh

from fleet.bus import LinkParams, NeighbourBus, collect_stats, link_matrix
from swarm_wire.truth import TruthPublisher
from swarm_wire.zenoh_session import ZenohConfig, open_session


@pytest.fixture
def session():
    s = open_session(ZenohConfig.isolated())
    yield s
    s.close()


def _drain(sub, timeout_s=1.0):
    out, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is None:
            if out:
                break
            time.sleep(0.01)
            continue
        out.append(s.payload.to_bytes())
    return out


def test_isolated_config_never_listens():
    cfg = ZenohConfig.isolated().to_zenoh()
    assert '"endpoints":[]' in cfg.get_json("listen").replace(" ", "")
    assert "false" in cfg.get_json("scouting/multicast/enabled")


def test_loopback_config_is_loopback_only():
    z = ZenohConfig.loopback(30000, 3)
    assert z.listen == ("tcp/127.0.0.1:30003",)
    assert z.connect == ("tcp/127.0.0.1:30000", "tcp/127.0.0.1:30001")
    assert not z.multicast_scouting


def test_ring_channel_drops_oldest_when_full(session):
    sub = session.declare_subscriber("t/ring", zenoh.handlers.RingChannel(4))
    pub = session.declare_publisher("t/ring")
    for k in range(10):
        pub.put(bytes([k]))
    time.sleep(0.05)
    got = _drain(sub)
    assert got == [bytes([k]) for k in (6, 7, 8, 9)]
    sub.undeclare()
    pub.undeclare()


def test_bus_round_trip_and_ring_overflow(session):
    with (
        NeighbourBus(0, 2, fleet="u1", session=session, ring_capacity=4) as a,
        NeighbourBus(1, 2, fleet="u1", session=session) as b,
    ):
        for k in range(10):
            assert b.publish(1.0 + 0.01 * k, np.array([k, 0.0, -5.0]), np.zeros(3), np.array([7.0]), force=True)
        time.sleep(0.1)
        a.poll(1.1)
        c = a.counters.links
        assert c["sent"][1] == 4 and c["delivered"][1] == 4  # the 6 oldest were dropped by the ring
        (nb,) = a.neighbours(1.1)
        assert nb.drone_id == 1 and nb.pos_ned_m[0] == 9.0 and nb.block.tolist() == [7.0]
        assert b.counters.published == 10
        b.poll(1.1)
        assert b.neighbours(1.1) == []  # its own messages are ignored
    assert a._closed and not session.is_closed()  # a shared session is left open


def test_bus_range_with_truth_and_stats_helper(session):
    link = LinkParams(range_m=50.0)
    with (
        TruthPublisher("u2", 3, session=session) as truth,
        NeighbourBus(0, 3, fleet="u2", session=session, link=link, stats_period_s=0.05) as a,
        NeighbourBus(1, 3, fleet="u2", session=session, link=link) as b,
        NeighbourBus(2, 3, fleet="u2", session=session, link=link) as c,
    ):
        pos = np.array([[0.0, 0, 0], [10.0, 0, 0], [500.0, 0, 0]])
        for k in range(5):
            t = 0.05 * k
            truth.publish(t, pos)
            for bus, p in zip((a, b, c), pos, strict=True):
                bus.publish(t, p, np.zeros(3), force=True)
        time.sleep(0.1)
        a.poll(0.3)
        assert [nb.drone_id for nb in a.neighbours(0.3)] == [1]
        assert a.counters.links["dropped_range"][2] == 5
        assert a.counters.links["delivered"][1] == 5
        # periodic stats (wall-clock period 0.05 s for drone 0) for live monitors
        sub = session.declare_subscriber("swarm/u2/drone/0/stats", zenoh.handlers.RingChannel(4))
        time.sleep(0.06)
        a.poll(0.3)
        assert json.loads(_drain(sub)[-1])["totals"]["dropped_range"] == 5
        sub.undeclare()
        # a GCS query, answered by each bus from its poll() running in the control loop
        stop = threading.Event()

        def control_loops():
            while not stop.is_set():
                for bus in (a, b, c):
                    bus.poll(0.3)
                time.sleep(0.01)

        th = threading.Thread(target=control_loops)
        th.start()
        try:
            got = collect_stats(session, "u2", 3, timeout_s=1.0)
        finally:
            stop.set()
            th.join()
        assert set(got) == {0, 1, 2}
        assert got[0]["links"]["dropped_range"][2] == 5
        assert link_matrix(got, "delivered", 3)[1, 0] == 5


def test_bus_rejects_bad_construction(session):
    with pytest.raises(ValueError):
        NeighbourBus(3, 3, session=session)
    with pytest.raises(ValueError):
        NeighbourBus(0, 3, fleet="a/b", session=session)


def test_close_own_session_idempotent():
    bus = NeighbourBus(0, 1, zenoh_config=ZenohConfig.isolated())
    bus.close()
    bus.close()
    assert bus.session.is_closed()
