"""The tests' GCS: the project's one pymavlink client (swarm_wire.mavlink_udp) as sysid 255, keeping the
last message of each type, as stock pymavlink scripts do."""

from __future__ import annotations

import time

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
