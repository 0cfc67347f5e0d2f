"""Where the GCS finds a fleet and how it gets in: the simulator's MAVLink endpoints (host, base port,
signing key) and the fleet's Zenoh bus (the loopback mesh's GCS slots, or a client of a router,
with TLS). Every gcs command builds one from its common flags (`--sim-host`, `--base-port`,
`--fleet`, `--signing-key`, `--zenoh-connect`, `--zenoh-tls`) and hands it down.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from swarm_wire.ports import DEFAULT_FLEET, DEFAULT_MAVLINK_BASE_PORT

LOOPBACK = "127.0.0.1"
GCS_IDENTITY = "gcs"  # the GCS's certificate name (fleet keys)


@dataclass(frozen=True)
class FleetTarget:
    base_port: int = DEFAULT_MAVLINK_BASE_PORT
    fleet: str = DEFAULT_FLEET
    sim_host: str = LOOPBACK
    signing_key: bytes | None = None
    zenoh_connect: tuple[str, ...] = ()
    zenoh_tls: str | None = None  # the directory `fleet keys` wrote (ca.pem, gcs.pem, gcs.key)

    def describe(self) -> str:
        where = f"udp {self.sim_host}:{self.base_port}.."
        bus = f", Zenoh via {', '.join(self.zenoh_connect)}" if self.zenoh_connect else ""
        return f"fleet {self.fleet!r}, {where}{bus}"

    def links(self, ids: Any) -> Any:
        """A gcs.link.LinkSet to these drones' endpoints."""
        from gcs.link import LinkSet

        return LinkSet(ids, self.base_port, self.sim_host, self.signing_key)

    def open_zenoh(self) -> Any:
        """A Zenoh session on the fleet's bus: a client of the router(s) when given, else the first free
        loopback GCS slot (1000 up); None when none opens (the reason is lost: use open_zenoh_or_raise)."""
        try:
            return self.open_zenoh_or_raise()
        except RuntimeError:
            return None

    def open_zenoh_or_raise(self) -> Any:
        from swarm_wire.ports import GCS_SLOT_BASE, zenoh_config
        from swarm_wire.tls import load_identity
        from swarm_wire.zenoh_session import ZenohConfig, open_session, zenoh_error_text

        tls = load_identity(self.zenoh_tls, GCS_IDENTITY) if self.zenoh_tls else None  # TlsError: a ValueError
        if self.zenoh_connect:
            try:
                return open_session(ZenohConfig.client(self.zenoh_connect, tls))
            except Exception as exc:  # zenoh's own error types
                hint = " (is the router up, and is gcs.pem from this fleet's `fleet keys`?)" if tls else \
                    " (is `fleet router` up there?)"
                raise RuntimeError(f"cannot reach the Zenoh router at {', '.join(self.zenoh_connect)}: "
                                   f"{zenoh_error_text(exc)}{hint}") from None
        last = ""
        for k in range(10):
            try:
                return open_session(zenoh_config(self.base_port, GCS_SLOT_BASE + k))
            except Exception as exc:  # port in use: try the next slot
                last = str(exc)
        raise RuntimeError(f"no free loopback Zenoh slot for the GCS (base port {self.base_port}): {last}")


def target_from_args(args: Any) -> FleetTarget:
    """The FleetTarget of a gcs command's common flags (signing key read and checked here)."""
    key = None
    if getattr(args, "signing_key", None):
        from swarm_wire.mavlink_udp import read_signing_key

        key = read_signing_key(args.signing_key)  # ValueError: gcs exits 2 with the message
    return FleetTarget(base_port=args.base_port, fleet=args.fleet, sim_host=getattr(args, "sim_host", LOOPBACK),
                       signing_key=key, zenoh_connect=tuple(getattr(args, "zenoh_connect", None) or ()),
                       zenoh_tls=getattr(args, "zenoh_tls", None))
