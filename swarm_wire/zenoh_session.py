"""Zenoh session configuration: loopback peer mesh by default, endpoints/router configurable.

Loopback convention (`ZenohConfig.loopback(base_port, slot)`): every process listens on
tcp/127.0.0.1:<base_port + slot> and connects to the hub tcp/127.0.0.1:<base_port> (slot 0, the
simulator process, which also publishes truth) and to slot 1 (drone 0) as a second seed. Gossip
scouting (on by default for peers, restricted to what the peers advertise, i.e. loopback only)
then completes the peer mesh. Multicast scouting is OFF, so nothing leaves 127.0.0.1.
Slots: 0 = simulator/hub, 1 + i = drone i, anything >= 1 + n_drones = tools (GCS, bench).

Other hosts: pass listen/connect endpoints explicitly (e.g. listen on tcp/0.0.0.0:7447 and
connect to tcp/<host>:7447), or run a zenohd router and use `ZenohConfig.client(router)`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import zenoh

DEFAULT_BASE_PORT = 7450
BASE_PORT_ENV = "SWARM_ZENOH_BASE_PORT"


def drone_slot(drone_id: int) -> int:
    """Loopback slot of a drone's companion process."""
    return 1 + drone_id


@dataclass(frozen=True)
class ZenohConfig:
    """What goes into zenoh.Config. Empty listen means: do not listen at all (never 0.0.0.0)."""

    mode: str = "peer"  # "peer" or "client"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    extra_json5: Mapping[str, str] = field(default_factory=dict)  # zenoh config path -> json5 value

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client"):
            raise ValueError(f"zenoh mode {self.mode!r}: use 'peer' or 'client'")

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
    def client(cls, router_endpoints: tuple[str, ...] | list[str]) -> ZenohConfig:
        """Client of one or more zenohd routers (companions on other hosts)."""
        return cls(mode="client", connect=tuple(router_endpoints))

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
        if self.mode == "peer":
            c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        c.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        c.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip_scouting))
        for path, value in self.extra_json5.items():
            c.insert_json5(path, value)
        return c


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open the (one per process) Zenoh session."""
    return zenoh.open(cfg.to_zenoh())
