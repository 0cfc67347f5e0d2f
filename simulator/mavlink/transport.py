"""The UDP side of a drone's MAVLink endpoint, with no MAVLink semantics: where frames go (configured
outputs from templates, clients that sent a valid frame within a timeout) and how one tick's frames
are packed into datagrams (at most max_datagram_bytes each, as PX4 does) and sent. endpoint.py
decides what the frames are; this module only moves bytes."""

from __future__ import annotations

import re
import socket

_OUTPUT_RE = re.compile(r"\{\s*(?:(\d+)\s*\+\s*)?(i|sysid)\s*\}")


def expand_output(template: str, i: int) -> tuple[str, int]:
    """'host:port' template for drone i -> (host, port). '{i}', '{sysid}', '{N+i}', '{N+sysid}' expand."""
    def sub(m: re.Match[str]) -> str:
        base = int(m.group(1) or 0)
        return str(base + (i if m.group(2) == "i" else i + 1))

    text = _OUTPUT_RE.sub(sub, str(template))
    host, sep, port_s = text.rpartition(":")
    if not sep or not host or not port_s.isdigit() or not 0 < int(port_s) < 65536:
        raise ValueError(f"output {template!r} must be 'host:port' (port 1..65535, '{{15000+i}}' allowed)")
    return host, int(port_s)


def pack_datagrams(frames: list[bytes], max_bytes: int) -> list[bytes]:
    """Frames in order, joined into datagrams of at most max_bytes (a larger frame goes alone);
    max_bytes <= 0: one frame per datagram."""
    if max_bytes <= 0 or len(frames) <= 1:
        return frames
    chunks: list[bytes] = []
    cur: list[bytes] = []
    size = 0
    for f in frames:
        if cur and size + len(f) > max_bytes:
            chunks.append(b"".join(cur))
            cur, size = [], 0
        cur.append(f)
        size += len(f)
    chunks.append(b"".join(cur))
    return chunks


def send_datagrams(sock: socket.socket, dests: list[tuple[str, int]], chunks: list[bytes]) -> int:
    """Every datagram to every destination; returns how many sends failed (never raises)."""
    errors = 0
    for dest in dests:
        for ch in chunks:
            try:
                sock.sendto(ch, dest)
            except OSError:
                errors += 1
    return errors


def drop_silent_clients(clients: dict[tuple[str, int], float], wall_s: float, timeout_s: float) -> bool:
    """Remove the clients last heard more than timeout_s ago (wall); True when any was removed."""
    stale = [a for a, t in clients.items() if wall_s - t > timeout_s]
    for a in stale:
        del clients[a]
    return bool(stale)
