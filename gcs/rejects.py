"""Rejected-input counts per drone for `gcs status` / `gcs watch`: what an operator needs to see an
attack or a fault (a UDP flood on a drone's port, garbage on the fleet's Zenoh keys).

- MAVLink: the drone's own endpoint counters (docs/mavlink.md "Counters"), read as the read-only
  parameters LNK_* (PARAM_REQUEST_READ; every client of the endpoint sees the PARAM_VALUE answers).
- Bus: the companion's stats (`rejected`: every bad state, truth, mission, tick and hello sample
  its host dropped, by source and reason; fleet/bus/host_bus.py).
"""

from __future__ import annotations

from typing import Any

from gcs.link import DroneLink, LinkSet, decode_param_value

# LNK_* parameter -> endpoint counter: frames the drone's endpoint rejected
MAVLINK_REJECTS: dict[str, str] = {
    "LNK_BAD_CRC": "bad_crc", "LNK_PARSE_ERR": "parse_errors", "LNK_UNKNOWN_ID": "unknown_msgid",
    "LNK_UNSIGNED": "unsigned_rejected", "LNK_BAD_SIG": "bad_signature", "LNK_REJ_SP": "rejected_setpoints",
    "LNK_REJ_CMD": "rejected_commands", "LNK_REJ_PARAM": "rejected_params",
}


class LinkCounters:
    """The MAVLink reject counters of every drone of a LinkSet, refreshed by request()."""

    def __init__(self, links: LinkSet) -> None:
        self.links = links
        self.values: dict[int, dict[str, int]] = {}  # drone -> counter -> value
        for ln in links:
            ln.handlers.append(self._on_msg)

    def _on_msg(self, ln: DroneLink, msg: Any) -> None:
        if msg.get_type() != "PARAM_VALUE":
            return
        name = msg.param_id.split("\x00", 1)[0] if isinstance(msg.param_id, str) else ""
        key = MAVLINK_REJECTS.get(name)
        if key is not None:
            self.values.setdefault(ln.drone_id, {})[key] = int(decode_param_value(msg.param_value, msg.param_type))

    def request(self) -> None:
        """Ask every drone for its reject counters (answers arrive through the links' poll)."""
        for ln in self.links:
            for name in MAVLINK_REJECTS:
                try:
                    ln.mav.param_request_read_send(ln.sysid, 1, name.encode(), -1)
                except OSError:
                    pass

    def complete(self, drone_id: int) -> bool:
        return len(self.values.get(drone_id, {})) == len(MAVLINK_REJECTS)

    def mavlink(self, drone_id: int) -> dict[str, int] | None:
        v = self.values.get(drone_id)
        return dict(v) if v else None


def bus_rejects(stats: dict | None) -> dict[str, dict[str, int]] | None:
    """{source: {reason: count}} (non-zero only) from one companion's stats, None without stats."""
    if stats is None:
        return None
    rej = stats.get("rejected")
    if not isinstance(rej, dict):  # an older companion: its state and truth rejects only
        rej = {"state": stats.get("invalid") or {}, "truth": stats.get("truth_invalid") or {}}
    out: dict[str, dict[str, int]] = {}
    for src, reasons in rej.items():
        if isinstance(reasons, dict):
            nz = {str(r): int(n) for r, n in reasons.items() if isinstance(n, int | float) and n}
            if nz:
                out[str(src)] = nz
    return out


def rejected_fields(drone_id: int, stats: dict[int, dict], counters: LinkCounters | None) -> dict[str, Any]:
    """The status row's rejected_mavlink, rejected_bus (totals, null when unknown) and rejected (by reason)."""
    mav = counters.mavlink(drone_id) if counters is not None else None
    bus = bus_rejects(stats.get(drone_id))
    return {"rejected_mavlink": None if mav is None else sum(mav.values()),
            "rejected_bus": None if bus is None else sum(sum(r.values()) for r in bus.values()),
            "rejected": {"mavlink": {k: v for k, v in (mav or {}).items() if v}, "bus": bus or {}}}
