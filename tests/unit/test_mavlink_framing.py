"""Framing, builders and parameter encoding without sockets."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from simulator.autopilot.api import LandedState, SnapshotRows, VehicleSnapshot
from simulator.autopilot.modes import FlightMode, encode
from simulator.autopilot.params import ParamDef, ParamStore
from simulator.mavlink.framing import Encoder, FrameFilter, Parser
from simulator.mavlink.params_protocol import COUNTER_PARAMS, ParamTable, decode_set_value
from simulator.mavlink.telemetry import MSG_CLASS, STATE_BUILDERS, Origin, StateBatch, sensor_payloads
from simulator.mavlink.transport import expand_output
from simulator.sensors.noise import SensorModel


def snap(i: int = 0) -> VehicleSnapshot:
    return VehicleSnapshot(
        index=i, t_s=1.5, armed=True, mode=FlightMode.OFFBOARD, custom_mode=encode(FlightMode.OFFBOARD),
        landed_state=LandedState.IN_AIR,
        crashed=False, pos_ned_m=(100.0, -50.0, -10.0), vel_ned_mps=(1.0, 1.0, -0.5),
        quat_wxyz=(math.cos(0.25), 0.0, 0.0, math.sin(0.25)), omega_body_radps=(0.01, 0.02, 0.03),
        specific_force_body_mps2=(0.0, 0.0, -9.81), home_ned_m=(0.0, 0.0, 0.0), thrust_01=0.55,
        battery_voltage_v=15.9, battery_current_a=12.3, battery_remaining_pct=64.0, battery_consumed_mah=800.0,
        setpoint_age_s=0.01, prearm_ok=True, extra={},
    )


def _targets() -> dict[str, np.ndarray]:
    """Setpoint-echo columns in Autopilot.target_rows' layout (a drone flying a velocity setpoint with a
    yaw), so the POSITION_TARGET_* / ATTITUDE_TARGET builders have data."""
    nan3 = np.full((1, 3), np.nan)
    return {"pos_ctl": np.array([True]), "pos": nan3, "vel": np.array([[1.0, -2.0, 0.5]]), "acc": nan3,
            "yaw": np.array([0.5]), "yaw_rate": np.array([np.nan]),
            "q_wxyz": np.array([[math.cos(0.25), 0.0, 0.0, math.sin(0.25)]]), "rates_radps": np.zeros((1, 3)),
            "thrust_01": np.array([0.55]), "att_type_mask": np.array([7])}


def batch() -> StateBatch:
    std = np.zeros((1, 6))
    rows = SnapshotRows.from_snapshots([snap()])
    rows.targets = _targets
    return StateBatch(1.5, np.array([0]), rows, SensorModel(1), std, Origin(47.0, 8.0, 400.0), 1.7e9)


@pytest.mark.parametrize("msg_id", sorted(STATE_BUILDERS))
def test_fast_pack_matches_pymavlink(msg_id):
    b = batch()
    mav = Parser(None, 3, 1)
    frame = Encoder(mav).pack(MSG_CLASS[msg_id], STATE_BUILDERS[msg_id](b, 0))
    rx = M.MAVLink(None)
    m = rx.parse_char(frame)
    assert m is not None and m.get_msgId() == msg_id and m.get_srcSystem() == 3
    ref = M.MAVLink(None, 3, 1)
    assert m.pack(ref) == frame  # byte-identical to pymavlink's own packing


def test_builder_values_zero_noise():
    b = batch()
    lp = STATE_BUILDERS[M.MAVLINK_MSG_ID_LOCAL_POSITION_NED](b, 0)
    assert lp == (1500, 100.0, -50.0, -10.0, 1.0, 1.0, -0.5)
    att = STATE_BUILDERS[M.MAVLINK_MSG_ID_ATTITUDE](b, 0)
    assert att[3] == pytest.approx(0.5) and att[1] == pytest.approx(0.0)
    gp = STATE_BUILDERS[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT](b, 0)
    assert gp[1] == round((47.0 + math.degrees(100.0 / 6378137.0)) * 1e7)
    assert gp[3] == 410000 and gp[4] == 10000 and gp[8] == round(math.degrees(0.5) * 100)
    hb = STATE_BUILDERS[M.MAVLINK_MSG_ID_HEARTBEAT](b, 0)
    assert hb[0] == encode(FlightMode.OFFBOARD) and hb[3] & M.MAV_MODE_FLAG_SAFETY_ARMED and hb[4] == M.MAV_STATE_ACTIVE


def test_signed_frames_verify_and_wrong_key_fails():
    key = bytes(range(32))
    enc = Encoder(Parser(None, 1, 1), key)
    frames = [enc.pack(M.MAVLink_heartbeat_message, (0, 2, 12, 1, 3, 3)) for _ in range(3)]
    good = Parser(None)
    good.signing.secret_key = key
    for f in frames:
        m = good.parse_char(f)
        assert m is not None and m.get_signed()
    bad = Parser(None)
    bad.robust_parsing = True
    bad.signing.secret_key = bytes(32)
    bad.signing.allow_unsigned_callback = lambda mav, mid: False
    m = bad.parse_char(frames[0])
    assert m.get_type() == "BAD_DATA" and "signature" in m.reason
    # a forged frame with a far-future timestamp must not lock out the real stream
    forged = bytearray(frames[1])
    forged[-12:-6] = (2**47).to_bytes(6, "little")
    good2 = Parser(None)
    good2.robust_parsing = True
    good2.signing.secret_key = key
    assert good2.parse_char(bytes(forged)).get_type() == "BAD_DATA"
    assert good2.parse_char(frames[2]).get_signed()


def test_param_int_bytewise_and_decode():
    store = ParamStore([ParamDef("A_FLOAT", 1.5, 0, 10), ParamDef("B_INT", -3, -10, 10, is_int=True)])
    t = ParamTable(store, {"rx_frames": 7})
    v, count, idx, pid, ptype = struct.unpack("<iHH16sB", t.payload(1))
    assert (v, count, idx, ptype) == (-3, 2 + len(COUNTER_PARAMS), 1, M.MAV_PARAM_TYPE_INT32)
    assert pid.rstrip(b"\0") == b"B_INT"
    f = struct.unpack("<fHH16sB", t.payload(0))
    assert f[0] == 1.5 and f[4] == M.MAV_PARAM_TYPE_REAL32
    assert struct.unpack("<i", t.payload(t.index["LNK_RX_FRAMES"])[:4])[0] == 7
    assert decode_set_value(struct.pack("<i", -5), M.MAV_PARAM_TYPE_INT32) == -5.0
    assert decode_set_value(struct.pack("<f", 2.5), M.MAV_PARAM_TYPE_REAL32) == 2.5
    with pytest.raises(ValueError):
        decode_set_value(b"\0\0\0\0", M.MAV_PARAM_TYPE_REAL64)


def test_expand_output_and_sensor_validation():
    assert expand_output("127.0.0.1:14550", 3) == ("127.0.0.1", 14550)
    assert expand_output("127.0.0.1:{15000+i}", 3) == ("127.0.0.1", 15003)
    assert expand_output("10.0.0.2:{14600+sysid}", 0) == ("10.0.0.2", 14601)
    with pytest.raises(ValueError):
        expand_output("nohost", 0)
    o = Origin(47.0, 8.0, 400.0)
    with pytest.raises(ValueError):
        sensor_payloads("leader", np.zeros(4), 0.0, o, None)
    with pytest.raises(ValueError):
        sensor_payloads("next_ring", np.full(8, np.inf), 0.0, o, None)
    (cls, vals), = sensor_payloads("next_ring", np.array([3.0, 4.0, 0, 1, 0, 0, 0, 0.8]), 0.0, o, [0.0, 0.0, 0.0])
    assert cls is M.MAVLink_landing_target_message and vals[3] == pytest.approx(5.0)


def _frames_of_mixed_datagram() -> tuple[bytes, list]:
    """A datagram as the simulator sends one: hot and other frames, a bad CRC, a signed frame, garbage."""
    tx = Parser(None, 3, 1)
    lpn = tx.local_position_ned_encode(1234, 1.5, -2.0, -10.0, 0.1, 0.0, -0.2).pack(tx)
    aq = tx.attitude_quaternion_encode(1234, 0.9, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0).pack(tx)  # zero-truncated
    hb = tx.heartbeat_encode(2, 12, 0, 0, 4).pack(tx)
    bad = bytearray(tx.local_position_ned_encode(1, 9.0, 9.0, 9.0, 0, 0, 0).pack(tx))
    bad[-1] ^= 0xFF
    signer = Parser(None, 3, 1)
    signer.signing.secret_key, signer.signing.sign_outgoing = bytes(32), True
    signed = signer.local_position_ned_encode(7, 7.0, 7.0, 7.0, 0, 0, 0).pack(signer)
    return bytes(lpn + hb + aq + bad + signed + b"\x01\x02garbage"), [lpn, aq, hb, bytes(bad), signed]


def test_frame_filter_decodes_hot_frames_like_pymavlink_and_leaves_the_rest_in_order():
    data, (lpn, aq, hb, bad, signed) = _frames_of_mixed_datagram()
    filt = FrameFilter((M.MAVLink_local_position_ned_message, M.MAVLink_attitude_quaternion_message))
    items = filt.split(data)
    assert [it if isinstance(it, bytes) else it[:3] for it in items] == [
        (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 3, 1), hb, (M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 3, 1),
        bad + signed + b"\x01\x02garbage"]  # the sender's order, nothing dropped
    rx = Parser(None, 1, 1)
    ref_lpn, ref_aq = rx.parse_buffer(lpn)[0], rx.parse_buffer(aq)[0]
    assert items[0][3] == tuple(getattr(ref_lpn, k) for k in ref_lpn.ordered_fieldnames)
    assert items[2][3][:8] == tuple(getattr(ref_aq, k) for k in ref_aq.ordered_fieldnames[:8])


def test_frame_filter_skips_ignored_types_unparsed():
    tx = Parser(None, 3, 1)
    att = tx.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(tx)
    lpn = tx.local_position_ned_encode(1, 1.0, 2.0, 3.0, 0, 0, 0).pack(tx)
    filt = FrameFilter((M.MAVLink_local_position_ned_message,), ignore=frozenset({M.MAVLINK_MSG_ID_ATTITUDE}))
    items = filt.split(att + lpn + att)
    assert len(items) == 1 and items[0][0] == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED and filt.ignored == 2


@pytest.mark.parametrize("cut", [1, 5, 11, 20])
def test_frame_filter_never_decodes_a_truncated_frame(cut):
    tx = Parser(None, 3, 1)
    frame = tx.local_position_ned_encode(1, 1.0, 2.0, 3.0, 0, 0, 0).pack(tx)
    filt = FrameFilter((M.MAVLink_local_position_ned_message,))
    assert filt.split(frame[:-cut]) == [frame[:-cut]]


def test_origin_to_ned_inverts_to_global_within_its_rounding() -> None:
    o = Origin(47.397742, 8.545594, 488.0)
    ned = np.array([[120.5, -33.25, -20.0], [0.0, 0.0, 0.0], [-1500.0, 2500.0, 3.5]])
    lat, lon, alt = o.to_global(ned)
    back = o.to_ned(lat / 1e7, lon / 1e7, alt)
    # degE7 rounds to 5e-8 deg: 5.6 mm north, 3.8 mm east at this latitude
    assert np.all(np.abs(back - ned)[:, :2] < 6e-3)
    np.testing.assert_allclose(back[:, 2], ned[:, 2], atol=1e-9)
    np.testing.assert_allclose(o.to_ned(o.lat_deg, o.lon_deg, o.alt_m), [[0.0, 0.0, 0.0]], atol=1e-9)


def test_frame_filter_single_is_split_of_a_one_frame_datagram():
    """`single` decodes exactly what `split` decodes when the datagram is one wanted frame, and
    refuses everything else: other types, two frames, bad CRCs, signed, truncated, garbage."""
    import random

    sat = M.MAVLink_set_attitude_target_message
    filt = FrameFilter((sat,))
    tx = Parser(None, 255, 190)
    rng = random.Random(4)
    cases = []
    for k in range(300):
        q = [rng.uniform(-1, 1) for _ in range(4)] if k % 5 else [0.0, 0.0, 0.0, 0.0]  # zero tail: truncated
        f = tx.set_attitude_target_encode(k, 1 + k % 3, 1, k % 8, q, 0.0, 0.0, 0.0, 0.0 if k % 7 == 0 else 0.5)
        frame = bytes(f.pack(tx))
        cases += [frame, frame + frame, frame[:-1], frame[:-1] + bytes((frame[-1] ^ 1,)),
                  bytes(tx.heartbeat_encode(2, 12, 0, 0, 4).pack(tx)), frame[:7] + b"\x00" + frame[8:]]
    signer = Parser(None, 3, 1)
    signer.signing.secret_key, signer.signing.sign_outgoing = bytes(32), True
    cases += [bytes(signer.set_attitude_target_encode(1, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5).pack(signer)),
              b"", b"\xfd", bytes(40)]
    n_single = 0
    for data in cases:
        items = filt.split(data)
        want = items[0] if len(items) == 1 and not isinstance(items[0], bytes) else None
        assert filt.single(data) == want, data
        n_single += want is not None
    assert n_single == 300
