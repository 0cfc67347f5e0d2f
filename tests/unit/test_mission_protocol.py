"""The mission microservice state machine (simulator/mavlink/mission_protocol.py): pymavlink
message objects in, the frames it would send out, an injected wall clock for retries/timeouts."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from simulator.mavlink.mission_protocol import PROTOCOL_TIMEOUT_S, RETRY_S, MissionService
from simulator.mavlink.telemetry import Origin
from simulator.sim import Simulation

ORIGIN = Origin(47.397742, 8.545594, 488.0)
GCS = (255, 190)
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


class Rig:
    def __init__(self, mavlink_params: bool = False) -> None:
        from simulator.mavlink import PARAM_DEFS

        self.sim = Simulation(1, extra_param_defs=PARAM_DEFS if mavlink_params else ())
        self.ap = self.sim.autopilot
        self.now = 100.0
        self.out: list[tuple[str, dict]] = []
        self.texts: list[str] = []
        self.svc = MissionService(self.ap, ORIGIN, self._emit, lambda i, sev, t: self.texts.append(t),
                                  lambda i: ORIGIN.alt_m - float(self.ap.home_ned_m[i, 2]), wall=lambda: self.now)
        self._tx = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
        self._rx = M.MAVLink(None)

    def _emit(self, i: int, cls, values: tuple) -> None:
        self.out.append((cls.msgname, dict(zip(cls.ordered_fieldnames, values, strict=True))))

    def send(self, msg) -> None:
        m = self._rx.parse_char(msg.pack(self._tx))
        self.svc.handle(0, m, self.sim.t_s)

    def take(self) -> list[tuple[str, dict]]:
        out, self.out = self.out, []
        return out


def item_int(seq: int, cmd: int = 16, frame: int = REL, p=(0.0, 1.0, 0.0, math.nan), x: int = 473978000,
             y: int = 85456000, z: float = 5.0, mt: int = 0):
    return M.MAVLink_mission_item_int_message(1, 1, seq, frame, cmd, 0, 1, *p, x, y, z, mt)


def upload(rig: Rig, items: list, mt: int = 0) -> tuple[str, dict]:
    rig.send(M.MAVLink_mission_count_message(1, 1, len(items), mt))
    for it in items:
        out = rig.take()
        assert out[-1][0] in ("MISSION_REQUEST_INT", "MISSION_ACK"), out
        if out[-1][0] == "MISSION_ACK":
            return out[-1]
        assert out[-1][1]["seq"] == it.seq
        rig.send(it)
    return rig.take()[-1]


def test_upload_download_roundtrip_and_clear():
    rig = Rig()
    items = [item_int(0), item_int(1, x=473979000), item_int(2, y=85457000, p=(2.0, 0.0, 0.0, 90.0))]
    name, ack = upload(rig, items)
    assert (name, ack["type"], ack["target_system"], ack["target_component"]) == ("MISSION_ACK", 0, *GCS)
    assert rig.ap.mission.count(0) == 3
    it0, it1 = rig.ap.mission.items[0][:2]
    assert it1.pos_ned_m[0] == pytest.approx(math.radians(1000e-7) * 6378137.0 + it0.pos_ned_m[0])
    assert it1.pos_ned_m[2] == pytest.approx(float(rig.ap.home_ned_m[0, 2]) - 5.0)
    assert rig.ap.mission.items[0][2].yaw_rad == pytest.approx(math.pi / 2) and rig.ap.mission.items[0][2].hold_s == 2
    # download: what was uploaded comes back, MISSION_ITEM_INT for REQUEST_INT, MISSION_ITEM for legacy REQUEST
    rig.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    assert rig.take() == [("MISSION_COUNT", {"target_system": 255, "target_component": 190, "count": 3,
                                              "mission_type": 0})]
    for k, it in enumerate(items):
        rig.send(M.MAVLink_mission_request_int_message(1, 1, k, 0))
        (name, got), = rig.take()
        assert name == "MISSION_ITEM_INT"
        assert (got["x"], got["y"], got["z"], got["frame"], got["command"], got["param1"]) == \
               (it.x, it.y, it.z, it.frame, it.command, it.param1)
    rig.send(M.MAVLink_mission_ack_message(1, 1, 0, 0))
    rig.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    rig.take()
    rig.send(M.MAVLink_mission_request_message(1, 1, 1, 0))  # not the next one: the download is aborted (PX4)
    assert rig.take()[-1][1]["type"] == M.MAV_MISSION_ERROR
    rig.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    rig.take()
    for k in range(2):
        rig.send(M.MAVLink_mission_request_message(1, 1, k, 0))
        (name, got), = rig.take()
    assert name == "MISSION_ITEM" and got["x"] == pytest.approx(47.3979, abs=1e-6)
    rig.send(M.MAVLink_mission_ack_message(1, 1, 0, 0))
    rig.send(M.MAVLink_mission_clear_all_message(1, 1, 0))
    assert rig.take()[-1][1]["type"] == M.MAV_MISSION_ACCEPTED
    assert rig.ap.mission.count(0) == 0 and rig.svc.items(0, 0) == []


def test_bad_item_is_rejected_with_the_right_error_and_the_old_mission_kept():
    rig = Rig()
    assert upload(rig, [item_int(0), item_int(1)])[1]["type"] == 0
    cases = [
        (item_int(1, cmd=183), M.MAV_MISSION_UNSUPPORTED),  # DO_SET_SERVO: not silently skipped
        (item_int(1, frame=M.MAV_FRAME_BODY_FRD), M.MAV_MISSION_UNSUPPORTED_FRAME),
        (item_int(1, p=(-1.0, 1.0, 0.0, 0.0)), M.MAV_MISSION_INVALID_PARAM1),
        (item_int(1, x=950000000), M.MAV_MISSION_INVALID_PARAM5_X),
        (item_int(1, z=math.inf), M.MAV_MISSION_INVALID_PARAM7),
        (item_int(1, cmd=177, frame=M.MAV_FRAME_MISSION, p=(5.0, 1.0, 0.0, 0.0)), M.MAV_MISSION_INVALID_PARAM1),
        (item_int(1, cmd=178, frame=M.MAV_FRAME_MISSION, p=(1.0, 99.0, 0.0, 0.0)), M.MAV_MISSION_INVALID_PARAM2),
    ]
    for bad, code in cases:
        name, ack = upload(rig, [item_int(0), bad, item_int(2)])
        assert (name, ack["type"]) == ("MISSION_ACK", code), bad
        assert rig.ap.mission.count(0) == 2 and len(rig.svc.items(0, 0)) == 2
    assert rig.svc.counters(0)["mission_rejected"] == len(cases)
    rig.send(M.MAVLink_mission_count_message(1, 1, 1, 7))  # no such mission type
    assert rig.take()[-1][1]["type"] == M.MAV_MISSION_UNSUPPORTED


def test_retries_out_of_sequence_duplicate_and_timeout_on_the_wall_clock():
    rig = Rig()
    rig.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
    assert rig.take()[-1][1]["seq"] == 0
    rig.svc.poll()
    assert rig.take() == []  # no retry before RETRY_S
    rig.now += RETRY_S + 0.01
    rig.svc.poll()
    assert [(n, m["seq"]) for n, m in rig.take()] == [("MISSION_REQUEST_INT", 0)]
    rig.send(item_int(1))  # out of sequence: ignored, no answer
    assert rig.take() == []
    rig.send(item_int(0))
    assert rig.take()[-1][1]["seq"] == 1
    rig.send(item_int(1))
    assert rig.take()[-1] == ("MISSION_ACK", {"target_system": 255, "target_component": 190, "type": 0,
                                              "mission_type": 0})
    rig.send(item_int(1))  # our ACK was lost: the last item again -> the ACK again
    assert rig.take()[-1][1]["type"] == 0
    # a transfer that goes silent: re-requested every RETRY_S, cancelled after PROTOCOL_TIMEOUT_S
    rig.send(M.MAVLink_mission_count_message(1, 1, 3, 0))
    rig.take()
    requests = 0
    for _ in range(int(PROTOCOL_TIMEOUT_S / RETRY_S) + 3):
        rig.now += RETRY_S + 0.01
        rig.svc.poll()
        out = rig.take()
        requests += sum(n == "MISSION_REQUEST_INT" for n, _ in out)
        if any(n == "MISSION_ACK" for n, _ in out):
            assert out[-1][1]["type"] == M.MAV_MISSION_OPERATION_CANCELLED
            break
    else:
        pytest.fail("the silent upload never timed out")
    assert 7 <= requests <= 10
    assert rig.ap.mission.count(0) == 2 and any("timeout" in t for t in rig.texts)


def test_legacy_float_upload_switches_to_mission_request():
    rig = Rig()
    rig.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
    rig.take()
    rig.send(M.MAVLink_mission_item_message(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, 16, 0, 1, 0, 1, 0, 0,
                                            47.3979, 8.5456, 5.0, 0))
    (name, req), = rig.take()
    assert name == "MISSION_REQUEST" and req["seq"] == 1
    rig.send(M.MAVLink_mission_item_message(1, 1, 1, M.MAV_FRAME_MISSION, 20, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0))
    assert rig.take()[-1][1]["type"] == 0
    assert abs(rig.svc.items(0, 0)[0].x - 473979000) < 10  # float32 lat of MISSION_ITEM: ~1e-6 deg


def test_fence_upload_builds_polygon_and_circle():
    rig = Rig()
    lat0, lon0 = 473977420, 85455940
    d = 900  # ~10 m in degE7 latitude
    poly = [item_int(k, cmd=5001, frame=M.MAV_FRAME_GLOBAL_INT, p=(4.0, 0, 0, 0), x=lat0 + dx, y=lon0 + dy, z=0.0,
                     mt=1) for k, (dx, dy) in enumerate([(-d, -d), (d, -d), (d, d), (-d, d)])]
    circle = item_int(4, cmd=5004, frame=M.MAV_FRAME_GLOBAL_INT, p=(2.0, 0, 0, 0), x=lat0, y=lon0, z=0.0, mt=1)
    assert upload(rig, [*poly, circle], mt=1)[1]["type"] == 0
    f = rig.ap.geofence.fences[0]
    assert len(f.polygons) == 1 and len(f.circles) == 1 and not f.circles[0].inclusion
    assert f.allowed([[5.0, 0.0], [0.0, 0.0], [20.0, 0.0]]).tolist() == [True, False, False]
    bad = [item_int(k, cmd=5001, frame=M.MAV_FRAME_GLOBAL_INT, p=(2.0, 0, 0, 0), mt=1) for k in range(2)]
    assert upload(rig, bad, mt=1)[1]["type"] == M.MAV_MISSION_INVALID_PARAM1
    assert len(rig.ap.geofence.fences[0].polygons) == 1  # the old fence kept


def test_mission_current_streams_at_1hz_and_on_change_and_commands():
    rig = Rig()
    upload(rig, [item_int(0), item_int(1)])
    for k in range(100):  # 2 s of sim time at 50 Hz
        rig.svc.send_due(k * 0.02)
    cur = [m for n, m in rig.take() if n == "MISSION_CURRENT"]
    assert len(cur) == 2 and cur[0]["total"] == 2 and cur[0]["mission_state"] == 2  # NOT_STARTED
    rig.send(M.MAVLink_mission_set_current_message(1, 1, 1))
    (name, m), = rig.take()
    assert name == "MISSION_CURRENT" and m["seq"] == 1
    assert rig.svc.command(0, 224, (5.0, 0, 0, 0, 0, 0, 0))[0] == M.MAV_RESULT_DENIED
    assert rig.svc.command(0, 300, (0.0, 0.0, 0, 0, 0, 0, 0))[0] == M.MAV_RESULT_ACCEPTED
    assert rig.ap.armed[0] and rig.ap.mission.current[0] == 0


def _mission_flight_frames(quiet_check: bool) -> list[tuple[float, str, dict]]:
    """MISSION_CURRENT / MISSION_ITEM_REACHED of a short mission flight, send_due offered at 250 Hz."""
    rig = Rig(mavlink_params=True)  # SR_MIS_CURRENT
    if not quiet_check:
        rig.svc._status_key = lambda: None  # every call takes the full pass
    upload(rig, [item_int(0, z=3.0), item_int(1, x=473978200, z=3.0)])
    out: list[tuple[float, str, dict]] = []
    for k in range(2500):  # 10 s of sim time
        if k == 50:
            assert rig.svc.command(0, 300, (0.0, 0.0, 0, 0, 0, 0, 0))[0] == M.MAV_RESULT_ACCEPTED
        if k == 1500:
            rig.ap.set_param(0, "SR_MIS_CURRENT", 5.0)
        rig.sim.step()
        rig.sim.step()
        rig.svc.send_due(rig.sim.t_s)
        out += [(rig.sim.t_s, n, m) for n, m in rig.take()]
    return out


def test_send_due_quiet_check_sends_exactly_what_the_full_pass_sends():
    fast, full = _mission_flight_frames(True), _mission_flight_frames(False)
    names = [n for _, n, _ in fast]
    assert "MISSION_ITEM_REACHED" in names and names.count("MISSION_CURRENT") > 12  # 1 Hz, then 5 Hz, changes
    assert fast == full
