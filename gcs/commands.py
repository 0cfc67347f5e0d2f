"""COMMAND_LONG and parameter requests to many drones at once (send to all, then collect answers)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs.link import GCS_COMPID, GCS_SYSID, DroneLink, LinkSet, M, decode_param_value, encode_param_value
from simulator.autopilot import modes

MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_DO_SET_MODE = 176
SETTABLE_MODES = ("POSCTL", "HOLD", "OFFBOARD", "LAND", "RTL", "TAKEOFF")
RESULT_NAMES = {k: v.name.removeprefix("MAV_RESULT_") for k, v in M.enums["MAV_RESULT"].items()
                if v.name != "MAV_RESULT_ENUM_END"}
STATUSTEXT_GRACE_S = 0.3  # after a refusal, how long to wait for the STATUSTEXT reason


@dataclass
class DroneResult:
    """Outcome for one drone: ok, a short status word and a human reason."""

    drone_id: int
    ok: bool
    status: str  # ACCEPTED, DENIED, ..., TIMEOUT, or for params OK / MISMATCH
    reason: str = ""
    value: float | None = None


def mode_params(name: str) -> tuple[float, float, float]:
    """DO_SET_MODE param1..3 (base mode flag, PX4 main, PX4 sub) for a mode name."""
    key = name.upper()
    if key not in modes.MODE_NAMES or key not in SETTABLE_MODES + ("POSITION", "LOITER"):
        raise ValueError(f"unknown mode {name!r}; known: {', '.join(SETTABLE_MODES)}")
    main, sub = modes.main_sub(modes.MODE_NAMES[key])
    return float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)


def _send_command(ln: DroneLink, cmd: int, params: tuple[float, ...], confirmation: int) -> None:
    p = list(params) + [0.0] * (7 - len(params))
    try:
        ln.mav.command_long_send(ln.sysid, M.MAV_COMP_ID_AUTOPILOT1, cmd, confirmation, *p)
    except OSError:
        pass


def run_command(links: LinkSet, cmd: int, params: tuple[float, ...] = (), timeout_s: float = 5.0,
                retry_s: float = 1.0,
                sender: Callable[[DroneLink, int], None] | None = None) -> list[DroneResult]:
    """Send one COMMAND_LONG to every link, retransmit (confirmation+1) every retry_s, collect acks.

    sender(link, confirmation), when given, sends the command instead (e.g. a per-drone COMMAND_INT,
    which has no confirmation field: it is retransmitted as is)."""
    acks: dict[int, int] = {}
    t_sent = time.monotonic()

    def on_msg(ln: DroneLink, msg: mavlink2.MAVLink_message) -> None:
        if msg.get_type() == "COMMAND_ACK" and msg.command == cmd and ln.drone_id not in acks:
            if getattr(msg, "target_system", 0) in (0, GCS_SYSID) and \
                    getattr(msg, "target_component", 0) in (0, GCS_COMPID):
                acks[ln.drone_id] = msg.result

    for ln in links:
        ln.handlers.append(on_msg)
    try:
        confirmation = {ln.drone_id: 0 for ln in links}
        next_send = {ln.drone_id: t_sent for ln in links}
        deadline = t_sent + timeout_s
        while len(acks) < len(links) and time.monotonic() < deadline:
            now = time.monotonic()
            for ln in links:
                if ln.drone_id not in acks and now >= next_send[ln.drone_id]:
                    if sender is not None:
                        sender(ln, min(confirmation[ln.drone_id], 255))
                    else:
                        _send_command(ln, cmd, params, min(confirmation[ln.drone_id], 255))
                    confirmation[ln.drone_id] += 1
                    next_send[ln.drone_id] = now + retry_s
            links.poll(0.02)
        refused = [i for i, r in acks.items() if r != M.MAV_RESULT_ACCEPTED]
        if refused:  # the endpoint sends the reason just before the ack; give a late one a moment
            links.wait_until(lambda: all(_reason(links.links[i], t_sent) for i in refused), STATUSTEXT_GRACE_S)
    finally:
        for ln in links:
            ln.handlers.remove(on_msg)
    out = []
    for ln in links:
        r = acks.get(ln.drone_id)
        if r is None:
            why = f"no COMMAND_ACK from drone {ln.drone_id} on udp {ln.address} after {timeout_s:g} s"
            out.append(DroneResult(ln.drone_id, False, "TIMEOUT", why))
        else:
            name = RESULT_NAMES.get(r, str(r))
            ok = r == M.MAV_RESULT_ACCEPTED
            out.append(DroneResult(ln.drone_id, ok, name, "" if ok else _reason(ln, t_sent)))
    return out


def _reason(ln: DroneLink, since: float) -> str:
    texts = [t for (ts, t) in ln.statustext if ts >= since - 0.05]
    return texts[-1] if texts else ""


def _param_collector(name: str, got: dict[int, tuple[float, int]]):
    def on_msg(ln: DroneLink, msg: mavlink2.MAVLink_message) -> None:
        if msg.get_type() == "PARAM_VALUE":
            pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
            if pid.split("\x00", 1)[0] == name:
                got[ln.drone_id] = (decode_param_value(msg.param_value, msg.param_type), msg.param_type)

    return on_msg


def _request_params(links: LinkSet, name: str, ids: list[int], timeout_s: float,
                    send: Callable[[DroneLink], None]) -> dict[int, tuple[float, int]]:
    got: dict[int, tuple[float, int]] = {}
    on_msg = _param_collector(name, got)
    for ln in links:
        ln.handlers.append(on_msg)
    try:
        deadline = time.monotonic() + timeout_s
        next_send = 0.0
        while any(i not in got for i in ids) and time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                for i in ids:
                    if i not in got:
                        send(links.links[i])
                next_send = time.monotonic() + 0.5
            links.poll(0.02)
    finally:
        for ln in links:
            ln.handlers.remove(on_msg)
    return got


def _read_send(name: str):
    def send(ln: DroneLink) -> None:
        try:
            ln.mav.param_request_read_send(ln.sysid, M.MAV_COMP_ID_AUTOPILOT1, name.encode(), -1)
        except OSError:
            pass

    return send


def _missing(ln: DroneLink, name: str, timeout_s: float) -> DroneResult:
    since = time.monotonic() - timeout_s - 1.0
    why = _reason(ln, since)
    return DroneResult(ln.drone_id, False, "TIMEOUT", why or f"no PARAM_VALUE for {name} from drone {ln.drone_id} "
                       f"on udp {ln.address} after {timeout_s:g} s")


def param_get(links: LinkSet, name: str, timeout_s: float = 3.0) -> list[DroneResult]:
    """PARAM_REQUEST_READ on every link; results carry the value."""
    got = _request_params(links, name, list(links.links), timeout_s, _read_send(name))
    return [DroneResult(ln.drone_id, True, "OK", value=got[ln.drone_id][0]) if ln.drone_id in got
            else _missing(ln, name, timeout_s) for ln in links]


def param_set(links: LinkSet, name: str, value: float, timeout_s: float = 3.0) -> list[DroneResult]:
    """Read the parameter's type, PARAM_SET it, and compare the PARAM_VALUE answer with `value`."""
    types = _request_params(links, name, list(links.links), timeout_s, _read_send(name))
    ids = list(types)
    t0 = time.monotonic()

    def send(ln: DroneLink) -> None:
        ptype = types[ln.drone_id][1]
        try:
            ln.mav.param_set_send(ln.sysid, M.MAV_COMP_ID_AUTOPILOT1, name.encode(),
                                  encode_param_value(value, ptype), ptype)
        except OSError:
            pass

    got = _request_params(links, name, ids, timeout_s, send) if ids else {}
    out = []
    for ln in links:
        i = ln.drone_id
        if i not in types or i not in got:
            out.append(_missing(ln, name, timeout_s))
            continue
        v = got[i][0]
        if math.isclose(v, value, rel_tol=1e-6, abs_tol=1e-6):
            out.append(DroneResult(i, True, "OK", value=v))
        else:
            why = _reason(ln, t0) or f"drone kept {name} = {v:g}"
            out.append(DroneResult(i, False, "REFUSED", why, value=v))
    return out
