"""The one pymavlink client of drone i's MAVLink endpoint, for every side that talks to it: the
companion (fleet/mavlink_client.py VehicleLink), the GCS (gcs/link.py DroneLink) and the tests.

Drone i listens on UDP host:base_port+i with system id i+1 (swarm_wire.ports). The endpoint takes
any address that sent it a valid frame within a few seconds as a telemetry client, so a client
heartbeats first and then once a second. Messages are MAVLink 2, ardupilotmega dialect (a superset
of common: PX4's modes and the messages this project uses)."""

from __future__ import annotations

import os
import select
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

HEARTBEAT_PERIOD_S = 1.0


def read_signing_key(path: str | os.PathLike[str]) -> bytes:
    """A MAVLink 2 signing key file: 32 raw bytes or 64 hex characters (ValueError naming the file otherwise)."""
    try:
        raw = open(path, "rb").read().strip()
    except OSError as exc:
        raise ValueError(f"cannot read the signing key {path}: {exc.strerror}") from None
    try:
        key = bytes.fromhex(raw.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = raw
    if len(key) != 32:
        raise ValueError(f"signing key {path} must be 32 bytes (or 64 hex characters), got {len(key)} bytes")
    return key


class MavlinkUdp:
    """A pymavlink `udpout` connection to drone drone_id's endpoint, sending as
    (source_system, source_component) and heartbeating as heartbeat_type."""

    def __init__(self, drone_id: int, base_port: int, host: str, source_system: int, source_component: int,
                 heartbeat_type: int, signing_key: bytes | None = None) -> None:
        self.drone_id = drone_id
        self.sysid = drone_id + 1
        self.port = base_port + drone_id
        self.address = f"{host}:{self.port}"
        self.conn = mavutil.mavlink_connection(f"udpout:{self.address}", source_system=source_system,
                                               source_component=source_component, dialect="ardupilotmega")
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.mav = self.conn.mav
        self._heartbeat_type = heartbeat_type
        self._last_hb_sent = 0.0

    def fileno(self) -> int:
        return self.conn.port.fileno()

    def send_heartbeat(self) -> None:
        """One heartbeat now (an endpoint not up yet answers ICMP port unreachable: ignored)."""
        try:
            self.mav.heartbeat_send(self._heartbeat_type, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                    mavlink2.MAV_STATE_ACTIVE)
        except OSError:
            pass
        self._last_hb_sent = time.monotonic()

    def heartbeat_if_due(self) -> None:
        """The once-a-second heartbeat that keeps this client known to the endpoint."""
        if time.monotonic() - self._last_hb_sent >= HEARTBEAT_PERIOD_S:
            self.send_heartbeat()

    def wait_readable(self, timeout_s: float) -> None:
        """Block until a datagram is pending or timeout_s passes."""
        try:
            select.select([self.fileno()], [], [], timeout_s)
        except (OSError, ValueError):
            time.sleep(timeout_s)

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
