"""Zenoh session configuration: loopback peer mesh by default, endpoints/router configurable.

Loopback convention (`ZenohConfig.loopback(base_port, slot)`): every process listens on
tcp/127.0.0.1:<base_port + slot> and connects to the hub tcp/127.0.0.1:<base_port> (slot 0, the
simulator process, which also publishes truth) and to slot 1 (drone 0) as a second seed. Gossip
scouting (on by default for peers, restricted to what the peers advertise, i.e. loopback only)
then completes the peer mesh. Multicast scouting is OFF, so nothing leaves 127.0.0.1.
Slots: 0 = simulator/hub, 1 + i = drone i, anything >= 1 + n_drones = tools (GCS, bench).

Other hosts: run a router (`fleet router`, a session in router mode, or any zenohd) and make
every part its client (`ZenohConfig.client(router)`, what `--zenoh-connect` alone gives), or pass
listen/connect endpoints explicitly (a peer).

Liveness (every mode): a link's lease is LEASE_MS with KEEP_ALIVE keep-alives per lease, so a
silently cut link is closed within 5 s (Zenoh's default is 10 s, longer than the pauses a host
must ride out); a lost connect endpoint (a restarted router) is retried from CONNECT_RETRY_MS up to
CONNECT_RETRY_MAX_MS apart, so a fleet is whole again within about a second of the router's
return. Above that, companion hosts watch the simulator's samples themselves and reopen their
session when it goes quiet (fleet/presence.py): Zenoh heals a broken link, not every split view.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import zenoh

from swarm_wire.tls import TlsFiles

DEFAULT_BASE_PORT = 7450
BASE_PORT_ENV = "SWARM_ZENOH_BASE_PORT"
LEASE_MS = 5000
KEEP_ALIVE = 4  # keep-alives per lease (every 1.25 s)
CONNECT_RETRY_MS, CONNECT_RETRY_MAX_MS = 250, 1000
CONNECT_TIMEOUT_MS = 2000  # how long a client's open waits for its router before it fails
MODES = ("peer", "client", "router")


def drone_slot(drone_id: int) -> int:
    """Loopback slot of a drone's companion process."""
    return 1 + drone_id


@dataclass(frozen=True)
class ZenohConfig:
    """What goes into zenoh.Config. Empty listen means: do not listen at all (never 0.0.0.0)."""

    mode: str = "peer"  # "peer", "client" or "router"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    tls: TlsFiles | None = None  # mutual TLS (tls/ endpoints): the fleet CA and this part's certificate
    access_control: Mapping[str, Any] | None = None  # a router's Zenoh access_control block
    extra_json5: Mapping[str, str] = field(default_factory=dict)  # zenoh config path -> json5 value

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode {self.mode!r}: use one of {', '.join(MODES)}")

    @classmethod
    def loopback(cls, base_port: int, slot: int) -> ZenohConfig:
        """Peer on 127.0.0.1:base_port+slot, seeded by the hub (slot 0) and drone 0 (slot 1)."""
        if not (1024 <= base_port and base_port + slot <= 65535 and slot >= 0):
            raise ValueError(f"bad loopback base_port {base_port} / slot {slot}")
        seeds = tuple(f"tcp/127.0.0.1:{base_port + s}" for s in (0, 1) if s != slot)
        return cls(listen=(f"tcp/127.0.0.1:{base_port + slot}",), connect=seeds)

    @classmethod
    def loopback_default(cls, slot: int) -> ZenohConfig:
        """loopback() with the base port from $SWARM_ZENOH_BASE_PORT or DEFAULT_BASE_PORT."""
        return cls.loopback(int(os.environ.get(BASE_PORT_ENV, DEFAULT_BASE_PORT)), slot)

    @classmethod
    def isolated(cls) -> ZenohConfig:
        """In-process only: no listening socket, no connection, no scouting (unit tests)."""
        return cls(gossip_scouting=False)

    @classmethod
    def client(cls, router_endpoints: tuple[str, ...] | list[str], tls: TlsFiles | None = None) -> ZenohConfig:
        """Client of one or more routers (`fleet router` or zenohd): every part of a fleet over several hosts."""
        return cls(mode="client", connect=tuple(router_endpoints), tls=tls)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ZenohConfig:
        """From a scenario/CLI table: {mode, listen, connect, multicast_scouting, ...}."""
        d = dict(d)
        for k in ("listen", "connect"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def to_zenoh(self) -> zenoh.Config:
        """Build the zenoh.Config (every relevant key set explicitly, nothing left to defaults)."""
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        if self.mode != "client":
            c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        c.insert_json5("connect/retry", json.dumps({"period_init_ms": CONNECT_RETRY_MS,
                                                    "period_max_ms": CONNECT_RETRY_MAX_MS,
                                                    "period_increase_factor": 2}))
        if self.mode == "client":
            c.insert_json5("connect/timeout_ms", json.dumps(CONNECT_TIMEOUT_MS))
        c.insert_json5("transport/link/tx/lease", json.dumps(LEASE_MS))
        c.insert_json5("transport/link/tx/keep_alive", json.dumps(KEEP_ALIVE))
        if self.tls is not None:
            tls: dict[str, Any] = {"root_ca_certificate": self.tls.ca, "enable_mtls": True}
            if self.mode != "client":
                tls.update(listen_private_key=self.tls.key, listen_certificate=self.tls.cert)
            if self.mode != "router" or self.connect:
                tls.update(connect_private_key=self.tls.key, connect_certificate=self.tls.cert)
            c.insert_json5("transport/link/tls", json.dumps(tls))
        if self.access_control is not None:
            c.insert_json5("access_control", json.dumps(self.access_control))
        c.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        c.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip_scouting))
        for path, value in self.extra_json5.items():
            c.insert_json5(path, value)
        return c


def loopback_endpoint(endpoint: str) -> bool:
    """True for a tcp/udp/tls endpoint on a loopback address (127.0.0.0/8, ::1, localhost)."""
    _proto, _, addr = endpoint.partition("/")
    host = addr.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def zenoh_exposure(listen: list[str], connect: list[str], tls_dir: str | None, insecure: bool) -> str | None:
    """Why a part may not use these endpoints (None when it may): a tls/ endpoint needs a TLS identity,
    and a plain listener beyond loopback needs an explicit --insecure (anyone could join through it)."""
    for ep in [*listen, *connect]:
        if ep.partition("/")[0] == "tls" and tls_dir is None:
            return f"{ep} is a TLS endpoint: give --zenoh-tls DIR (the directory `fleet keys` wrote)"
    for ep in listen:
        proto = ep.partition("/")[0]
        if proto != "tls" and not loopback_endpoint(ep) and not insecure:
            return (f"refusing to listen on {ep} without TLS: anyone on that network could join the fleet's bus, "
                    "publish ground truth, clock and mission commands and every drone's state. Listen on "
                    f"tls/{ep.partition('/')[2]} with --zenoh-tls DIR (`fleet keys`), or pass --insecure to accept it")
    return None


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error as one readable line: its first line without the Rust source location."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return re.sub(r" at /\S+\.rs:\d+\.?", "", text).strip()


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open the (one per process) Zenoh session."""
    return zenoh.open(cfg.to_zenoh())
