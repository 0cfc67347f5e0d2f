"""MAVLink 2 framing: a fast packer sharing sequence/signing state with a pymavlink parser.

Dialect: ardupilotmega (includes common). `Link` is a pymavlink `MAVLink` object used both to
parse incoming bytes and as the sequence/signing state for outgoing frames. `Encoder.pack()`
builds a frame from a message class and a tuple of payload values in wire order (struct order
of `cls.unpacker`), which is ~3x cheaper than building a pymavlink message object and packing it.
`PayloadPacker` and `frame_many` are the batched twins of `cls.unpacker.pack` and `Encoder.pack`
(one message type for many rows; many unsigned frames in one compiled pass), bit-identical to them.
`FrameFilter` is the receiving twin: it takes the unsigned MAVLink 2 frames of a few hot message
types out of a datagram (CRC checked, decoded with struct) and leaves the rest to pymavlink. Both
the simulator's endpoints and the companions use them (pure MAVLink, no simulator state).
"""

from __future__ import annotations

import hashlib
import re
import struct
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from simulator.physics._numba import jit

try:  # the same C CRC pymavlink uses when available
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx

    def crc16(data: bytes) -> int:
        return _mcrf4xx(data, 0xFFFF)

except ImportError:  # pragma: no cover - exercised only without fastcrc

    def crc16(data: bytes) -> int:
        return mavlink2.x25crc(data).crc


EPOCH_2015_S = 1420070400.0  # MAVLink signing timestamps count 10 us since 2015-01-01
_HDR = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_TS48 = struct.Struct("<Q")


def signing_now_10us() -> int:
    """Current wall time as a MAVLink signing timestamp (units of 10 us since 2015-01-01)."""
    return int((time.time() - EPOCH_2015_S) * 100_000)


class Parser(mavlink2.MAVLink):
    """pymavlink MAVLink with a safer signature check.

    pymavlink records a stream's timestamp before verifying the signature, so one forged frame with
    a huge timestamp would lock the real sender out. Here the timestamp is stored only for frames
    whose signature verifies.
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        key = self.signing.secret_key
        if key is None or len(msgbuf) < 13:
            return False
        link_id = msgbuf[-13]
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream_key = (link_id, srcSystem, srcComponent)
        last = self.signing.stream_timestamps.get(stream_key)
        if last is not None and timestamp <= last:
            return False  # replay or reordering
        if last is None and timestamp + 6_000_000 < self.signing.timestamp:
            return False  # new stream more than 60 s behind our clock
        sig = hashlib.sha256(bytes(key) + bytes(msgbuf[:-6])).digest()[:6]
        if sig != bytes(msgbuf[-6:]):
            return False
        self.signing.stream_timestamps[stream_key] = timestamp
        self.signing.timestamp = max(self.signing.timestamp, timestamp)
        return True

    def reset_buffer(self) -> None:
        """Drop any partial frame (each UDP datagram is parsed on its own)."""
        reset_parse_buffer(self)


def reset_parse_buffer(mav: mavlink2.MAVLink) -> None:
    """Drop a pymavlink parser's partial frame: a UDP datagram never continues in the next one."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


class Encoder:
    """Builds outgoing MAVLink 2 frames for one (sysid, compid), optionally signed."""

    def __init__(self, mav: Parser, signing_key: bytes | None = None, link_id: int = 0) -> None:
        self.mav = mav
        self.key = bytes(signing_key) if signing_key else None
        if self.key is not None:
            if len(self.key) != 32:
                raise ValueError(f"signing key must be 32 bytes, got {len(self.key)}")
            mav.signing.secret_key = self.key
            mav.signing.sign_outgoing = True
            mav.signing.link_id = link_id
            mav.signing.timestamp = signing_now_10us()

    def _frame(self, msg_id: int, crc_extra: int, payload: bytes) -> bytes:
        payload = payload.rstrip(b"\x00") or b"\x00"  # MAVLink 2 payload truncation
        mav = self.mav
        signed = self.key is not None
        hdr = _HDR.pack(
            253, len(payload), 1 if signed else 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
            msg_id & 0xFFFF, msg_id >> 16,
        )
        mav.seq = (mav.seq + 1) & 0xFF
        body = hdr + payload
        frame = body + _CRC.pack(crc16(body[1:] + bytes((crc_extra,))))
        if self.key is not None:  # == signed
            sg = mav.signing
            ts = max(sg.timestamp, signing_now_10us())
            sg.timestamp = ts + 1
            frame += bytes((sg.link_id,)) + _TS48.pack(ts)[:6]
            frame += hashlib.sha256(self.key + frame).digest()[:6]
        return frame

    def pack(self, cls: type[mavlink2.MAVLink_message], values: tuple[Any, ...]) -> bytes:
        """Frame for message class `cls` with payload `values` in `cls.unpacker` order."""
        return self._frame(cls.id, cls.crc_extra, cls.unpacker.pack(*values))

    def pack_raw(self, cls: type[mavlink2.MAVLink_message], payload: bytes) -> bytes:
        """Frame for an already packed payload (e.g. PARAM_VALUE with a byte-wise int32)."""
        return self._frame(cls.id, cls.crc_extra, payload)


_NP_CODE = {"B": "u1", "b": "i1", "H": "u2", "h": "i2", "I": "u4", "i": "i4", "Q": "u8", "q": "i8",
            "f": "f4", "d": "f8"}


class PayloadPacker:
    """`cls.unpacker.pack(*row)` for many rows at once (numeric messages only).

    `pack(cols, n)` takes the payload as columns in wire order, each an (n,) array or a scalar
    shared by all rows, and returns the (n, size) payload bytes and an (n,) mask of the rows struct
    would have packed: a finite double that overflows float32 and an integer outside its field's
    range make struct raise, so those rows are flagged instead (their bytes are garbage). Floats
    round to float32 as struct does (the same C cast); an integer field given a non-integer
    column is a programming error (TypeError), as it is for struct. Integer columns go through
    int64 (a uint64 value above 2**63 - 1 is flagged). The bytes are written by one compiled pass
    (`_pack_kernel`); the columns are only gathered here.
    """

    def __init__(self, cls: type[mavlink2.MAVLink_message]) -> None:
        codes: list[str] = []
        for count, code in re.findall(r"(\d*)([a-zA-Z])", cls.unpacker.format.lstrip("<")):
            if code not in _NP_CODE:
                raise ValueError(f"{cls.__name__}: field type {code!r} is not numeric")
            codes += [code] * int(count or 1)
        self.codes = codes
        sizes = [struct.calcsize("<" + c) for c in codes]
        offsets = np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(np.int64)
        self.size = cls.unpacker.size
        if sum(sizes) != self.size:
            raise ValueError(f"{cls.__name__}: {sum(sizes)} bytes, struct says {self.size}")
        self._float_j = [j for j, c in enumerate(codes) if c in "fd"]
        self._int_j = [j for j, c in enumerate(codes) if c not in "fd"]
        self._f_off = offsets[self._float_j]
        self._f_is32 = np.array([codes[j] == "f" for j in self._float_j], dtype=np.bool_)
        self._i_off = offsets[self._int_j]
        self._i_size = np.array([sizes[j] for j in self._int_j], dtype=np.int64)
        info = [np.iinfo(np.dtype(_NP_CODE[codes[j]])) for j in self._int_j]
        self._i_min = np.array([int(x.min) for x in info], dtype=np.int64)
        self._i_max = np.array([min(int(x.max), 2**63 - 1) for x in info], dtype=np.int64)

    def pack(self, cols: Sequence[Any], n: int) -> tuple[np.ndarray, np.ndarray]:
        if len(cols) != len(self.codes):
            raise ValueError(f"{len(cols)} columns for {len(self.codes)} fields")
        floats = np.empty((len(self._float_j), n))
        for r, j in enumerate(self._float_j):
            floats[r] = cols[j]
        ints = np.empty((len(self._int_j), n), dtype=np.int64)
        ok = np.ones(n, dtype=np.bool_)
        for r, j in enumerate(self._int_j):
            a = cols[j]
            if not (type(a) is int and -2**63 <= a < 2**63):  # (an int64-sized Python int needs no checks)
                a = np.asarray(a)
                if a.dtype.kind not in "biu":
                    raise TypeError(f"field {j} ({self.codes[j]}) needs integers, got {a.dtype}")
                if a.dtype == np.uint64:
                    ok &= a <= 2**63 - 1
            ints[r] = a
        out = np.empty((n, self.size), dtype=np.uint8)
        _pack_kernel(floats, ints, self._f_off, self._f_is32, self._i_off, self._i_size, self._i_min,
                     self._i_max, out, ok)
        return out, ok


@jit
def _pack_kernel(floats, ints, f_off, f_is32, i_off, i_size, i_min, i_max, out, ok):
    """Little-endian field bytes of every row; ok[r] cleared where struct would refuse row r."""
    s32 = np.empty(1, np.float32)
    b32 = s32.view(np.uint8)
    s64 = np.empty(1, np.float64)
    b64 = s64.view(np.uint8)
    si = np.empty(1, np.int64)
    bi = si.view(np.uint8)
    for r in range(out.shape[0]):
        for j in range(f_off.size):
            x = floats[j, r]
            o = f_off[j]
            if f_is32[j]:
                y = np.float32(x)
                if np.isinf(y) and not np.isinf(x):  # struct: "float too large to pack with f format"
                    ok[r] = False
                s32[0] = y
                for b in range(4):
                    out[r, o + b] = b32[b]
            else:
                s64[0] = x
                for b in range(8):
                    out[r, o + b] = b64[b]
        for j in range(i_off.size):
            v = ints[j, r]
            if v < i_min[j] or v > i_max[j]:
                ok[r] = False
            si[0] = v
            o = i_off[j]
            for b in range(i_size[j]):  # two's complement, little endian: the low bytes
                out[r, o + b] = bi[b]


@jit
def _frame_kernel(payload, pay_off, pay_len, msg_id, crc_extra, link, seq, sysid, compid, out, frame_off,
                  stamps, logged):
    pos = 0
    log = logged.size > 0
    for e in range(pay_len.size):
        a = pay_off[e]
        n = pay_len[e]
        while n > 1 and payload[a + n - 1] == 0:  # MAVLink 2 payload truncation (one byte stays)
            n -= 1
        lk = link[e]
        frame_off[e] = pos
        mid = msg_id[e]
        out[pos] = 253
        out[pos + 1] = n
        out[pos + 2] = 0
        out[pos + 3] = 0
        out[pos + 4] = seq[lk]
        out[pos + 5] = sysid[lk]
        out[pos + 6] = compid[lk]
        out[pos + 7] = mid & 0xFF
        out[pos + 8] = (mid >> 8) & 0xFF
        out[pos + 9] = (mid >> 16) & 0xFF
        for j in range(n):
            out[pos + 10 + j] = payload[a + j]
        crc = 0xFFFF
        for j in range(1, 11 + n):  # header after the magic, payload, then crc_extra (X.25 / MCRF4XX)
            b = out[pos + j] if j < 10 + n else crc_extra[e]
            tmp = (b ^ (crc & 0xFF)) & 0xFF
            tmp = (tmp ^ (tmp << 4)) & 0xFF
            crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
        out[pos + 10 + n] = crc & 0xFF
        out[pos + 11 + n] = crc >> 8
        seq[lk] = (seq[lk] + 1) & 0xFF
        if log:  # the tlog record: the link's 8-byte stamp, then the frame
            rp = pos + 8 * e
            for j in range(8):
                logged[rp + j] = stamps[lk * 8 + j]
            for j in range(12 + n):
                logged[rp + 8 + j] = out[pos + j]
        pos += 12 + n
    frame_off[pay_len.size] = pos


def frame_many(payload: np.ndarray, pay_off: ArrayLike, pay_len: ArrayLike, msg_id: ArrayLike,
               crc_extra: ArrayLike, link: ArrayLike, seq: np.ndarray, sysid: ArrayLike, compid: ArrayLike,
               stamps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Unsigned MAVLink 2 frames of many payloads in one pass: what `Encoder.pack_raw` gives, in order.

    Entry e's payload is payload[pay_off[e] : pay_off[e] + pay_len[e]] (uint8); link[e] indexes the
    per-link arrays seq (uint8, the next sequence number of each link, advanced in place as frames
    are made), sysid and compid. Returns the frames back to back (uint8), their (F + 1) offsets and,
    with `stamps` (8 bytes per link, uint8), the tlog records (stamp + frame each; frame e's record
    starts at offset[e] + 8 e), else None.
    """
    pay_len = np.asarray(pay_len, dtype=np.int64)
    pay_off = np.asarray(pay_off, dtype=np.int64)
    out = np.empty(int(pay_len.sum()) + 12 * pay_len.size, dtype=np.uint8)
    frame_off = np.empty(pay_len.size + 1, dtype=np.int64)
    logged = np.empty(out.size + 8 * pay_len.size if stamps is not None else 0, dtype=np.uint8)
    _frame_kernel(np.asarray(payload, dtype=np.uint8), pay_off, pay_len, np.asarray(msg_id, dtype=np.int64),
                  np.asarray(crc_extra, dtype=np.int64), np.asarray(link, dtype=np.int64), seq,
                  np.asarray(sysid, dtype=np.int64), np.asarray(compid, dtype=np.int64), out, frame_off,
                  np.asarray(stamps if stamps is not None else np.zeros(0), dtype=np.uint8), logged)
    end = int(frame_off[-1])
    return out[:end], frame_off, logged[: end + 8 * pay_len.size] if stamps is not None else None


Decoded = tuple[int, int, int, tuple[Any, ...]]  # (msg_id, sysid, compid, values in unpacker order)


class FrameFilter:
    """Decodes the unsigned MAVLink 2 frames of a few message types with struct, skipping pymavlink.

    `split(data)` walks one datagram frame by frame and returns its frames in order: a `Decoded`
    ``(msg_id, sysid, compid, values)`` for every CRC-valid unsigned frame of a wanted type (the
    payload's MAVLink 2 zero truncation undone), and between them `bytes` runs of every other
    frame for pymavlink (signed frames, other types, bad CRCs, MAVLink 1, garbage, a truncated
    tail), so nothing is lost, nothing invalid is decoded here and the receiver sees the sender's
    order (HOME_POSITION before the FOLLOW_TARGET that needs it). Complete unsigned frames whose id
    is in `ignore` (messages the receiver has no use for) are skipped unchecked, counted in `ignored`.
    """

    def __init__(self, classes: tuple[type[mavlink2.MAVLink_message], ...], ignore: frozenset[int] = frozenset()
                 ) -> None:
        self._types = {cls.id: (bytes((cls.crc_extra,)), cls.unpacker, cls.unpacker.size) for cls in classes}
        self._ignore = ignore - self._types.keys()
        self.ignored = 0

    def single(self, data: bytes) -> Decoded | None:
        """`split(data)`'s one Decoded item when the datagram is exactly one CRC-valid unsigned frame of
        a wanted type (the commonest datagram: one setpoint), else None; without split's loop."""
        n = len(data)
        if n < 12 or data[0] != 253 or data[2] != 0 or n != 12 + data[1]:
            return None
        msg_id = data[7] | data[8] << 8 | data[9] << 16
        t = self._types.get(msg_id)
        if t is None or crc16(data[1:n - 2] + t[0]) != (data[n - 2] | data[n - 1] << 8):
            return None
        body, size = data[10:n - 2], t[2]
        return (msg_id, data[5], data[6], t[1].unpack(body.ljust(size, b"\x00") if len(body) < size else body[:size]))

    def split(self, data: bytes) -> list[Decoded | bytes]:
        out: list[Decoded | bytes] = []
        raw_from = -1  # start of the current run of frames left to pymavlink
        i, n, types = 0, len(data), self._types
        while i < n:
            if data[i] != 253 or n - i < 12:  # MAVLink 1, garbage or a truncated header: pymavlink's job
                if raw_from < 0:
                    raw_from = i
                i = n
                break
            plen, incompat = data[i + 1], data[i + 2]
            end = i + 12 + plen + (13 if incompat & 1 else 0)
            msg_id = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            t = types.get(msg_id) if incompat == 0 and end <= n else None
            skip = t is None and msg_id in self._ignore and incompat == 0 and end <= n
            if t is not None and crc16(data[i + 1 : i + 10 + plen] + t[0]) != (data[end - 2] | data[end - 1] << 8):
                t = None
            if t is None and not skip:
                if raw_from < 0:
                    raw_from = i
                i = end
                continue
            if raw_from >= 0:
                out.append(data[raw_from:i])
                raw_from = -1
            if t is None:  # == skip here (an unknown id that is not skipped was passed on above)
                self.ignored += 1
            else:
                size = t[2]
                body = data[i + 10 : i + 10 + plen]
                out.append((msg_id, data[i + 5], data[i + 6],
                            t[1].unpack(body.ljust(size, b"\x00") if plen < size else body[:size])))
            i = end
        if raw_from >= 0:
            out.append(data[raw_from:min(i, n)])
        return out


def payload_of(msg: mavlink2.MAVLink_message) -> bytes:
    """The received payload bytes, zero-padded to the full length (MAVLink 1 or 2 frame)."""
    buf = bytes(msg.get_msgbuf())
    hlen = 10 if buf and buf[0] == 253 else 6
    plen = buf[1] if len(buf) > 1 else 0
    raw = buf[hlen : hlen + plen]
    size = type(msg).unpacker.size
    return raw.ljust(size, b"\x00")[:size]
