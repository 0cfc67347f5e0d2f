"""A tiny pymavlink test client (GCS side: sysid 255)."""

from __future__ import annotations

import os
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil


class Gcs:
    def __init__(self, port: int, sysid: int) -> None:
        self.sysid = sysid
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190,
                                               dialect="ardupilotmega")
        self.last: dict[str, object] = {}
        self.texts: list[str] = []
        self.statustexts: list[tuple[int, str]] = []  # (severity, text)
        self._hb_t = 0.0

    def pump(self, duration_s: float = 0.0):
        """Read everything that arrives for duration_s (at least one drain of what is pending)."""
        deadline = time.monotonic() + duration_s
        while True:
            if time.monotonic() - self._hb_t > 1.0:  # like a real GCS: the endpoint forgets silent clients
                self._hb_t = time.monotonic()
                self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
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
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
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

    def close(self) -> None:
        self.conn.close()
