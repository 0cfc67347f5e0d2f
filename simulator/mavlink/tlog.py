"""Telemetry logs in MAVProxy's .tlog format: each frame preceded by a big-endian uint64 timestamp.

Timestamps are microseconds since the Unix epoch taken as (wall time at sim start + sim time), so
a log is monotonic even when the simulation runs faster or slower than real time.
Readable with `pymavlink.mavutil.mavlink_connection(path)` and mavlogdump.py.
"""

from __future__ import annotations

import struct
from pathlib import Path

_TS = struct.Struct(">Q")


class TlogWriter:
    """Appends frames to one .tlog file; `flush()` regularly, `close()` at the end."""

    def __init__(self, path: str | Path, wall0_s: float) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb", buffering=1 << 16)  # noqa: SIM115 - closed in close()
        self._wall0_us = int(wall0_s * 1e6)
        self._last_us = 0
        self.frames = 0

    def write(self, t_s: float, frame: bytes) -> None:
        """Log one complete MAVLink frame at sim time t_s (seconds)."""
        if self._f.closed:
            return
        us = self._wall0_us + int(t_s * 1e6)
        if us < self._last_us:
            us = self._last_us
        self._last_us = us
        self._f.write(_TS.pack(us) + frame)
        self.frames += 1

    def flush(self) -> None:
        if not self._f.closed:
            self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()
