"""Counted, rate-limited logging of bad input (garbage or hostile payloads on the fleet's keys).

A flood of bad messages must not become a flood of log lines (one line per message filled a disk:
3,247 lines per companion in 5 s under a garbage flood on the mission key). `BadInput` counts
every bad message by (source, reason) and logs at most one line per `period_s` per reason: the
first bad message of a reason at once, later ones as a summary with the count since the last
line and the total. `flush()` (called from the event loop) emits the summary of a flood that
stopped, so no count is lost from the log. The counts are also published (bus stats,
`gcs status --json`).
"""

from __future__ import annotations

import time
from collections.abc import Callable


def _clean(text: str, limit: int = 120) -> str:
    """One short printable line from arbitrary (hostile) text."""
    out = "".join(ch if ch.isprintable() else "?" for ch in str(text)[:limit])
    return out + ("..." if len(str(text)) > limit else "")


class BadInput:
    """Count bad input by source and reason; log a summary at most once per period_s per reason."""

    def __init__(self, emit: Callable[[str], None], period_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.emit = emit
        self.period_s = period_s
        self.clock = clock
        self.counts: dict[str, dict[str, int]] = {}  # source -> reason -> total
        self._since: dict[tuple[str, str], int] = {}  # not yet in a log line
        self._last_line: dict[tuple[str, str], float] = {}  # wall time of the last line
        self._detail: dict[tuple[str, str], str] = {}

    def note(self, source: str, reason: str, detail: str = "", n: int = 1) -> None:
        """n bad messages from `source` (e.g. "mission", "state") rejected for `reason`."""
        by_reason = self.counts.setdefault(source, {})
        by_reason[reason] = by_reason.get(reason, 0) + n
        key = (source, reason)
        self._since[key] = self._since.get(key, 0) + n
        if detail:
            self._detail[key] = detail
        last = self._last_line.get(key)
        if last is None or self.clock() - last >= self.period_s:
            self._line(key)

    def flush(self) -> None:
        """Log the pending summaries whose period has passed (cheap when there are none)."""
        if not self._since:
            return
        now = self.clock()
        for key in [k for k in self._since if now - self._last_line.get(k, -1e18) >= self.period_s]:
            self._line(key)

    def _line(self, key: tuple[str, str]) -> None:
        n = self._since.pop(key, 0)
        if n == 0:
            return
        now = self.clock()
        last = self._last_line.get(key)
        self._last_line[key] = now
        source, reason = key
        total = self.counts[source][reason]
        when = "" if last is None else f" in the last {min(now - last, 999.0):.1f} s"
        detail = self._detail.pop(key, "")
        self.emit(f"dropped {n} bad {source} message(s){when} ({reason}; {total} so far)"
                  + (f", last: {_clean(detail)}" if detail else ""))

    def total(self, source: str | None = None) -> int:
        srcs = [source] if source is not None else list(self.counts)
        return sum(sum(self.counts.get(s, {}).values()) for s in srcs)
