"""The GCS mission-protocol state machines (gcs/mission_transfer.py) against a scripted drone peer.

The peer is pure logic written here from the protocol description (mavlink.io Mission Protocol):
it answers with real pymavlink message objects and can drop, repeat, use the legacy requests or
refuse an item, so every branch of the client is driven without sockets.
"""

from __future__ import annotations

import math
from pathlib import Path

from gcs.link import GCS_COMPID, GCS_SYSID, M
from gcs.mission_transfer import Clear, Download, Upload, result_name
from gcs.plan import FENCE, MISSION, load_plan

PLAN = Path(__file__).resolve().parents[2] / "scenarios" / "plans" / "square_speed.plan"


class Peer:
    """A drone's mission side: stores lists per type; `drop` drops the k-th incoming messages."""

    def __init__(self, legacy: bool = False, refuse_seq: int | None = None, drop: set[int] = frozenset()) -> None:
        self.store: dict[int, list] = {0: [], 1: [], 2: []}
        self.legacy, self.refuse_seq, self.drop = legacy, refuse_seq, set(drop)
        self.rx = 0
        self.incoming: list = []
        self.expect = 0
        self.count = 0
        self.mtype = 0

    def handle(self, msg) -> list:
        self.rx += 1
        if self.rx in self.drop:
            return []
        t = msg.get_type()
        self.incoming.append(t)
        if t == "MISSION_COUNT":
            self.count, self.mtype, self.expect = msg.count, msg.mission_type, 0
            self.store[self.mtype] = []
            if msg.count == 0:
                return [self._ack(M.MAV_MISSION_ACCEPTED)]
            return [self._req(0)]
        if t == "MISSION_ITEM_INT":
            if msg.seq != self.expect:
                return [self._req(self.expect)]  # a repeat: ask again for what we need
            if msg.seq == self.refuse_seq:
                return [self._ack(M.MAV_MISSION_UNSUPPORTED)]
            self.store[self.mtype].append(msg)
            self.expect += 1
            if self.expect == self.count:
                return [self._ack(M.MAV_MISSION_ACCEPTED)]
            return [self._req(self.expect)]
        if t == "MISSION_REQUEST_LIST":
            self.mtype = msg.mission_type
            return [M.MAVLink_mission_count_message(GCS_SYSID, GCS_COMPID, len(self.store[self.mtype]), self.mtype)]
        if t == "MISSION_REQUEST_INT":
            it = self.store[msg.mission_type][msg.seq]
            return [M.MAVLink_mission_item_int_message(GCS_SYSID, GCS_COMPID, it.seq, it.frame, it.command,
                                                       it.current, it.autocontinue, it.param1, it.param2,
                                                       it.param3, it.param4, it.x, it.y, it.z, msg.mission_type)]
        if t == "MISSION_CLEAR_ALL":
            self.store[msg.mission_type] = []
            return [self._ack(M.MAV_MISSION_ACCEPTED, msg.mission_type)]
        return []

    def _req(self, seq: int):
        cls = M.MAVLink_mission_request_message if self.legacy else M.MAVLink_mission_request_int_message
        return cls(GCS_SYSID, GCS_COMPID, seq, self.mtype)

    def _ack(self, code: int, mtype: int | None = None):
        return M.MAVLink_mission_ack_message(GCS_SYSID, GCS_COMPID, code, self.mtype if mtype is None else mtype)


def run(machine, peer: Peer, max_steps: int = 500, dt_s: float = 0.3) -> int:
    """Exchange messages until the machine is done; time advances dt_s when nothing is in flight."""
    now = 0.0
    out = machine.start(now)
    steps = 0
    while not machine.done and steps < max_steps:
        steps += 1
        replies = [r for m in out for r in peer.handle(m)]
        out = [o for r in replies for o in machine.on_message(r, now)]
        if not out and not machine.done:
            now += dt_s
            out = machine.on_time(now)
    for m in out:  # what the machine sent as it finished (a download's MISSION_ACK)
        peer.handle(m)
    return steps


def _items():
    return load_plan(PLAN).mission


def test_upload_then_download_round_trip() -> None:
    peer = Peer()
    up = Upload(1, _items(), MISSION)
    run(up, peer)
    assert up.result.ok and up.result.status == "ACCEPTED"
    assert [m.seq for m in peer.store[MISSION]] == list(range(len(_items())))
    dn = Download(1, MISSION)
    run(dn, peer)
    assert dn.result.ok
    got, want = dn.result.items, _items()
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        assert a[:8] == b[:8] and a[9:] == b[9:]
        assert (math.isnan(a.param4) and math.isnan(b.param4)) or a.param4 == b.param4
    assert peer.incoming[-1] == "MISSION_ACK"  # the download is acknowledged


def test_upload_fence_and_legacy_requests() -> None:
    fence = load_plan(PLAN).fence
    peer = Peer(legacy=True)
    up = Upload(1, fence, FENCE)
    run(up, peer)
    assert up.result.ok and len(peer.store[FENCE]) == len(fence)
    assert all(m.mission_type == FENCE for m in peer.store[FENCE])


def test_upload_retries_after_lost_messages() -> None:
    peer = Peer(drop={1, 3})  # the first MISSION_COUNT and the second item are lost
    up = Upload(1, _items(), MISSION)
    run(up, peer)
    assert up.result.ok and len(peer.store[MISSION]) == len(_items())
    assert peer.incoming.count("MISSION_COUNT") == 1


def test_upload_refused_item_is_named() -> None:
    up = Upload(1, _items(), MISSION)
    run(up, Peer(refuse_seq=2))
    assert not up.result.ok and up.result.status == "UNSUPPORTED"
    assert "MAV_MISSION_UNSUPPORTED" in up.result.reason and "seq 2" in up.result.reason


def test_timeout_when_peer_silent() -> None:
    class Silent(Peer):
        def handle(self, msg) -> list:
            self.incoming.append(msg.get_type())
            return []

    peer = Silent()
    up = Upload(1, _items(), MISSION, timeout_s=0.25, retries=3)
    run(up, peer)
    assert not up.result.ok and up.result.status == "TIMEOUT" and "no MISSION_REQUEST" in up.result.reason
    assert peer.incoming == ["MISSION_COUNT"] * 4  # the first + 3 retries
    dn = Download(1, MISSION, timeout_s=0.25, retries=2)
    run(dn, Silent())
    assert dn.result.status == "TIMEOUT" and "no MISSION_COUNT" in dn.result.reason


def test_other_mission_type_and_target_ignored() -> None:
    up = Upload(1, _items(), MISSION)
    up.start(0.0)
    other = M.MAVLink_mission_request_int_message(GCS_SYSID, GCS_COMPID, 0, FENCE)
    assert up.on_message(other, 0.0) == []
    not_us = M.MAVLink_mission_request_int_message(42, GCS_COMPID, 0, MISSION)
    assert up.on_message(not_us, 0.0) == []
    beyond = M.MAVLink_mission_request_int_message(GCS_SYSID, GCS_COMPID, 99, MISSION)
    assert up.on_message(beyond, 0.0) == []
    ok = M.MAVLink_mission_request_int_message(GCS_SYSID, GCS_COMPID, 0, MISSION)
    assert [m.get_type() for m in up.on_message(ok, 0.0)] == ["MISSION_ITEM_INT"]


def test_early_accept_is_incomplete() -> None:
    up = Upload(1, _items(), MISSION)
    up.start(0.0)
    up.on_message(M.MAVLink_mission_ack_message(GCS_SYSID, GCS_COMPID, M.MAV_MISSION_ACCEPTED, MISSION), 0.0)
    assert not up.result.ok and up.result.status == "INCOMPLETE"


def test_clear_and_empty_download() -> None:
    peer = Peer()
    run(Upload(1, _items(), MISSION), peer)
    cl = Clear(1, MISSION)
    run(cl, peer)
    assert cl.result.ok and peer.store[MISSION] == []
    dn = Download(1, MISSION)
    run(dn, peer)
    assert dn.result.ok and dn.result.items == []


def test_legacy_mission_item_converted() -> None:
    dn = Download(1, MISSION)
    dn.start(0.0)
    dn.on_message(M.MAVLink_mission_count_message(GCS_SYSID, GCS_COMPID, 1, MISSION), 0.0)
    item = M.MAVLink_mission_item_message(GCS_SYSID, GCS_COMPID, 0, 3, 16, 0, 1, 0, 0, 0, math.nan,
                                          47.3978139, 8.545594, 5.0, MISSION)
    out = dn.on_message(item, 0.0)
    assert [m.get_type() for m in out] == ["MISSION_ACK"]
    it = dn.result.items[0]
    assert abs(it.x - 473978139) <= 1 and abs(it.y - 85455940) <= 1 and it.z == 5.0
    assert result_name(3) == "MAV_MISSION_UNSUPPORTED"
