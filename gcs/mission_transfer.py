"""The MAVLink mission microservice, GCS side: upload, download and clear for MISSION/FENCE/RALLY.

`Upload`, `Download` and `Clear` are pure state machines (messages and times in, messages to send
out), one per drone and transfer; `run_transfers` drives one per selected drone over gcs/link.py's
links, all at once. The protocol (mavlink.io "Mission Protocol"):

- upload: MISSION_COUNT -> the drone asks MISSION_REQUEST_INT (or the legacy MISSION_REQUEST) per
  seq -> each is answered with MISSION_ITEM_INT (also for MISSION_REQUEST: PX4 and QGC speak the
  INT form whenever the autopilot has MAV_PROTOCOL_CAPABILITY_MISSION_INT, which ours announces)
  -> MISSION_ACK. No answer within `timeout_s`: MISSION_COUNT again before the first request, the
  last item again after it, at most `retries` times, then TIMEOUT. A request for a seq beyond the
  count is ignored (as the spec says a sender does).
- download: MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT per seq, in order ->
  MISSION_ITEM_INT (a legacy MISSION_ITEM is converted) -> our MISSION_ACK ACCEPTED. Timeouts
  re-send the pending request.
- clear: MISSION_CLEAR_ALL -> MISSION_ACK, re-sent on timeout.

Every message carries `mission_type`; one of another type is not ours and is ignored. A
MISSION_ACK with an error ends the transfer: the result names it (MAV_MISSION_UNSUPPORTED, ...) and
the seq of the last item sent, so a refused item is found in the plan.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from gcs.link import GCS_COMPID, GCS_SYSID, DroneLink, LinkSet, M
from gcs.plan import FRAME_MISSION, GLOBAL_FRAMES, MISSION_TYPE_NAMES, MissionItemInt

DEFAULT_TIMEOUT_S = 1.0  # per protocol step (the spec's default is 1.5 s; local UDP answers in ms)
DEFAULT_RETRIES = 5
AUTOPILOT_COMPID = M.MAV_COMP_ID_AUTOPILOT1
RESULT_NAMES = {k: v.name for k, v in M.enums["MAV_MISSION_RESULT"].items()}


def result_name(code: int) -> str:
    return RESULT_NAMES.get(code, f"MAV_MISSION_RESULT({code})")


@dataclass
class TransferResult:
    """How one drone's transfer ended: ok, a status word, a reason; items for a download."""

    ok: bool
    status: str  # ACCEPTED, TIMEOUT, or a MAV_MISSION_* name without its prefix
    reason: str = ""
    items: list[MissionItemInt] = field(default_factory=list)


class _Machine:
    """Shared timeout/retry bookkeeping; subclasses implement start/on_message/_on_timeout."""

    kind = ""

    def __init__(self, sysid: int, mission_type: int, timeout_s: float = DEFAULT_TIMEOUT_S,
                 retries: int = DEFAULT_RETRIES) -> None:
        self.sysid = sysid
        self.mission_type = mission_type
        self.timeout_s = timeout_s
        self.retries = retries
        self.result: TransferResult | None = None
        self._deadline = 0.0
        self._tries = 0

    @property
    def done(self) -> bool:
        return self.result is not None

    @property
    def what(self) -> str:
        return f"{self.kind} {MISSION_TYPE_NAMES.get(self.mission_type, self.mission_type)}"

    def _arm(self, now: float, progressed: bool) -> None:
        if progressed:
            self._tries = 0
        self._deadline = now + self.timeout_s

    def _finish(self, ok: bool, status: str, reason: str = "", items: list[MissionItemInt] | None = None) -> list:
        self.result = TransferResult(ok, status, reason, items or [])
        return []

    def start(self, now: float) -> list[Any]:
        """The first messages of the transfer."""
        raise NotImplementedError

    def on_message(self, msg: Any, now: float) -> list[Any]:
        """Messages to send in answer to msg (one of the drone's)."""
        raise NotImplementedError

    def on_time(self, now: float) -> list[Any]:
        """Messages to send because the peer was silent too long (retries), or [] if nothing is due."""
        if self.done or now < self._deadline:
            return []
        if self._tries >= self.retries:
            return self._finish(False, "TIMEOUT", f"{self.what}: no answer after {self.retries} retries of "
                                                  f"{self.timeout_s:g} s ({self._waiting()})")
        self._tries += 1
        self._deadline = now + self.timeout_s
        return self._on_timeout()

    def _ours(self, msg: Any) -> bool:
        if getattr(msg, "mission_type", 0) != self.mission_type:
            return False
        return getattr(msg, "target_system", GCS_SYSID) in (0, GCS_SYSID) and \
            getattr(msg, "target_component", GCS_COMPID) in (0, GCS_COMPID)

    def _ack(self, msg: Any, where: str) -> list[Any]:
        if msg.type == M.MAV_MISSION_ACCEPTED:
            return self._finish(True, "ACCEPTED")
        name = result_name(msg.type)
        return self._finish(False, name.removeprefix("MAV_MISSION_"), f"{self.what}: {name}{where}")

    def _waiting(self) -> str:
        return ""

    def _on_timeout(self) -> list[Any]:
        return []


class Upload(_Machine):
    """Send `items` (seq 0..n-1 in order) as one mission_type list."""

    kind = "upload"

    def __init__(self, sysid: int, items: Sequence[MissionItemInt], mission_type: int,
                 timeout_s: float = DEFAULT_TIMEOUT_S, retries: int = DEFAULT_RETRIES) -> None:
        super().__init__(sysid, mission_type, timeout_s, retries)
        if any(it.mission_type != mission_type for it in items):
            raise ValueError(f"upload of mission_type {mission_type}: an item has another mission_type")
        self.items = [it._replace(seq=k) for k, it in enumerate(items)]
        self.last_sent: int | None = None
        self.requested: set[int] = set()

    def _count(self) -> Any:
        return M.MAVLink_mission_count_message(self.sysid, AUTOPILOT_COMPID, len(self.items), self.mission_type)

    def _item(self, seq: int) -> Any:
        it = self.items[seq]
        return M.MAVLink_mission_item_int_message(self.sysid, AUTOPILOT_COMPID, seq, it.frame, it.command,
                                                  it.current, it.autocontinue, it.param1, it.param2, it.param3,
                                                  it.param4, it.x, it.y, it.z, self.mission_type)

    def start(self, now: float) -> list[Any]:
        self._arm(now, True)
        return [self._count()]

    def on_message(self, msg: Any, now: float) -> list[Any]:
        if self.done or not self._ours(msg):
            return []
        t = msg.get_type()
        if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            seq = int(msg.seq)
            if not 0 <= seq < len(self.items):
                return []
            self._arm(now, seq not in self.requested)
            self.requested.add(seq)
            self.last_sent = seq
            return [self._item(seq)]
        if t == "MISSION_ACK":
            if msg.type == M.MAV_MISSION_ACCEPTED and len(self.requested) < len(self.items):
                return self._finish(False, "INCOMPLETE", f"{self.what}: MISSION_ACK ACCEPTED after "
                                                         f"{len(self.requested)} of {len(self.items)} items")
            where = "" if self.last_sent is None else f" (last item sent: seq {self.last_sent})"
            return self._ack(msg, where)
        return []

    def _on_timeout(self) -> list[Any]:
        return [self._count()] if self.last_sent is None else [self._item(self.last_sent)]

    def _waiting(self) -> str:
        return "no MISSION_REQUEST" if self.last_sent is None else f"after item {self.last_sent}"


class Download(_Machine):
    """Read one mission_type list from the drone."""

    kind = "download"

    def __init__(self, sysid: int, mission_type: int, timeout_s: float = DEFAULT_TIMEOUT_S,
                 retries: int = DEFAULT_RETRIES) -> None:
        super().__init__(sysid, mission_type, timeout_s, retries)
        self.count: int | None = None
        self.items: list[MissionItemInt] = []

    def _request(self) -> Any:
        if self.count is None:
            return M.MAVLink_mission_request_list_message(self.sysid, AUTOPILOT_COMPID, self.mission_type)
        return M.MAVLink_mission_request_int_message(self.sysid, AUTOPILOT_COMPID, len(self.items), self.mission_type)

    def _ack_msg(self) -> Any:
        return M.MAVLink_mission_ack_message(self.sysid, AUTOPILOT_COMPID, M.MAV_MISSION_ACCEPTED, self.mission_type)

    def start(self, now: float) -> list[Any]:
        self._arm(now, True)
        return [self._request()]

    def on_message(self, msg: Any, now: float) -> list[Any]:
        if self.done or not self._ours(msg):
            return []
        t = msg.get_type()
        if t == "MISSION_COUNT" and self.count is None:
            self.count = int(msg.count)
            self._arm(now, True)
            if self.count == 0:
                self._finish(True, "ACCEPTED")
                return [self._ack_msg()]
            return [self._request()]
        if t in ("MISSION_ITEM_INT", "MISSION_ITEM") and self.count is not None and msg.seq == len(self.items):
            self.items.append(_as_int_item(msg, self.mission_type))
            self._arm(now, True)
            if len(self.items) == self.count:
                self._finish(True, "ACCEPTED", items=self.items)
                return [self._ack_msg()]
            return [self._request()]
        if t == "MISSION_ACK" and msg.type != M.MAV_MISSION_ACCEPTED:
            return self._ack(msg, f" (at seq {len(self.items)})")
        return []

    def _on_timeout(self) -> list[Any]:
        return [self._request()]

    def _waiting(self) -> str:
        return "no MISSION_COUNT" if self.count is None else f"item {len(self.items)} of {self.count}"


class Clear(_Machine):
    kind = "clear"

    def start(self, now: float) -> list[Any]:
        self._arm(now, True)
        return self._on_timeout()

    def on_message(self, msg: Any, now: float) -> list[Any]:
        if self.done or not self._ours(msg) or msg.get_type() != "MISSION_ACK":
            return []
        return self._ack(msg, "")

    def _on_timeout(self) -> list[Any]:
        return [M.MAVLink_mission_clear_all_message(self.sysid, AUTOPILOT_COMPID, self.mission_type)]


def _as_int_item(msg: Any, mission_type: int) -> MissionItemInt:
    """MISSION_ITEM_INT as is; a legacy float MISSION_ITEM with global x/y in degrees -> degE7."""
    x, y = msg.x, msg.y
    if msg.get_type() == "MISSION_ITEM":
        if msg.frame in GLOBAL_FRAMES:
            x, y = int(round(x * 1e7)), int(round(y * 1e7))
        elif msg.frame == FRAME_MISSION:
            x, y = int(round(x)), int(round(y))
    return MissionItemInt(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
                          float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4), int(x), int(y),
                          float(msg.z), mission_type)


# ---- driver over gcs/link.py -----------------------------------------------------------------------
def run_transfers(links: LinkSet, make: Callable[[DroneLink], _Machine],
                  overall_timeout_s: float = 30.0) -> dict[int, TransferResult]:
    """One state machine per link, driven concurrently; returns each drone's result."""
    machines = {ln.drone_id: make(ln) for ln in links}

    def send(ln: DroneLink, msgs: list[Any]) -> None:
        for m in msgs:
            try:
                ln.mav.send(m)
            except OSError:
                pass  # nothing listening (ICMP): the timeout reports it

    def on_msg(ln: DroneLink, msg: Any) -> None:
        mc = machines.get(ln.drone_id)
        if mc is not None:
            send(ln, mc.on_message(msg, time.monotonic()))

    for ln in links:
        ln.handlers.append(on_msg)
    try:
        now = time.monotonic()
        for ln in links:
            send(ln, machines[ln.drone_id].start(now))
        deadline = now + overall_timeout_s
        while not all(mc.done for mc in machines.values()) and time.monotonic() < deadline:
            links.poll(0.02)
            now = time.monotonic()
            for ln in links:
                send(ln, machines[ln.drone_id].on_time(now))
    finally:
        for ln in links:
            ln.handlers.remove(on_msg)
    out = {}
    for ln in links:
        mc = machines[ln.drone_id]
        out[ln.drone_id] = mc.result or TransferResult(False, "TIMEOUT", f"{mc.what}: not finished after "
                                                                          f"{overall_timeout_s:g} s")
    return out
