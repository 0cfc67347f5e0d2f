"""SET_POSITION_TARGET_* decoding (simulator/mavlink/position_target.py): type_mask -> NaN fields,
frames, PX4's refusals; the echo type_mask; the rate-limited refusal notices."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from simulator.mavlink import position_target as pt
from simulator.mavlink.telemetry import Origin

NAN = math.nan
POS_ONLY = 0b110111111000  # 3576 (MAVSDK set_position_ned uses yaw too: 2552)
VEL_ONLY = 0b110111000111  # 3527
POS_VEL = 0b110111000000
ACC_ONLY = 0b110000111111
HERE = (10.0, 20.0, -5.0)


def local(frame, mask, yaw_now=0.0, xyz=(1.0, 2.0, -3.0), v=(0.5, -0.5, 0.1), a=(0.2, 0.3, 0.4), yaw=1.0, rate=0.5):
    return pt.decode_local(frame, mask, xyz, v, a, yaw, rate, HERE, yaw_now)


def same(a, b):
    return all((x != x and y != y) or abs(x - y) < 1e-12 for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize(("mask", "pos", "vel", "acc", "yaw", "rate"), [
    (POS_ONLY, (1, 2, -3), (NAN,) * 3, (NAN,) * 3, NAN, NAN),
    (VEL_ONLY, (NAN,) * 3, (0.5, -0.5, 0.1), (NAN,) * 3, NAN, NAN),
    (POS_VEL, (1, 2, -3), (0.5, -0.5, 0.1), (NAN,) * 3, NAN, NAN),
    (ACC_ONLY, (NAN,) * 3, (NAN,) * 3, (0.2, 0.3, 0.4), NAN, NAN),
    (0, (1, 2, -3), (0.5, -0.5, 0.1), (0.2, 0.3, 0.4), 1.0, 0.5),  # everything, yaw and yaw rate
    (POS_ONLY & ~pt.YAW, (1, 2, -3), (NAN,) * 3, (NAN,) * 3, 1.0, NAN),  # 2552: position + yaw
    (VEL_ONLY & ~pt.YAW_RATE, (NAN,) * 3, (0.5, -0.5, 0.1), (NAN,) * 3, NAN, 0.5),  # velocity + yaw rate
    (pt.Z | pt.VX | pt.VY | pt.ACC_BITS | pt.YAW | pt.YAW_RATE, (1, 2, NAN), (NAN, NAN, 0.1), (NAN,) * 3, NAN, NAN),
])
def test_type_mask_table_local_ned(mask, pos, vel, acc, yaw, rate):
    t = local(M.MAV_FRAME_LOCAL_NED, mask)
    assert isinstance(t, pt.Target)
    assert same(t.pos, pos) and same(t.vel, vel) and same(t.acc, acc)
    assert same((t.yaw, t.yaw_rate), (yaw, rate))


def test_nan_field_that_is_not_ignored_stays_nan():
    t = pt.decode_local(M.MAV_FRAME_LOCAL_NED, POS_VEL, (1, 2, -3), (NAN, NAN, 0.0), (0, 0, 0), 0, 0, HERE, 0.0)
    assert same(t.vel, (NAN, NAN, 0.0))


def test_force_bit_with_acceleration_is_refused_and_without_is_ignored():
    assert "force" in local(M.MAV_FRAME_LOCAL_NED, ACC_ONLY | pt.FORCE)
    assert isinstance(local(M.MAV_FRAME_LOCAL_NED, POS_ONLY | pt.FORCE), pt.Target)


def test_body_ned_rotates_velocity_by_heading_and_ignores_position():
    t = local(M.MAV_FRAME_BODY_NED, POS_VEL, yaw_now=math.pi / 2, v=(1.0, 0.0, 0.5))
    assert same(t.pos, (NAN,) * 3)
    assert same(t.vel, (math.cos(math.pi / 2), 1.0, 0.5))
    # PX4: any ignore bit of the vector drops the whole vector
    t = local(M.MAV_FRAME_BODY_NED, VEL_ONLY | pt.VZ, v=(1.0, 0.0, 0.5))
    assert same(t.vel, (NAN,) * 3)


def test_offset_frames_add_the_current_position():
    t = local(M.MAV_FRAME_LOCAL_OFFSET_NED, POS_ONLY, xyz=(1.0, 2.0, -3.0))
    assert same(t.pos, (11.0, 22.0, -8.0))
    t = local(M.MAV_FRAME_BODY_OFFSET_NED, POS_VEL, yaw_now=math.pi, xyz=(1.0, 0.0, -1.0), v=(1.0, 0.0, 0.0))
    assert np.allclose(t.pos, (9.0, 20.0, -6.0)) and np.allclose(t.vel, (-1.0, 0.0, 0.0))


def test_unsupported_local_frame_refused():
    assert "frame 0 unsupported" in local(M.MAV_FRAME_GLOBAL, POS_ONLY)


def test_global_int_frames_and_position_all_or_nothing():
    o = Origin(47.397742, 8.545594, 488.0)
    lat, lon, _ = o.to_global(np.array([[30.0, -40.0, 0.0]]))
    t = pt.decode_global(M.MAV_FRAME_GLOBAL_INT, POS_ONLY, int(lat[0]), int(lon[0]), 498.0, (0, 0, 0), (0, 0, 0),
                         0, 0, o, 488.0)
    assert np.allclose(t.pos, (30.0, -40.0, -10.0), atol=0.02)
    t = pt.decode_global(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, POS_ONLY, int(lat[0]), int(lon[0]), 10.0, (0, 0, 0),
                         (0, 0, 0), 0, 0, o, 490.0)
    assert abs(t.pos[2] - (-12.0)) < 1e-6  # home 2 m above the origin, 10 m above home
    t = pt.decode_global(M.MAV_FRAME_GLOBAL_INT, POS_ONLY | pt.X, int(lat[0]), int(lon[0]), 498.0, (0, 0, 0),
                         (0, 0, 0), 0, 0, o, 488.0)
    assert same(t.pos, (NAN,) * 3)  # any position ignore bit drops the position (PX4)
    assert "frame 10 unsupported" in pt.decode_global(M.MAV_FRAME_GLOBAL_TERRAIN_ALT, POS_ONLY, 0, 0, 0, (0,) * 3,
                                                      (0,) * 3, 0, 0, o, 488.0)
    t = pt.decode_global(M.MAV_FRAME_GLOBAL_TERRAIN_ALT, VEL_ONLY, 0, 0, 0, (1, 2, 3), (0,) * 3, 0, 0, o, 488.0)
    assert same(t.vel, (1, 2, 3))  # without a position the frame does not matter (PX4)


def test_echo_type_mask_marks_nan_fields():
    pos = np.array([[1.0, 2.0, 3.0], [NAN, NAN, 3.0]])
    vel = np.array([[NAN] * 3, [1.0, 1.0, NAN]])
    acc = np.full((2, 3), NAN)
    m = pt.echo_type_mask(pos, vel, acc, np.array([0.0, NAN]), np.array([NAN, NAN]))
    assert m.tolist() == [pt.VEL_BITS | pt.ACC_BITS | pt.YAW_RATE,
                          pt.X | pt.Y | pt.VZ | pt.ACC_BITS | pt.YAW | pt.YAW_RATE]


def test_reject_notices_rate_limited_with_counts():
    n = pt.RejectNotices(2, period_s=1.0)
    assert n.text(0, 0.0, "bad") == "setpoint rejected: bad"
    assert n.text(0, 0.5, "bad") is None
    assert n.text(1, 0.5, "bad") is not None
    assert n.text(0, 1.0, "bad").endswith("(x2)")
