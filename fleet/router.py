"""`fleet router`: the Zenoh router of a fleet spread over several hosts.

A Zenoh session in router mode that listens on the given endpoints (multicast scouting off:
nothing joins but through these endpoints); the simulator, the companion hosts and the GCS are its
clients (`--zenoh-connect tcp/HOST:7447`). Any zenohd with the same listen endpoints does the same
job. It prints one line when it listens, one per client session that comes or goes, and runs until
SIGTERM or SIGINT.
"""

from __future__ import annotations

import signal
import threading
import time

from swarm_wire.zenoh_session import ZenohConfig, open_session, zenoh_error_text

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def run_router(listen: list[str], log=print) -> int:
    """Serve until a signal; 2 with a one-line error when the endpoints cannot be opened."""
    try:
        session = open_session(ZenohConfig(mode="router", listen=tuple(listen)))
    except Exception as exc:  # zenoh's own error types
        log(f"fleet router: error: cannot listen on {', '.join(listen)}: {zenoh_error_text(exc)} (a port in use, "
            "or an address this host does not have?)")
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    log(f"fleet router: listening on {', '.join(listen)} (zid {session.info.zid()})")
    known: dict[str, str] = {}
    try:
        while not stop.wait(0.5):
            now = {str(t.zid): str(t.whatami) for t in session.info.transports()}
            for z in sorted(now.keys() - known.keys()):
                log(f"fleet router: {time.strftime('%H:%M:%S')} {now[z]} {z} joined ({len(now)} connected)")
            for z in sorted(known.keys() - now.keys()):
                log(f"fleet router: {time.strftime('%H:%M:%S')} {known[z]} {z} left ({len(now)} connected)")
            known = now
    finally:
        session.close()
    return 0
