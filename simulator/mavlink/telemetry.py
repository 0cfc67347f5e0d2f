"""Telemetry: the stream table (SR_* rates), vectorised state batches and payload builders.

Every builder returns a payload tuple in the wire order of its message class (`cls.unpacker`),
for `Encoder.pack`. Times on the wire are simulation time: time_boot_ms = t_s * 1000,
time_usec = t_s * 1e6; SYSTEM_TIME.time_unix_usec = wall time at start + t_s.
Global coordinates come from the configured origin (home_lat/lon/alt of the world origin) with a
flat-earth approximation; LOCAL_POSITION_NED is relative to that origin.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from simulator.autopilot.api import LandedState, SnapshotRows, VehicleSnapshot
from simulator.autopilot.params import ParamDef
from simulator.mavlink.position_target import echo_type_mask
from simulator.physics._numba import jit, np_max, np_min
from simulator.sensors.noise import Measured, SensorModel, Truth

M = mavlink2
EARTH_RADIUS_M = 6378137.0
MAG_NED_GAUSS = (0.21, 0.0, 0.42)  # a mid-latitude field, no declination


@dataclass(frozen=True)
class Stream:
    """A periodic message: MAVLink id, the SR_* rate parameter (Hz, 0 = off) and its default."""

    msg_id: int
    param: str
    default_hz: float
    sensor: str = ""  # world sensor kind for sensor streams ("" = vehicle state)


STREAMS: tuple[Stream, ...] = (
    Stream(M.MAVLINK_MSG_ID_HEARTBEAT, "SR_HEARTBEAT", 1.0),
    Stream(M.MAVLINK_MSG_ID_SYS_STATUS, "SR_SYS_STATUS", 1.0),
    Stream(M.MAVLINK_MSG_ID_ATTITUDE, "SR_ATTITUDE", 50.0),
    Stream(M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, "SR_ATT_QUAT", 50.0),
    Stream(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "SR_LOCAL_POS", 50.0),
    Stream(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, "SR_GLOBAL_POS", 50.0),
    Stream(M.MAVLINK_MSG_ID_GPS_RAW_INT, "SR_GPS_RAW", 5.0),
    Stream(M.MAVLINK_MSG_ID_VFR_HUD, "SR_VFR_HUD", 4.0),
    Stream(M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, "SR_EXT_SYS_STATE", 1.0),
    Stream(M.MAVLINK_MSG_ID_HOME_POSITION, "SR_HOME_POS", 0.5),
    Stream(M.MAVLINK_MSG_ID_BATTERY_STATUS, "SR_BATTERY", 1.0),
    Stream(M.MAVLINK_MSG_ID_HIGHRES_IMU, "SR_HIGHRES_IMU", 50.0),
    Stream(M.MAVLINK_MSG_ID_SYSTEM_TIME, "SR_SYSTEM_TIME", 1.0),
    Stream(M.MAVLINK_MSG_ID_ALTITUDE, "SR_ALTITUDE", 1.0),
    Stream(M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, "SR_GPS_ORIGIN", 0.2),
    # setpoint echoes (PX4 onboard profile: 10 Hz; 5 / 1 / 5 here to keep the 50-drone tick cheap)
    Stream(M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, "SR_POS_TGT_LOC", 5.0),
    Stream(M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT, "SR_POS_TGT_GLB", 1.0),
    Stream(M.MAVLINK_MSG_ID_ATTITUDE_TARGET, "SR_ATT_TARGET", 5.0),
    Stream(M.MAVLINK_MSG_ID_FOLLOW_TARGET, "SR_FOLLOW_TGT", 50.0, sensor="leader"),
    Stream(M.MAVLINK_MSG_ID_LANDING_TARGET, "SR_LANDING_TGT", 50.0, sensor="next_ring"),
    Stream(M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D, "SR_OBSTACLE", 50.0, sensor="obstacles"),
)
STREAM_INDEX: dict[int, int] = {s.msg_id: k for k, s in enumerate(STREAMS)}
STATE_COLS = np.array([not s.sensor for s in STREAMS])

SR_PARAM_DEFS: list[ParamDef] = [
    ParamDef(s.param, s.default_hz, 0.0, 1000.0, doc=f"rate of {M.mavlink_map[s.msg_id].msgname}, Hz (0 off)")
    for s in STREAMS
]

# SYS_STATUS sensor bits
_S = M
SENSORS_PRESENT = (
    _S.MAV_SYS_STATUS_SENSOR_3D_GYRO | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | _S.MAV_SYS_STATUS_SENSOR_GPS
    | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _S.MAV_SYS_STATUS_AHRS | _S.MAV_SYS_STATUS_SENSOR_BATTERY | _S.MAV_SYS_STATUS_PREARM_CHECK
)
_UNHEALTHY_WHEN_CRASHED = _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION

_MODE_AUTO_FLAGS = M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED



def time_boot_ms(t_s: float) -> int:
    """MAVLink time_boot_ms of sim time t_s: rounded, not truncated (t_s is a sum of physics steps, so
    16.06 s may be 16.059999999999995; truncating it gave 16059 while the lockstep barrier, which
    rounds, waited for 16060: a 1 s timeout at every such tick), wrapped to uint32."""
    return int(round(t_s * 1000.0)) & 0xFFFFFFFF

def base_mode_for(custom_mode: int, armed: bool) -> int:
    """HEARTBEAT.base_mode like PX4: custom + stabilize, auto/guided for AUTO and OFFBOARD modes."""
    bm = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
    main = (custom_mode >> 16) & 0xFF
    if main in (4, 6):  # AUTO, OFFBOARD
        bm |= _MODE_AUTO_FLAGS
    if armed:
        bm |= M.MAV_MODE_FLAG_SAFETY_ARMED
    return bm


def _clamp_int(v: float, lo: int, hi: int) -> int:
    if v != v:  # NaN
        return 0
    return lo if v < lo else hi if v > hi else int(v)


def clamp_int_array(v: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """`_clamp_int` of every element (NaN -> 0, clipped to [lo, hi], truncated toward 0), int64."""
    v = np.asarray(v, dtype=float)
    return np.where(np.isnan(v), 0.0, np.clip(v, lo, hi)).astype(np.int64)


@dataclass
class Origin:
    """World-origin geodetic reference for the flat-earth conversion."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def to_global(self, ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(k,3) NED -> (lat degE7 int, lon degE7 int, alt AMSL m float)."""
        lat = self.lat_deg + np.degrees(ned_m[:, 0] / EARTH_RADIUS_M)
        lon = self.lon_deg + np.degrees(ned_m[:, 1] / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return np.rint(lat * 1e7).astype(np.int64), np.rint(lon * 1e7).astype(np.int64), self.alt_m - ned_m[:, 2]

    def to_ned(self, lat_deg: np.ndarray | float, lon_deg: np.ndarray | float,
               alt_amsl_m: np.ndarray | float) -> np.ndarray:
        """The inverse of `to_global` (without its degE7 rounding): (k,) lat/lon deg, AMSL m -> (k,3) NED m.
        Setpoints, DO_REPOSITION and mission items in global frames come through here."""
        lat = np.atleast_1d(np.asarray(lat_deg, dtype=float))
        lon = np.atleast_1d(np.asarray(lon_deg, dtype=float))
        alt = np.atleast_1d(np.asarray(alt_amsl_m, dtype=float))
        north = np.radians(lat - self.lat_deg) * EARTH_RADIUS_M
        east = np.radians(lon - self.lon_deg) * (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg)))
        return np.stack(np.broadcast_arrays(north, east, self.alt_m - alt), axis=1)


def euler_zyx(q: np.ndarray) -> np.ndarray:
    """(k,4) wxyz body->world -> (k,3) roll, pitch, yaw (rad)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross of (k,3) rows, the same products and differences in the same order (the same bits),
    without np.cross's general-shape overhead (~10x on 50 rows)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def rotate_world_to_body(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate world vectors v (k,3) into the body frame of q (k,4 wxyz body->world)."""
    w = q[:, 0:1]
    u = -q[:, 1:4]  # conjugate
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def euler_and_mag(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(`euler_zyx(q)`, `rotate_world_to_body(q, MAG_NED_GAUSS)`), bit-identical: the arguments of
    arctan2/arcsin and the rotation in one compiled pass, the inverse trigonometry in numpy."""
    q = np.ascontiguousarray(q, dtype=float)
    args = np.empty((5, q.shape[0]))
    mag = np.empty((q.shape[0], 3))
    _attitude_terms_kernel(q, np.array(MAG_NED_GAUSS), args, mag)
    eul = np.empty((q.shape[0], 3))
    np.arctan2(args[0], args[1], out=eul[:, 0])
    np.arcsin(args[2], out=eul[:, 1])
    np.arctan2(args[3], args[4], out=eul[:, 2])
    return eul, mag


@jit
def _attitude_terms_kernel(q, v, args, mag):
    for r in range(q.shape[0]):
        w, x, y, z = q[r, 0], q[r, 1], q[r, 2], q[r, 3]
        args[0, r] = 2.0 * (w * x + y * z)  # euler_zyx's expressions, in its order
        args[1, r] = 1.0 - 2.0 * (x * x + y * y)
        args[2, r] = np_min(np_max(2.0 * (w * y - z * x), -1.0), 1.0)  # np.clip
        args[3, r] = 2.0 * (w * z + x * y)
        args[4, r] = 1.0 - 2.0 * (y * y + z * z)
        u0, u1, u2 = -x, -y, -z  # rotate_world_to_body: the conjugate's vector part, _cross twice
        t0 = 2.0 * (u1 * v[2] - u2 * v[1])
        t1 = 2.0 * (u2 * v[0] - u0 * v[2])
        t2 = 2.0 * (u0 * v[1] - u1 * v[0])
        mag[r, 0] = v[0] + w * t0 + (u1 * t2 - u2 * t1)
        mag[r, 1] = v[1] + w * t1 + (u2 * t0 - u0 * t2)
        mag[r, 2] = v[2] + w * t2 + (u0 * t1 - u1 * t0)


def pressure_hpa(alt_amsl_m: np.ndarray) -> np.ndarray:
    """ISA static pressure at an altitude, hPa."""
    return 1013.25 * np.power(np.maximum(1.0 - 2.25577e-5 * alt_amsl_m, 1e-6), 5.25588)


class StateBatch:
    """Noisy telemetry quantities for a set of drones at one sim time.

    `snaps` is either per-drone `VehicleSnapshot`s or their columns (`SnapshotRows`, what
    `Autopilot.snapshot_rows` builds in one pass); the payloads are the same bytes either way.
    Each quantity is an array (`array(name)`, rows in `rows` order, for the `ARRAY_BUILDERS`) and,
    on first use as an attribute (`batch.pos`), the same values as Python lists per row for the
    scalar builders (list indexing is what makes a one-row build cheap; the lists are made only
    for the quantities a scalar builder reads this tick).
    """

    def __init__(
        self, t_s: float, rows: np.ndarray, snaps: Sequence[VehicleSnapshot] | SnapshotRows, model: SensorModel,
        std: np.ndarray, origin: Origin, wall0_s: float,
    ) -> None:
        self.t_s = t_s
        self.t_ms = time_boot_ms(t_s)
        self.t_us = max(int(t_s * 1e6), 0)
        self.unix_us = int((wall0_s + t_s) * 1e6)
        self.n = len(rows)
        cols = snaps if isinstance(snaps, SnapshotRows) else SnapshotRows.from_snapshots(snaps)
        self.snaps = cols
        self.armed = cols.armed
        self.custom_mode = cols.custom_mode
        self.landed_state = cols.landed_state
        self.crashed = cols.crashed
        self.prearm_ok = cols.prearm_ok
        self.thrust_01 = cols.thrust_01
        self.battery_voltage_v = cols.battery_voltage_v
        self.battery_current_a = cols.battery_current_a
        self.battery_remaining_pct = cols.battery_remaining_pct
        self.battery_consumed_mah = cols.battery_consumed_mah
        truth = Truth(cols.pos_ned_m, cols.vel_ned_mps, cols.quat_wxyz, cols.omega_body_radps,
                      cols.specific_force_body_mps2)
        me: Measured = model.measure(rows, truth, std)
        home = cols.home_ned_m
        lat, lon, alt = origin.to_global(me.pos_ned_m)
        hlat, hlon, halt = origin.to_global(home)
        baro_amsl = origin.alt_m + me.baro_alt_m
        eul, mag = euler_and_mag(me.quat_wxyz)
        yaw_cdeg = np.rint(np.degrees(eul[:, 2]) * 100.0) % 36000
        vel = me.vel_ned_mps
        gs = np.hypot(vel[:, 0], vel[:, 1])
        cog = np.where(gs > 0.1, np.rint(np.degrees(np.arctan2(vel[:, 1], vel[:, 0])) * 100.0) % 36000, 0)
        self._arrays: dict[str, np.ndarray] = {
            "pos": me.pos_ned_m, "vel": vel, "quat": me.quat_wxyz, "euler": eul, "gyro": me.omega_body_radps,
            "acc": me.specific_force_body_mps2, "mag": mag, "lat": lat, "lon": lon, "alt_m": alt,
            "rel_alt_m": home[:, 2] - me.pos_ned_m[:, 2], "home": home, "home_lat": hlat, "home_lon": hlon,
            "home_alt_m": halt, "baro_amsl": baro_amsl, "baro_rel": baro_amsl - halt,
            "baro_local": me.baro_alt_m, "pressure": pressure_hpa(baro_amsl), "hdg": yaw_cdeg.astype(int),
            "gs": gs, "cog": np.asarray(cog).astype(int),
            "h_acc_mm": np.maximum(std[rows, 0] * 1000.0, 1.0), "v_acc_mm": np.maximum(std[rows, 0] * 1500.0, 1.0),
            "vel_acc_mm": np.maximum(std[rows, 1] * 1000.0, 1.0),
        }
        self.origin = origin
        self._targets: dict | None = None
        self._fence: tuple | None = None
        self._columns: dict[int, tuple] = {}

    def columns(self, msg_id: int, build: Callable[[StateBatch], tuple]) -> tuple:
        """`build(self)` (an array builder's payload columns), computed once per batch."""
        cols = self._columns.get(msg_id)
        if cols is None:
            cols = self._columns[msg_id] = build(self)
        return cols

    def array(self, name: str) -> np.ndarray:
        """Quantity `name` for all rows (e.g. "pos": (n, 3) NED m)."""
        return self._arrays[name]

    def __getattr__(self, name: str) -> list:
        """`batch.<quantity>`: the quantity as per-row Python lists, made once on first use."""
        arrays = self.__dict__.get("_arrays")
        if arrays is None or name not in arrays:
            raise AttributeError(name)
        value = arrays[name].tolist()
        setattr(self, name, value)
        return value

    def fence_bits(self) -> tuple[list[int], list[int], list[int]] | None:
        """Per-row MAV_SYS_STATUS_GEOFENCE bits (present, enabled, health) from the snapshot's `fence`
        columns on first use; None without them."""
        if self._fence is None and getattr(self.snaps, "fence", None) is not None:
            bit = M.MAV_SYS_STATUS_GEOFENCE
            self._fence = tuple((np.asarray(a, dtype=bool).astype(np.int64) * bit).tolist()
                                for a in self.snaps.fence())
        return self._fence

    def targets(self) -> dict | None:
        """The echo columns (Autopilot.target_rows, made wire-ready) on first use; None without them."""
        if self._targets is None and getattr(self.snaps, "targets", None) is not None:
            self._targets = _target_cols(self.snaps.targets(), self.origin)
        return self._targets


def _target_cols(t: dict, origin: Origin) -> dict:
    """Setpoint columns -> per-row lists for the POSITION_TARGET_* / ATTITUDE_TARGET builders:
    the type_mask says which fields are controlled, ignored fields go out as 0."""
    pos, vel, acc, yaw, rate = t["pos"], t["vel"], t["acc"], t["yaw"], t["yaw_rate"]
    mask = echo_type_mask(pos, vel, acc, yaw, rate)
    pos0 = np.nan_to_num(pos)
    lat, lon, alt = origin.to_global(pos0)
    return {
        "pos_ctl": t["pos_ctl"].tolist(), "mask": mask.tolist(), "pos": pos0.tolist(),
        "vel": np.nan_to_num(vel).tolist(), "acc": np.nan_to_num(acc).tolist(), "yaw": np.nan_to_num(yaw).tolist(),
        "yaw_rate": np.nan_to_num(rate).tolist(), "lat": lat.tolist(), "lon": lon.tolist(), "alt": alt.tolist(),
        "q": t["q_wxyz"].tolist(), "rates": t["rates_radps"].tolist(), "thrust": t["thrust_01"].tolist(),
        "att_mask": t["att_type_mask"].tolist(),
    }


# --- builders: (batch, row) -> payload tuple in wire order ---------------------------------------


def heartbeat_values(custom_mode: int, armed: bool, crashed: bool) -> tuple:
    """HEARTBEAT payload from the three fields it needs (the wall-clock keep-alive uses it directly).

    system_status: EMERGENCY for a crashed drone (lost control of the airframe: PX4 has no crash
    state; its CRITICAL means an armed vehicle in failsafe that still navigates, see
    docs/mavlink.md), else ACTIVE when armed, STANDBY when disarmed (landed or not yet flown)."""
    if crashed:
        status = M.MAV_STATE_EMERGENCY
    elif armed:
        status = M.MAV_STATE_ACTIVE
    else:
        status = M.MAV_STATE_STANDBY
    return (custom_mode & 0xFFFFFFFF, M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
            base_mode_for(custom_mode, armed), status, 3)


def b_heartbeat(b: StateBatch, r: int) -> tuple:
    return heartbeat_values(b.custom_mode[r], b.armed[r], b.crashed[r])


def b_sys_status(b: StateBatch, r: int) -> tuple:
    present = enabled = SENSORS_PRESENT
    health = SENSORS_PRESENT | M.MAV_SYS_STATUS_GEOFENCE  # healthy unless breached, also with no fence
    fence = b.fence_bits()
    if fence is not None:
        present |= fence[0][r]
        enabled |= fence[1][r]
        health = (health & ~M.MAV_SYS_STATUS_GEOFENCE) | fence[2][r]
    if not b.prearm_ok[r]:
        health &= ~M.MAV_SYS_STATUS_PREARM_CHECK
    if b.crashed[r]:
        health &= ~_UNHEALTHY_WHEN_CRASHED
    return (present, enabled, health, 0,
            _clamp_int(b.battery_voltage_v[r] * 1000.0, 0, 65534),
            _clamp_int(b.battery_current_a[r] * 100.0, -1, 32767),
            0, 0, 0, 0, 0, 0, _clamp_int(b.battery_remaining_pct[r], -1, 100), 0, 0, 0)


_I32 = (-2**31, 2**31 - 1)
_I16 = (-32768, 32767)


def a_attitude(b: StateBatch) -> tuple:
    e, g = b.array("euler"), b.array("gyro")
    return (b.t_ms, e[:, 0], e[:, 1], e[:, 2], g[:, 0], g[:, 1], g[:, 2])


def a_attitude_quaternion(b: StateBatch) -> tuple:
    q, g = b.array("quat"), b.array("gyro")
    return (b.t_ms, q[:, 0], q[:, 1], q[:, 2], q[:, 3], g[:, 0], g[:, 1], g[:, 2], 0.0, 0.0, 0.0, 0.0)


def a_local_position(b: StateBatch) -> tuple:
    p, v = b.array("pos"), b.array("vel")
    return (b.t_ms, p[:, 0], p[:, 1], p[:, 2], v[:, 0], v[:, 1], v[:, 2])


def a_global_position(b: StateBatch) -> tuple:
    v = b.array("vel") * 100.0
    return (b.t_ms, b.array("lat"), b.array("lon"), clamp_int_array(b.array("alt_m") * 1000.0, *_I32),
            clamp_int_array(b.array("rel_alt_m") * 1000.0, *_I32), clamp_int_array(v[:, 0], *_I16),
            clamp_int_array(v[:, 1], *_I16), clamp_int_array(v[:, 2], *_I16), b.array("hdg"))


def a_highres_imu(b: StateBatch) -> tuple:
    a, g, m = b.array("acc"), b.array("gyro"), b.array("mag")
    return (b.t_us, a[:, 0], a[:, 1], a[:, 2], g[:, 0], g[:, 1], g[:, 2], m[:, 0], m[:, 1], m[:, 2],
            b.array("pressure"), 0.0, b.array("baro_amsl"), 20.0, 0x1FFF, 0)


# the 50 Hz state streams: payload columns for all rows of a batch at once (endpoint.py packs them
# with PayloadPacker and frames them with frame_many); their one-row builders below are views of these
ARRAY_BUILDERS = {
    M.MAVLINK_MSG_ID_ATTITUDE: a_attitude,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: a_attitude_quaternion,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: a_local_position,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: a_global_position,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: a_highres_imu,
}


def _row_of(msg_id: int) -> Callable[[StateBatch, int], tuple]:
    """The one-row builder of an array builder: row r of its columns (computed once per batch)."""
    def build(b: StateBatch, r: int) -> tuple:
        cols = b.columns(msg_id, ARRAY_BUILDERS[msg_id])
        return tuple(c[r] if isinstance(c, np.ndarray) else c for c in cols)
    return build


def b_gps_raw(b: StateBatch, r: int) -> tuple:
    alt_mm = _clamp_int(b.alt_m[r] * 1000.0, -2**31, 2**31 - 1)
    return (b.t_us, b.lat[r], b.lon[r], alt_mm, 80, 120, _clamp_int(b.gs[r] * 100.0, 0, 65534), b.cog[r],
            M.GPS_FIX_TYPE_3D_FIX, 12, alt_mm, int(b.h_acc_mm[r]), int(b.v_acc_mm[r]), int(b.vel_acc_mm[r]), 0, 0)


def b_vfr_hud(b: StateBatch, r: int) -> tuple:
    return (b.gs[r], b.gs[r], b.baro_amsl[r], -b.vel[r][2], b.hdg[r] // 100,
            _clamp_int(b.thrust_01[r] * 100.0, 0, 100))


def b_extended_sys_state(b: StateBatch, r: int) -> tuple:
    return (M.MAV_VTOL_STATE_UNDEFINED, b.landed_state[r])


def b_home_position(b: StateBatch, r: int) -> tuple:
    h = b.home[r]
    return (b.home_lat[r], b.home_lon[r], _clamp_int(b.home_alt_m[r] * 1000.0, -2**31, 2**31 - 1),
            h[0], h[1], h[2], 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, b.t_us)


_U16MAX = 65535


def b_battery_status(b: StateBatch, r: int) -> tuple:
    pct = b.battery_remaining_pct[r]
    if pct <= 10.0:
        charge = M.MAV_BATTERY_CHARGE_STATE_CRITICAL
    elif pct <= 20.0:
        charge = M.MAV_BATTERY_CHARGE_STATE_LOW
    else:
        charge = M.MAV_BATTERY_CHARGE_STATE_OK
    cells = (_clamp_int(b.battery_voltage_v[r] * 1000.0, 0, 65534),) + (_U16MAX,) * 9
    return (_clamp_int(b.battery_consumed_mah[r], -1, 2**31 - 1), -1, 32767, *cells,
            _clamp_int(b.battery_current_a[r] * 100.0, -1, 32767), 0, M.MAV_BATTERY_FUNCTION_ALL,
            M.MAV_BATTERY_TYPE_LIPO, _clamp_int(pct, -1, 100), 0, charge, 0, 0, 0, 0, 0, 0)


def b_system_time(b: StateBatch, r: int) -> tuple:
    return (b.unix_us, b.t_ms)


def b_altitude(b: StateBatch, r: int) -> tuple:
    local = b.baro_local[r]
    return (b.t_us, b.baro_amsl[r], b.baro_amsl[r], local, b.baro_rel[r], local, local)


def b_gps_global_origin(b: StateBatch, r: int) -> tuple:
    o = b.origin
    return (int(round(o.lat_deg * 1e7)), int(round(o.lon_deg * 1e7)), int(round(o.alt_m * 1000.0)), b.t_us)


def b_position_target_local(b: StateBatch, r: int) -> tuple | None:
    """POSITION_TARGET_LOCAL_NED, only while the position cascade flies the drone (as PX4 streams it)."""
    t = b.targets()
    if t is None or not t["pos_ctl"][r]:
        return None
    p, v, a = t["pos"][r], t["vel"][r], t["acc"][r]
    return (b.t_ms, p[0], p[1], p[2], v[0], v[1], v[2], a[0], a[1], a[2], t["yaw"][r], t["yaw_rate"][r],
            t["mask"][r], M.MAV_FRAME_LOCAL_NED)


def b_position_target_global(b: StateBatch, r: int) -> tuple | None:
    """POSITION_TARGET_GLOBAL_INT (frame GLOBAL_INT, altitude AMSL) of the same setpoint."""
    t = b.targets()
    if t is None or not t["pos_ctl"][r]:
        return None
    v, a = t["vel"][r], t["acc"][r]
    return (b.t_ms, t["lat"][r], t["lon"][r], t["alt"][r], v[0], v[1], v[2], a[0], a[1], a[2], t["yaw"][r],
            t["yaw_rate"][r], t["mask"][r], M.MAV_FRAME_GLOBAL_INT)


def b_attitude_target(b: StateBatch, r: int) -> tuple | None:
    """ATTITUDE_TARGET: the attitude setpoint the attitude loop tracks (quaternion, body rates, thrust 0..1)."""
    t = b.targets()
    if t is None:
        return None
    q, w = t["q"][r], t["rates"][r]
    return (b.t_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], t["thrust"][r], t["att_mask"][r])


STATE_BUILDERS = {
    M.MAVLINK_MSG_ID_HEARTBEAT: b_heartbeat,
    M.MAVLINK_MSG_ID_SYS_STATUS: b_sys_status,
    **{msg_id: _row_of(msg_id) for msg_id in ARRAY_BUILDERS},
    M.MAVLINK_MSG_ID_GPS_RAW_INT: b_gps_raw,
    M.MAVLINK_MSG_ID_VFR_HUD: b_vfr_hud,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: b_extended_sys_state,
    M.MAVLINK_MSG_ID_HOME_POSITION: b_home_position,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: b_battery_status,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: b_system_time,
    M.MAVLINK_MSG_ID_ALTITUDE: b_altitude,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: b_gps_global_origin,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: b_position_target_local,
    M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: b_position_target_global,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: b_attitude_target,
}
MSG_CLASS = {mid: M.mavlink_map[mid] for mid in [s.msg_id for s in STREAMS]}


# --- world sensors ------------------------------------------------------------------------------


def sensor_payloads(
    kind: str, reading: np.ndarray, t_s: float, origin: Origin, own_pos_ned_m: Sequence[float] | np.ndarray | None
) -> list[tuple[type, tuple]]:
    """Message class + payload tuples for one drone's world-sensor reading (see docs/mavlink.md).

    leader (9,) or (10,): [q(3) pos NED m, p(3) vel m/s, u(3) accel m/s^2, (pos std m)] -> FOLLOW_TARGET.
    next_ring (8,) or (9,): [cx, cy, cz, qw, qx, qy, qz, radius_m, (ring index)] -> LANDING_TARGET.
    obstacles (k,3): closest points NED -> one OBSTACLE_DISTANCE_3D per point (obstacle_id = row).
    Raises ValueError for a reading of the wrong shape or with non-finite values.
    """
    a = np.asarray(reading, dtype=float)
    t_ms = time_boot_ms(t_s)
    t_us = max(int(t_s * 1e6), 0)
    if kind == "leader":
        if a.shape not in ((9,), (10,)) or not np.all(np.isfinite(a[:9])):
            raise ValueError(f"leader reading must be finite (9,) or (10,), got {a.shape}")
        cols = a_follow_target(a[None], t_s, origin)
        return [(M.MAVLink_follow_target_message, tuple(c[0] if isinstance(c, np.ndarray) else c for c in cols))]
    if kind == "next_ring":
        if a.shape not in ((8,), (9,)) or not np.all(np.isfinite(a)):
            raise ValueError(f"next_ring reading must be finite (8,) or (9,), got {a.shape}")
        c = a[0:3]
        dist = float(np.linalg.norm(c - np.asarray(own_pos_ned_m))) if own_pos_ned_m is not None else 0.0
        num = int(a[8]) & 0xFF if a.shape == (9,) else 0
        r = float(a[7])
        return [(M.MAVLink_landing_target_message, (
            t_us, 0.0, 0.0, dist, r, r, num, M.MAV_FRAME_LOCAL_NED, float(c[0]), float(c[1]), float(c[2]),
            *a[3:7].tolist(), M.LANDING_TARGET_TYPE_VISION_OTHER, 1))]
    if kind == "obstacles":
        pts = a.reshape(-1, 3) if a.size % 3 == 0 else None
        if pts is None or not np.all(np.isfinite(pts)):
            raise ValueError(f"obstacles reading must be finite (k,3), got {a.shape}")
        out = []
        for k, p in enumerate(pts.tolist()):
            out.append((M.MAVLink_obstacle_distance_3d_message, (
                t_ms, p[0], p[1], p[2], 0.0, 1000.0, k & 0xFFFF, M.MAV_DISTANCE_SENSOR_UNKNOWN, M.MAV_FRAME_LOCAL_NED)))
        return out
    raise ValueError(f"unknown sensor kind {kind!r}")


def a_follow_target(z: np.ndarray, t_s: float, origin: Origin) -> tuple:
    """FOLLOW_TARGET payload columns of m leader readings z (m, 9) or (m, 10), finite in the first 9:
    [q(3) pos NED m, p(3) vel m/s, u(3) accel m/s^2, (pos std m)] (position covariance NaN without it)."""
    lat, lon, alt = origin.to_global(z[:, 0:3])
    cov = z[:, 9] ** 2 if z.shape[1] == 10 else np.nan
    return (time_boot_ms(t_s), 0, lat, lon, alt, z[:, 3], z[:, 4], z[:, 5], z[:, 6], z[:, 7], z[:, 8],
            1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, cov, cov, cov, 1 | 2 | 4)


# world sensors whose stream is built for all drones at once (endpoint.py), with the reading width they take
SENSOR_ARRAY_BUILDERS = {"leader": (a_follow_target, (9, 10))}


def landed_name(state: int) -> str:
    return LandedState(state).name
