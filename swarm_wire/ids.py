"""Drone id lists as people read them in log lines and reports."""

from __future__ import annotations

from collections.abc import Iterable


def id_ranges(ids: Iterable[int]) -> str:
    """'drone 3', 'drones 0-4', 'drones 0-2,5' (for log lines)."""
    s = sorted(ids)
    parts, k = [], 0
    while k < len(s):
        j = k
        while j + 1 < len(s) and s[j + 1] == s[j] + 1:
            j += 1
        parts.append(str(s[k]) if j == k else f"{s[k]}-{s[j]}")
        k = j + 1
    return ("drone " if len(s) == 1 else "drones ") + ",".join(parts)
