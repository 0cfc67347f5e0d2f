"""The tests' GCS: the project's one pymavlink client (swarm_wire.mavlink_udp) as sysid 255, keeping the
last message of each type, as stock pymavlink scripts do."""

from __future__ import annotations

import bisect
import math
import threading
import time
from pathlib import Path

from pymavlink import mavutil

from swarm_wire.mavlink_udp import MavlinkUdp, mavlink2


class Gcs(MavlinkUdp):
    def __init__(self, port: int, sysid: int) -> None:
        super().__init__(sysid - 1, port - (sysid - 1), "127.0.0.1", 255, mavlink2.MAV_COMP_ID_MISSIONPLANNER,
                         mavlink2.MAV_TYPE_GCS)
        self.last: dict[str, object] = {}
        self.texts: list[str] = []
        self.statustexts: list[tuple[int, str]] = []  # (severity, text)

    def pump(self, duration_s: float = 0.0):
        """Read everything that arrives for duration_s (at least one drain of what is pending)."""
        deadline = time.monotonic() + duration_s
        while True:
            self.heartbeat_if_due()  # like a real GCS: the endpoint forgets silent clients
            left = deadline - time.monotonic()
            m = self.conn.recv_match(blocking=left > 0, timeout=max(0.0, min(left, 0.05)))
            if m is not None and m.get_srcSystem() == self.sysid:
                self.last[m.get_type()] = m
                if m.get_type() == "STATUSTEXT":
                    self.texts.append(m.text)
                    self.statustexts.append((m.severity, m.text))
            if m is None and left <= 0:
                return

    def hello(self, timeout_s: float = 15.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.send_heartbeat()
            self.pump(0.3)
            if "HEARTBEAT" in self.last:
                return self.last["HEARTBEAT"]
        raise AssertionError(f"no heartbeat from sysid {self.sysid}")

    def wait(self, pred, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.pump(0.1)
            if pred(self):
                return
        raise AssertionError(f"timed out waiting for {what}; last={ {k: str(v) for k, v in self.last.items()} }")

    def command(self, cmd: int, *params: float, timeout_s: float = 3.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.last.pop("COMMAND_ACK", None)
        self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.pump(0.05)
            ack = self.last.get("COMMAND_ACK")
            if ack is not None and ack.command == cmd:
                return ack.result
        raise AssertionError(f"no COMMAND_ACK for {cmd}")

    def mode_name(self) -> str:
        hb = self.last["HEARTBEAT"]
        return mavutil.mode_string_v10(hb)

    def alt_m(self) -> float:
        lp = self.last.get("LOCAL_POSITION_NED")
        return -lp.z if lp is not None else float("nan")

    def armed(self) -> bool:
        return bool(self.last["HEARTBEAT"].base_mode & 128)


class ModeLog:
    """A pymavlink client on one drone's endpoint recording each mode change (wall time, mode) from the
    drone's heartbeats, in a thread; `last` also keeps the latest LOCAL_POSITION_NED."""

    def __init__(self, port: int, sysid: int) -> None:
        self.gcs = Gcs(port, sysid)
        self.changes: list[tuple[float, str]] = []
        self.lpn: list[tuple[float, int]] = []  # (wall, time_boot_ms)
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        prev_hb = prev_lp = None
        while not self._stop:
            self.gcs.pump(0.05)
            hb, lp = self.gcs.last.get("HEARTBEAT"), self.gcs.last.get("LOCAL_POSITION_NED")
            if hb is not None and hb is not prev_hb:
                prev_hb = hb
                mode = mavutil.mode_string_v10(hb)
                if not self.changes or self.changes[-1][1] != mode:
                    self.changes.append((time.monotonic(), mode))
            if lp is not None and lp is not prev_lp:
                prev_lp = lp
                self.lpn.append((time.monotonic(), lp.time_boot_ms))

    def mode(self) -> str | None:
        return self.changes[-1][1] if self.changes else None

    def t_s(self) -> float:
        """The latest sim time heard (LOCAL_POSITION_NED time_boot_ms), -1 before any."""
        return self.lpn[-1][1] / 1000.0 if self.lpn else -1.0

    def since(self, t: float) -> list[str]:
        """Modes from the one in force at t on."""
        before = [m for w, m in self.changes if w <= t][-1:]
        return before + [m for w, m in self.changes if w > t]

    def wait(self, mode: str, timeout_s: float) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.mode() == mode:
                return self.changes[-1][0]
            time.sleep(0.02)
        raise AssertionError(f"drone {self.gcs.sysid - 1} not in {mode} within {timeout_s} s: {self.changes}")

    def rtf(self, t0: float, t1: float) -> float:
        """Sim seconds per wall second between wall times t0 and t1 (from LOCAL_POSITION_NED stamps)."""
        pts = self.lpn[bisect.bisect_left(self.lpn, (t0,)):bisect.bisect_right(self.lpn, (t1, math.inf))]
        assert len(pts) > 10, f"too few LOCAL_POSITION_NED samples between {t0} and {t1}"
        return (pts[-1][1] - pts[0][1]) / 1000.0 / (pts[-1][0] - pts[0][0])

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)
        self.gcs.close()


def read_tlog(path: Path) -> tuple[int, float]:
    """(frames, last timestamp in s since the epoch) of a tlog, read with pymavlink to its end."""
    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    n, last = 0, 0.0
    while True:
        m = mlog.recv_match()
        if m is None:
            break
        if m.get_type() != "BAD_DATA":
            n, last = n + 1, m._timestamp
    mlog.close()
    return n, last
