"""Telemetry logs in MAVProxy's .tlog format: each frame preceded by a big-endian uint64 timestamp.

Timestamps are microseconds since the Unix epoch taken as (wall time at sim start + sim time), so
a log is monotonic even when the simulation runs faster or slower than real time.
Readable with `pymavlink.mavutil.mavlink_connection(path)` and mavlogdump.py.
"""

from __future__ import annotations

import struct
import sys
from collections.abc import Sequence
from pathlib import Path

_TS = struct.Struct(">Q")


class TlogWriter:
    """Appends frames to one .tlog file; `flush()` regularly, `close()` at the end.

    A write that fails (disk full, the directory gone) ends this log with one error line on
    stderr; the frames flushed before stay readable and the simulator keeps flying.
    """

    def __init__(self, path: str | Path, wall0_s: float) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb", buffering=1 << 16)  # closed in close()
        self._wall0_us = int(wall0_s * 1e6)
        self._last_us = 0
        self.frames = 0
        self.error: OSError | None = None

    def stamp(self, t_s: float) -> bytes:
        """The 8-byte timestamp of a frame logged at sim time t_s (never before the last one)."""
        return _TS.pack(self._advance_us(int(t_s * 1e6)))

    def _advance_us(self, t_us: int) -> int:
        """The stamp (us) of a frame at sim time t_us, which becomes the last one."""
        us = self._wall0_us + t_us
        if us < self._last_us:
            us = self._last_us
        self._last_us = us
        return us

    def write(self, t_s: float, frame: bytes) -> None:
        """Log one complete MAVLink frame at sim time t_s (seconds)."""
        self.write_records(self.stamp(t_s) + frame, 1)

    def write_many(self, t_s: float, frames: list[bytes]) -> None:
        """`write(t_s, f)` for each frame, in one file write (the same bytes)."""
        if frames:
            ts = self.stamp(t_s)
            self.write_records(ts + ts.join(frames), len(frames))

    def write_records(self, records: bytes, frames: int) -> None:
        """Append `frames` already stamped records (timestamp + frame each, as `stamp` makes them)."""
        if self._f.closed:
            return
        try:
            self._f.write(records)
        except OSError as exc:
            self._fail(exc)
            return
        self.frames += frames

    def flush(self) -> None:
        if not self._f.closed:
            try:
                self._f.flush()
            except OSError as exc:
                self._fail(exc)

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
        if not self._f.closed:
            self._f.close()

    def _fail(self, exc: OSError) -> None:
        self.error = exc
        print(f"sitl: error: cannot write {self.path}: {exc}; this drone's tlog stops here (what was "
              f"flushed before stays readable), the simulator keeps flying", file=sys.stderr, flush=True)
        try:
            self._f.close()
        except OSError:
            pass


def stamp_many(tlogs: Sequence[TlogWriter | None], t_s: float) -> bytes:
    """`b"".join(tl.stamp(t_s) for tl in tlogs)` with 8 zero bytes for a None: one tick's stamps of
    many links at once (the same bytes and writer state; links that share a stamp share its packing)."""
    t_us = int(t_s * 1e6)
    out: list[bytes] = []
    last_us, last_b = None, b""
    for tl in tlogs:
        if tl is None:
            out.append(bytes(8))
            continue
        us = tl._advance_us(t_us)
        if us != last_us:
            last_us, last_b = us, _TS.pack(us)
        out.append(last_b)
    return b"".join(out)
