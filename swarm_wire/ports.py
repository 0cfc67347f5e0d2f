"""The port scheme shared by `sitl`, `fleet` and `gcs` (see the README's port table).

MAVLink: drone i listens on UDP `base_port + i` (default 14540 + i).
Zenoh: every process listens on TCP 127.0.0.1 at `zenoh_base + slot`, where slot 0 is the simulator,
1 + i is drone i's companion, and GCS tools take slots from 1000 up. zenoh_base follows the
MAVLink base port (default 7450 for 14540) so two swarms with different --base-port values do
not collide, and always stays below 31700: Linux hands out ephemeral ports from 32768 up, and a
listener there can find its port taken by some process's outgoing connection.
$SWARM_ZENOH_BASE_PORT overrides it.
"""

from __future__ import annotations

import os

from swarm_wire.tls import TlsFiles
from swarm_wire.zenoh_session import BASE_PORT_ENV, DEFAULT_BASE_PORT, ZenohConfig

DEFAULT_MAVLINK_BASE_PORT = 14540
DEFAULT_FLEET = "default"
GCS_SLOT_BASE = 1000
_ZENOH_MAX_BASE = 31700 - GCS_SLOT_BASE - 10  # the GCS slots end below the ephemeral range


def zenoh_base_port(mavlink_base_port: int = DEFAULT_MAVLINK_BASE_PORT) -> int:
    env = os.environ.get(BASE_PORT_ENV)
    if env:
        return int(env)
    base = DEFAULT_BASE_PORT + (mavlink_base_port - DEFAULT_MAVLINK_BASE_PORT)
    if not 1024 <= base <= _ZENOH_MAX_BASE:
        base = 10000 + (mavlink_base_port - DEFAULT_MAVLINK_BASE_PORT) % (_ZENOH_MAX_BASE - 10000)
    return base


def zenoh_config(mavlink_base_port: int, slot: int, connect: list[str] | None = None,
                 listen: list[str] | None = None, tls: TlsFiles | None = None) -> ZenohConfig:
    """Loopback peer config for a process in `slot`; a client of the router(s) `connect` (no listen);
    or a peer with the user's explicit endpoints (listen, maybe connect). tls: the part's identity."""
    if connect and not listen:
        return ZenohConfig.client(connect, tls)
    if connect or listen:
        return ZenohConfig(connect=tuple(connect or ()), listen=tuple(listen or ()), tls=tls)
    return ZenohConfig.loopback(zenoh_base_port(mavlink_base_port), slot)
