"""fleet/presence.py and fleet/bus/host_bus.py late_peers: how a companion host notices it was away
and rejoins its fleet (pure state machines on made-up wall and sim times)."""

from __future__ import annotations

from fleet.bus.host_bus import late_peers
from fleet.presence import AwayWatch, BusWatch


def test_away_watch_reports_a_gap_between_beats_once() -> None:
    w = AwayWatch(gap_s=2.0)
    assert w.beat(100.0) is None  # the first beat has nothing before it
    assert w.beat(100.5) is None
    assert w.beat(112.5) == 12.0  # SIGSTOP for ~12 s
    assert w.beat(112.6) is None
    w.reset(130.0)  # a deliberate long wait
    assert w.beat(130.1) is None


def test_bus_watch_lost_reopen_back_and_give_up() -> None:
    b = BusWatch(silent_s=2.0, reopen_s=3.0, loss_s=30.0)
    assert b.check(10.0, None, 10.0) is None  # never heard: nothing to miss
    assert b.check(10.0, 9.0, 10.0) is None
    # silent on Zenoh, but its MAVLink telemetry stale too: the simulator itself is quiet, not the bus
    assert b.check(12.0, 9.0, 10.0) is None
    ev = b.check(12.0, 9.0, 11.9)
    assert ev is not None and ev.kind == "lost" and ev.silent_s == 3.0 and b.lost
    assert b.check(13.0, 9.0, 12.9) is None  # Zenoh's own reconnect gets its chance first
    ev = b.check(15.0, 9.0, 14.9)
    assert ev is not None and ev.kind == "reopen"
    assert b.check(16.0, 9.0, 15.9) is None
    ev = b.check(17.0, 16.5, 16.9)  # heard again
    assert ev is not None and ev.kind == "back" and ev.silent_s == 8.0 and not b.lost
    assert b.check(40.0, 36.0, 39.9).kind == "lost"  # type: ignore[union-attr]
    ev = b.check(66.1, 36.0, 66.0)
    assert ev is not None and ev.kind == "give_up" and ev.silent_s >= 30.0


def test_a_stale_mark_does_not_bring_a_detached_peer_back() -> None:
    """The host layer of the wedge: a peer detached at mark 26.86 that comes back marking its own
    stale ticks (26.88, ...) must not be waited for at a tick that needs 100.0: it would cost the
    peer wait at every tick. It is waited for again once it marks a new tick within rejoin_s."""
    detached = {4: 26.86}
    never_absent = lambda host: False  # noqa: E731
    assert late_peers({4: 26.88, 8: 100.0}, detached, 100.0, 0.04, never_absent) == []
    assert detached == {4: 26.86}
    assert late_peers({4: 99.96, 8: 100.0}, detached, 100.0, 0.04, never_absent) == [4]  # caught up
    assert detached == {}
    assert late_peers({4: 100.0, 8: 100.0}, detached, 100.0, 0.04, never_absent) == []


def test_a_detached_peer_two_ticks_behind_needs_a_new_mark() -> None:
    """Detached at its mark 216.22 while this host waited for 216.24: at the next tick (needs 216.26)
    the same mark is within the rejoin window but not new, so it is not waited for again."""
    detached = {4: 216.22}
    assert late_peers({4: 216.22}, detached, 216.26, 0.04, lambda host: False) == []
    assert detached == {4: 216.22}


def test_a_peer_the_simulator_does_not_wait_for_is_detached_at_once() -> None:
    detached: dict[int, float] = {}
    absent = {4}.__contains__
    assert late_peers({4: 50.0, 8: 50.0}, detached, 50.02, 0.04, absent) == [8]
    assert detached == {4: 50.0}
    assert late_peers({4: 50.04, 8: 50.04}, detached, 50.04, 0.04, absent) == []  # marked again: waited for
