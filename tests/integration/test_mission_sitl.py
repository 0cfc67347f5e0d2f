"""Missions and geofence over real UDP: a pymavlink GCS uploads, downloads, flies and clears a
mission and a fence on one real `sitl run` (module-scoped, shared by the tests, in order)."""

from __future__ import annotations

import math
import time

import pytest

from tests.integration.conftest import Procs, child_env, port_block, start_sitl
from tests.integration.mavclient import Gcs

pytestmark = pytest.mark.integration

M_PER_DEG_LAT = 6378137.0 * math.pi / 180.0
REL = 6  # MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    base = port_block(61)
    procs = Procs(tmp_path_factory.mktemp("mission"), child_env())
    gcs = None
    try:
        start_sitl(procs, base, 1, "--no-truth", "--speed", "2", "--param", "GF_ACTION=2")
        gcs = Gcs(base, 1)
        gcs.hello()
        gcs.wait(lambda c: "GLOBAL_POSITION_INT" in c.last, 10, "GLOBAL_POSITION_INT")
        gp = gcs.last["GLOBAL_POSITION_INT"]
        yield gcs, (gp.lat, gp.lon)
    finally:
        if gcs is not None:
            gcs.close()
        procs.stop_all()


def offset(home: tuple[int, int], north_m: float, east_m: float) -> tuple[int, int]:
    lat, lon = home
    return (lat + round(north_m / M_PER_DEG_LAT * 1e7),
            lon + round(east_m / (M_PER_DEG_LAT * math.cos(math.radians(lat / 1e7))) * 1e7))


def recv(g: Gcs, types: list[str], timeout_s: float = 3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = g.conn.recv_match(type=types, blocking=True, timeout=0.2)
        if m is not None and m.get_srcSystem() == 1:
            if m.get_type() == "STATUSTEXT":
                g.texts.append(m.text)
                if m.get_type() not in types:
                    continue
            return m
    raise AssertionError(f"no {types} within {timeout_s} s")


def upload(g: Gcs, items: list[tuple], mission_type: int = 0) -> int:
    """items: (frame, command, p1, p2, p3, p4, x, y, z); returns the MISSION_ACK type."""
    g.conn.mav.mission_count_send(1, 1, len(items), mission_type)
    while True:
        m = recv(g, ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"])
        if m.get_type() == "MISSION_ACK":
            return m.type
        frame, cmd, p1, p2, p3, p4, x, y, z = items[m.seq]
        g.conn.mav.mission_item_int_send(1, 1, m.seq, frame, cmd, 0, 1, p1, p2, p3, p4, x, y, z, mission_type)


def download(g: Gcs, mission_type: int = 0) -> list:
    g.conn.mav.mission_request_list_send(1, 1, mission_type)
    count = recv(g, ["MISSION_COUNT"]).count
    out = []
    for s in range(count):
        g.conn.mav.mission_request_int_send(1, 1, s, mission_type)
        out.append(recv(g, ["MISSION_ITEM_INT"]))
    g.conn.mav.mission_ack_send(1, 1, 0, mission_type)
    return out


def test_upload_download_fly_and_see_each_item_reached(rig):
    g, home = rig
    wps = [(9.0, 0.0), (9.0, 9.0), (0.0, 9.0)]
    items = [(REL, 16, 0.0, 1.0, 0.0, math.nan, *offset(home, n, e), 5.0) for n, e in wps]
    fence = [(5, 5003, 30.0, 0.0, 0.0, 0.0, *home, 0.0)]  # a 30 m inclusion circle around home (GLOBAL_INT)
    assert upload(g, items) == 0
    assert upload(g, fence, mission_type=1) == 0
    got = download(g)
    assert [(m.frame, m.command, m.x, m.y, m.z, m.param2) for m in got] == \
           [(it[0], it[1], it[6], it[7], it[8], it[3]) for it in items]
    assert [(m.command, m.param1, m.x, m.y) for m in download(g, 1)] == [(5003, 30.0, *home)]
    g.conn.mav.command_long_send(1, 1, 300, 0, 0, 0, 0, 0, 0, 0, 0)  # MISSION_START: arms and flies (PX4)
    assert recv(g, ["COMMAND_ACK"]).result == 0
    reached, currents = [], []
    deadline = time.monotonic() + 25
    while time.monotonic() < deadline and len(reached) < 3:
        m = recv(g, ["MISSION_ITEM_REACHED", "MISSION_CURRENT"], 25)
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        elif not currents or currents[-1] != m.seq:
            currents.append(m.seq)
    assert reached == [0, 1, 2]
    assert currents == [0, 1, 2]
    m = recv(g, ["MISSION_CURRENT"])
    assert (m.seq, m.total, m.mission_state) == (2, 3, 5)  # MISSION_STATE_COMPLETE
    g.last.pop("HEARTBEAT")
    g.wait(lambda c: "HEARTBEAT" in c.last, 3, "a fresh HEARTBEAT")
    assert g.mode_name() == "MISSION"  # MIS_END_ACT 0: hovers in AUTO.MISSION after the last item, as PX4


def test_fence_breach_holds_once_with_a_statustext_then_clear(rig):
    g, home = rig
    # a new mission that leaves the 30 m circle; GF_ACTION 2: HOLD
    assert upload(g, [(REL, 16, 0.0, 1.0, 0.0, math.nan, *offset(home, 0.0, 45.0), 5.0)]) == 0
    g.conn.mav.command_long_send(1, 1, 300, 0, 0, 0, 0, 0, 0, 0, 0)
    assert recv(g, ["COMMAND_ACK"]).result == 0
    g.texts.clear()
    g.wait(lambda c: any(t.startswith("Geofence breach") for t in c.texts), 20, "a geofence STATUSTEXT")
    g.wait(lambda c: c.mode_name() == "LOITER", 3, "HOLD after the breach")
    g.pump(1.0)
    breaches = [t for t in g.texts if t.startswith("Geofence breach")]
    assert breaches == ["Geofence breach 1: outside fence, holding"]
    lp = g.last["LOCAL_POSITION_NED"]
    assert 29.0 < math.hypot(lp.x, lp.y) < 36.0
    # clear everything: both lists empty
    g.conn.mav.mission_clear_all_send(1, 1, 255)
    assert recv(g, ["MISSION_ACK"]).type == 0
    assert download(g) == [] and download(g, 1) == []
    assert g.command(21) == 0  # land
