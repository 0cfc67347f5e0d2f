"""`gcs record RUN_DIR`: the GCS-side recorder (one tlog per drone + the bus counters at the end).

Each drone's telemetry, as the GCS receives it, goes to RUN_DIR/gcs_drone_<sysid>.tlog in the
standard tlog layout (8-byte big-endian microseconds since the epoch, then the raw MAVLink frame),
readable by pymavlink's mavlogdump.py. The simulator's own tlogs (drone_<sysid>.tlog) are not touched.
"""

from __future__ import annotations

import contextlib
import struct
import time
from pathlib import Path
from typing import Any, BinaryIO

from gcs.link import DroneLink
from gcs.target import FleetTarget


def _writer(fh: BinaryIO, counts: dict[int, int]):
    def on_msg(ln: DroneLink, msg: Any) -> None:
        buf = msg.get_msgbuf()
        if buf:
            fh.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))
            counts[ln.drone_id] = counts.get(ln.drone_id, 0) + 1

    return on_msg


def record(run_dir: Path, ids: list[int], target: FleetTarget, n_drones: int,
           duration_s: float | None = None, on_tick: Any = None) -> dict[int, int]:
    """Record until duration_s wall seconds passed (None: until KeyboardInterrupt); returns message counts."""
    from gcs.demo import save_bus_stats

    run_dir.mkdir(parents=True, exist_ok=True)
    counts: dict[int, int] = {}
    files: list[BinaryIO] = []
    t0 = time.monotonic()
    try:
        with target.links(ids) as links:
            for ln in links:
                fh: BinaryIO = (run_dir / f"gcs_drone_{ln.sysid}.tlog").open("ab")
                files.append(fh)
                ln.handlers.append(_writer(fh, counts))
                ln.send_heartbeat()
            next_flush = time.monotonic() + 1.0
            try:
                while duration_s is None or time.monotonic() - t0 < duration_s:
                    links.poll(0.05)
                    if time.monotonic() >= next_flush:
                        next_flush = time.monotonic() + 1.0
                        for fh in files:
                            fh.flush()
                        if on_tick is not None:
                            on_tick(time.monotonic() - t0, counts)
            except KeyboardInterrupt:
                pass
    finally:
        for fh in files:
            with contextlib.suppress(OSError):
                fh.close()
    with contextlib.suppress(Exception):
        save_bus_stats(run_dir / "bus_stats.json", target, n_drones)
    return counts
