"""Parameter protocol: PARAM_VALUE encoding (PX4 byte-wise int32), PARAM_SET decoding.

The parameter table of drone i is `autopilot.params[i]` (fixed names and order: the MAVLink
index) followed by read-only link counters `LNK_*` (int32), so `param_count` is constant.
Integer parameters (ParamDef.is_int) travel as MAV_PARAM_TYPE_INT32 with the int32 bytes in the
float field (PX4 style); floats as MAV_PARAM_TYPE_REAL32.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from simulator.autopilot.params import ParamStore

M = mavlink2
_PV_FLOAT = struct.Struct("<fHH16sB")  # PARAM_VALUE wire order: value, count, index, id, type
_PV_INT = struct.Struct("<iHH16sB")  # the same layout with the value field as int32 bytes

# read-only counter parameters: name -> counter key
COUNTER_PARAMS: tuple[tuple[str, str], ...] = (
    ("LNK_RX_FRAMES", "rx_frames"),
    ("LNK_BAD_CRC", "bad_crc"),
    ("LNK_PARSE_ERR", "parse_errors"),
    ("LNK_UNKNOWN_ID", "unknown_msgid"),
    ("LNK_WRONG_TGT", "wrong_target"),
    ("LNK_UNSIGNED", "unsigned_rejected"),
    ("LNK_BAD_SIG", "bad_signature"),
    ("LNK_REJ_SP", "rejected_setpoints"),
    ("LNK_REJ_CMD", "rejected_commands"),
    ("LNK_REJ_PARAM", "rejected_params"),
    ("LNK_TX_FRAMES", "tx_frames"),
    ("LNK_TX_ERRORS", "tx_errors"),
    ("GF_BREACHES", "geofence_breaches"),  # geofence breaches so far (one per excursion)
)
COUNTER_NAMES = {name: key for name, key in COUNTER_PARAMS}

_INT_TYPES = {
    M.MAV_PARAM_TYPE_UINT8: "<B",
    M.MAV_PARAM_TYPE_INT8: "<b",
    M.MAV_PARAM_TYPE_UINT16: "<H",
    M.MAV_PARAM_TYPE_INT16: "<h",
    M.MAV_PARAM_TYPE_UINT32: "<I",
    M.MAV_PARAM_TYPE_INT32: "<i",
}


def decode_name(raw: bytes | str) -> str:
    """param_id (16 bytes, NUL-padded or exactly 16 chars) -> str; undecodable bytes replaced."""
    if isinstance(raw, str):
        return raw.split("\x00", 1)[0]
    return bytes(raw).split(b"\x00", 1)[0].decode("ascii", errors="replace")


def decode_set_value(value_bytes: bytes, param_type: int) -> float:
    """Numeric value of a PARAM_SET from its 4 raw value bytes; ValueError for unsupported types."""
    fmt = _INT_TYPES.get(param_type)
    if fmt is not None:
        return float(struct.unpack_from(fmt, value_bytes, 0)[0])
    if param_type == M.MAV_PARAM_TYPE_REAL32:
        return float(struct.unpack_from("<f", value_bytes, 0)[0])
    raise ValueError(f"unsupported param_type {param_type}")


def int32_of(v: float) -> int:
    if not math.isfinite(v):
        return 0
    return max(-(2**31), min(2**31 - 1, int(round(v))))


class ParamTable:
    """Names, types and values of one drone's MAVLink parameter list (store + counters)."""

    def __init__(self, store: ParamStore, counters: dict[str, int]) -> None:
        self.store = store
        self.counters = counters
        self.names: list[str] = list(store) + [name for name, _ in COUNTER_PARAMS]
        self.index: dict[str, int] = {n: k for k, n in enumerate(self.names)}
        self.n_store = len(store)

    @property
    def count(self) -> int:
        return len(self.names)

    def is_counter(self, name: str) -> bool:
        return name in COUNTER_NAMES and name not in self.store

    def is_int(self, name: str) -> bool:
        return self.is_counter(name) or self.store.definition(name).is_int

    def value(self, name: str) -> float:
        if self.is_counter(name):
            return float(self.counters.get(COUNTER_NAMES[name], 0))
        return float(self.store[name])

    def payload(self, index: int) -> bytes:
        """PARAM_VALUE payload for the parameter at `index`."""
        name = self.names[index]
        nid = name.encode("ascii")
        if self.is_int(name):
            return _PV_INT.pack(int32_of(self.value(name)), self.count, index, nid, M.MAV_PARAM_TYPE_INT32)
        return _PV_FLOAT.pack(self.value(name), self.count, index, nid, M.MAV_PARAM_TYPE_REAL32)


class ParamService:
    """The parameter microservice of every drone, without sockets: PARAM_REQUEST_LIST answered
    paced (`per_poll` values per drone per poll, so a 300-entry list never floods a socket),
    PARAM_REQUEST_READ by index or name, PARAM_SET (unknown names and the read-only counters
    refused and counted in rejected_params; every set answered with the value now in force).

    emit(i, index, t_s) sends drone i's PARAM_VALUE at that index; warn(i, text, t_s) a
    STATUSTEXT warning; set_param(i, name, value) applies a value (raises on a bad one)."""

    def __init__(self, tables: list[ParamTable], emit: Callable[[int, int, float], object],
                 warn: Callable[[int, str, float], object], set_param: Callable[[int, str, float], object],
                 per_poll: int = 20) -> None:  # the callbacks' results are ignored
        self.tables = tables
        self.emit, self.warn, self.set_param = emit, warn, set_param
        self.per_poll = max(1, int(per_poll))
        self.streaming: dict[int, int] = {}  # drone -> next index of its paced list

    def request_list(self, i: int) -> None:
        self.streaming[i] = 0  # (re)start drone i's paced list

    def request_read(self, i: int, index: int, raw_name: bytes | str, t_s: float) -> None:
        table = self.tables[i]
        if index >= 0:
            if index < table.count:
                self.emit(i, index, t_s)
            else:
                self.warn(i, f"no parameter at index {index}", t_s)
            return
        name = decode_name(raw_name)
        k = table.index.get(name)
        if k is None:
            self.warn(i, f"unknown parameter {name}", t_s)
        else:
            self.emit(i, k, t_s)

    def set(self, i: int, raw_name: bytes | str, value_bytes: bytes, param_type: int, t_s: float) -> str | None:
        """PARAM_SET for drone i; returns the name set (None if none was)."""
        table = self.tables[i]
        name = decode_name(raw_name)
        k = table.index.get(name)
        if k is None:
            table.counters["rejected_params"] += 1
            self.warn(i, f"param set: unknown parameter {name}", t_s)
            return None
        done = None
        if table.is_counter(name):
            table.counters["rejected_params"] += 1
            self.warn(i, f"param set: {name} is read-only", t_s)
        else:
            try:
                self.set_param(i, name, decode_set_value(value_bytes, param_type))
                done = name
            except Exception as e:  # ParamError, bad type, side effects
                table.counters["rejected_params"] += 1
                self.warn(i, f"param set {name}: {e}", t_s)
        self.emit(i, k, t_s)  # always answer with the current value
        return done

    def poll(self, t_s: float) -> None:
        """Send the next per_poll values of every paced list."""
        for i, k in list(self.streaming.items()):
            count = self.tables[i].count
            end = min(count, k + self.per_poll)
            for idx in range(k, end):
                self.emit(i, idx, t_s)
            if end < count:
                self.streaming[i] = end
            else:
                del self.streaming[i]
