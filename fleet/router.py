"""`fleet router`: the Zenoh router of a fleet spread over several hosts.

A Zenoh session in router mode that listens on the given endpoints (multicast scouting off:
nothing joins but through these endpoints); the simulator, the companion hosts and the GCS are its
clients (`--zenoh-connect tcp/HOST:7447`, or `tls/HOST:7447`). Any zenohd with the same
configuration does the same job.

Beyond loopback it listens only with TLS and access control (`--zenoh-tls DIR` from `fleet keys`)
unless told `--insecure`: mutual TLS keeps out whoever has no certificate of the fleet CA, and the
access control (`fleet_access_control`, default deny) lets each part put only its own keys, so a
stolen companion certificate cannot speak for the simulator, the GCS or another computer's drones.
Zenoh drops a refused message silently; the router counts every refusal from Zenoh's own
access-control log (its trace lines, read from this process's output) and reports them at most
once a second per sender, key and action. It prints one line when it listens and one per session
that comes or goes, and runs until SIGTERM or SIGINT.
"""

from __future__ import annotations

import os
import re
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from fleet.keys import FleetLayout
from swarm_wire.tls import load_identity
from swarm_wire.zenoh_session import ZenohConfig, loopback_endpoint, open_session, zenoh_error_text, zenoh_exposure

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
ACL_LOG_TARGET = "zenoh::net::routing::interceptor::access_control"
TLS_LOG_TARGET = "zenoh_link_tls"
_REFUSAL = re.compile(r"CertCommonName\(([^)]*)\).*? is unauthorized to (.+?) \((ingress|egress)\) on (\S+)")
_TLS_REFUSAL = re.compile(r"zenoh_link_tls\S*:\s*(.*?)(?:\. Hint|$)")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def fleet_access_control(layout: FleetLayout) -> dict[str, Any]:
    """The router's Zenoh access control for a fleet (default deny). Every part may subscribe, query and
    receive on the fleet's keys; what each may put, reply or serve is its own: the simulator its truth,
    clock status, barrier and view; the GCS the mission and clock commands; a companion computer its
    drones' keys (state, stats, mission acks) and its hosts' (tick marks, hellos, mission states; a host
    is named by its first drone, so its keys fall in the same range)."""
    f = f"swarm/{layout.fleet}"

    def rule(rid: str, messages: list[str], keys: list[str], flows: tuple[str, ...] = ("ingress",)) -> dict:
        return {"id": rid, "permission": "allow", "flows": list(flows), "messages": messages, "key_exprs": keys}

    own = ["put", "reply", "declare_queryable"]
    rules = [rule("everyone-listens", ["declare_subscriber", "query"], [f"{f}/**"], ("ingress", "egress")),
             rule("everyone-hears", ["put", "reply", "declare_queryable"], [f"{f}/**"], ("egress",)),
             rule("sim-speaks", own, [f"{f}/truth", f"{f}/sim/clock_status", f"{f}/sim/barrier", f"{f}/sim/view"]),
             rule("gcs-speaks", ["put"], [f"{f}/mission", f"{f}/sim/clock"])]
    subjects = [{"id": "fleet", "cert_common_names": ["sim", "gcs", *sorted(layout.companions)]},
                {"id": "sim", "cert_common_names": ["sim"]}, {"id": "gcs", "cert_common_names": ["gcs"]}]
    policies = [{"rules": ["everyone-listens", "everyone-hears"], "subjects": ["fleet"]},
                {"rules": ["sim-speaks"], "subjects": ["sim"]}, {"rules": ["gcs-speaks"], "subjects": ["gcs"]}]
    for cn, (lo, hi) in sorted(layout.companions.items()):
        keys = [k for i in range(lo, hi + 1) for k in (f"{f}/drone/{i}/**", f"{f}/host/{i}/**")]
        rules.append(rule(f"{cn}-speaks", own, keys))
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append({"rules": [f"{cn}-speaks"], "subjects": [cn]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


class RefusalLog:
    """Counts the access-control refusals in Zenoh's log lines; one summary line per second per
    (sender, action, key), the first at once."""

    def __init__(self, log: Callable[[str], None]) -> None:
        self.log = log
        self.counts: Counter[tuple[str, str, str]] = Counter()
        self._pending: Counter[tuple[str, str, str]] = Counter()
        self._next_wall: dict[tuple[str, str, str], float] = {}
        self._lock = threading.Lock()

    def line(self, text: str) -> bool:
        """Take one log line; True if it was the access control's (a refusal is counted, the rest dropped)
        or a refused TLS handshake (counted)."""
        plain = _ANSI.sub("", text)
        tls = _TLS_REFUSAL.search(plain) if TLS_LOG_TARGET in plain and "WARN" in plain else None
        if tls is not None:  # a peer without a certificate of the fleet CA
            k = ("", "TLS connection", f"({tls.group(1)})")
        elif ACL_LOG_TARGET in plain:
            m = _REFUSAL.search(plain)
            if m is None:
                return True
            k = (m.group(1), m.group(2), f"on {m.group(4)}")
        else:
            return False
        with self._lock:
            self.counts[k] += 1
            self._pending[k] += 1
        self.flush()
        return True

    def flush(self) -> None:
        now = time.monotonic()
        with self._lock:
            due = [k for k, n in self._pending.items() if n and now >= self._next_wall.get(k, 0.0)]
            out = [(k, self._pending.pop(k), self.counts[k]) for k in due]
            for k in due:
                self._next_wall[k] = now + 1.0
        for (who, action, what), n, total in out:
            self.log(f"fleet router: refused {n} {action}(s) from {who or 'peers without a fleet certificate'} "
                     f"{what} ({total} so far)")


def _capture_zenoh_log(on_line: Callable[[str], bool]) -> None:
    """Route this process's standard output, where Zenoh's log goes, through on_line; lines it does not
    take go on to the original standard output, where Python's own prints now go directly."""
    r, w = os.pipe()
    original = os.dup(1)
    os.dup2(w, 1)
    os.close(w)
    sys.stdout = os.fdopen(os.dup(original), "w", buffering=1)

    def pump() -> None:
        with os.fdopen(r, "r", errors="replace") as fh:
            for text in fh:
                if not on_line(text):
                    os.write(original, text.encode())

    threading.Thread(target=pump, name="zenoh-log", daemon=True).start()


def run_router(listen: list[str], tls_dir: str | None = None, insecure: bool = False,
               log: Callable[[str], None] = print) -> int:
    """Serve until a signal; 2 with a one-line error when the endpoints cannot be opened."""
    why = zenoh_exposure(listen, [], tls_dir, insecure)
    if why is not None:
        log(f"fleet router: error: {why}")
        return 2
    tls = acl = None
    refusals = None
    if tls_dir is not None:
        try:
            tls = load_identity(tls_dir, "router")
            layout = FleetLayout.read(tls_dir)
        except ValueError as exc:
            log(f"fleet router: error: {exc}")
            return 2
        acl = fleet_access_control(layout)
        refusals = RefusalLog(log)
        import zenoh

        os.environ["RUST_LOG"] = f"{os.environ.get('RUST_LOG') or 'warn'},{ACL_LOG_TARGET}=trace"
        _capture_zenoh_log(refusals.line)
        zenoh.init_log_from_env_or("warn")
    if any(not loopback_endpoint(ep) for ep in listen) and tls is None:
        log(f"fleet router: WARNING: --insecure: listening on {', '.join(listen)} without TLS or access control; "
            "anyone who reaches it can read and write every key of the fleet")
    try:
        session = open_session(ZenohConfig(mode="router", listen=tuple(listen), tls=tls, access_control=acl))
    except Exception as exc:  # zenoh's own error types
        log(f"fleet router: error: cannot listen on {', '.join(listen)}: {zenoh_error_text(exc)} (a port in use, "
            "or an address this host does not have?)")
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    how = f"TLS and access control for fleet {layout.fleet!r}" if tls is not None else "no TLS"
    log(f"fleet router: listening on {', '.join(listen)} ({how}; zid {session.info.zid()})")
    known: dict[str, str] = {}
    try:
        while not stop.wait(0.5):
            now = {str(t.zid): str(t.whatami) for t in session.info.transports()}
            for z in sorted(now.keys() - known.keys()):
                log(f"fleet router: {time.strftime('%H:%M:%S')} {now[z]} {z} joined ({len(now)} connected)")
            for z in sorted(known.keys() - now.keys()):
                log(f"fleet router: {time.strftime('%H:%M:%S')} {known[z]} {z} left ({len(now)} connected)")
            known = now
            if refusals is not None:
                refusals.flush()
    finally:
        session.close()
    return 0
