"""The channel between `fleet up` (the supervisor) and each `fleet host` process it starts.

- Settings in: the scenario and the flags are read and validated once (resolve_settings, by `fleet
  up`, or by the `gcs demo` that starts `fleet up --settings-stdin`), and the resolved companion
  settings go as one JSON document to each host's stdin (`fleet host --settings-stdin`); no host
  parses the scenario file again.
- Status out: the host writes one JSON line per hosted drone to an inherited pipe (`--status-fd N`):
  {"drone": i, "ready": true} once the drone heard the simulator's truth and a neighbour, or
  {"drone": i, "failed": "why"}. The human-readable READY/FAILED lines stay in the host's log;
  nothing reads them back.
- The supervisor keeps what it heard in the fleet state file (per host "ready" and "failed"), which
  is what other processes (`fleet restart`, `gcs demo`) wait on.
Stdlib only: the launcher stays light.
"""

from __future__ import annotations

import json
import os
from typing import IO, Any


class StatusWriter:
    """Host side of the status pipe; a missing fd (a host started by hand) writes nothing, and a
    supervisor that went away (EPIPE) is ignored: the host dies with it anyway (PR_SET_PDEATHSIG)."""

    def __init__(self, fd: int | None) -> None:
        self._fd = fd

    def _send(self, msg: dict[str, Any]) -> None:
        if self._fd is None:
            return
        try:
            os.write(self._fd, (json.dumps(msg) + "\n").encode())
        except OSError:
            self._fd = None

    def ready(self, drone: int) -> None:
        self._send({"drone": drone, "ready": True})

    def failed(self, drone: int, why: str) -> None:
        self._send({"drone": drone, "failed": why})


class StatusReader:
    """Supervisor side: the read end of one host's status pipe, drained without blocking."""

    def __init__(self, fd: int) -> None:
        os.set_blocking(fd, False)
        self._fd: int | None = fd
        self._partial = b""
        self.ready: set[int] = set()
        self.failed: dict[int, str] = {}
        self.bad_lines = 0  # lines that are not a status message (counted, never applied)

    def poll(self) -> bool:
        """Read what the host wrote since the last poll; True when ready/failed changed."""
        changed = False
        while self._fd is not None:
            try:
                chunk = os.read(self._fd, 65536)
            except BlockingIOError:
                break
            except OSError:
                chunk = b""
            if not chunk:  # the host exited (EOF)
                self.close()
                break
            *lines, self._partial = (self._partial + chunk).split(b"\n")
            for line in lines:
                changed |= self._apply(line)
        return changed

    def _apply(self, line: bytes) -> bool:
        try:
            msg = json.loads(line)
            drone = int(msg["drone"])
        except (ValueError, KeyError, TypeError):
            self.bad_lines += 1
            return False
        if msg.get("ready") is True:
            self.ready.add(drone)
        elif isinstance(msg.get("failed"), str):
            self.failed[drone] = msg["failed"]
        else:
            self.bad_lines += 1
            return False
        return True

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def resolve_settings(sc: Any, controller: str | None = None, drones: int | None = None, seed: int | None = None,
                     control_hz: float | None = None, range_m: float | None = None, dropout: float | None = None,
                     latency_ms: float | None = None, jitter_ms: float | None = None) -> dict[str, Any]:
    """The companion settings (CompanionConfig keyword arguments) from a parsed scenario (or None) and
    the flags that override it (None: the scenario's). ValueError without a controller or with an
    unknown one."""
    out: dict[str, Any] = {"controller": None, "controller_params": {}, "n_drones": 1, "seed": 0,
                           "control_rate_hz": 50.0, "link": {}}
    if sc is not None:
        out.update(controller=sc.controller.name, controller_params=dict(sc.controller.params),
                   n_drones=sc.fleet.n_drones, seed=sc.fleet.seed, control_rate_hz=sc.fleet.rate_hz)
        out["link"] = {"range_m": sc.fleet.range_m, "p_loss": sc.fleet.dropout,
                       "latency_s": sc.fleet.latency_ms / 1000.0, "jitter_s": sc.fleet.jitter_ms / 1000.0}
    if controller:
        if out["controller"] and controller != out["controller"]:
            out["controller_params"] = {}
        out["controller"] = controller
    if out["controller"] is None:
        raise ValueError("give --controller NAME or --scenario FILE")
    from fleet.controllers import load_all

    known = load_all()
    if out["controller"] not in known:
        raise ValueError(f"unknown controller {out['controller']!r}; known: {', '.join(sorted(known))}")
    if drones:
        out["n_drones"] = drones
    if seed is not None:
        out["seed"] = seed
    if control_hz:
        out["control_rate_hz"] = control_hz
    link = out["link"]
    for key, val in (("range_m", range_m), ("p_loss", dropout),
                     ("latency_s", None if latency_ms is None else latency_ms / 1000.0),
                     ("jitter_s", None if jitter_ms is None else jitter_ms / 1000.0)):
        if val is not None:
            link[key] = val
    return out


def read_settings(stream: IO[str]) -> dict[str, Any]:
    """`fleet host --settings-stdin`: the supervisor's resolved companion settings; ValueError if they
    are not a JSON object with the fields resolve_settings produces."""
    s = json.load(stream)
    if not isinstance(s, dict):
        raise ValueError("companion settings on stdin are not a JSON object")
    missing = {"controller", "controller_params", "n_drones", "seed", "control_rate_hz", "link"} - set(s)
    if missing:
        raise ValueError(f"companion settings on stdin lack {sorted(missing)}")
    return s


def host_ready(entry: dict) -> set[int]:
    """The drones one host entry of a fleet state file records as READY (from its status pipe)."""
    return {int(i) for i in entry.get("ready") or []}


def host_failed(entry: dict) -> dict[int, str]:
    """The drones one host entry of a fleet state file records as FAILED, with the reason."""
    return {int(i): str(w) for i, w in (entry.get("failed") or {}).items()}


def ready_in_state(state: dict) -> set[int]:
    """Drones a fleet state file records as READY, over all its hosts."""
    return {i for entry in (state.get("hosts") or {}).values() for i in host_ready(entry)}
