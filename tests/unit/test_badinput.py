"""BadInput: bad-input log lines are bounded (one per period per reason) and every message is counted."""

from __future__ import annotations

import numpy as np

from fleet.badinput import BadInput
from fleet.bus.receiver import BusReceiver
from swarm_wire.truth import encode_truth


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_flood_gives_one_line_per_second_per_reason_and_exact_counts():
    lines: list[str] = []
    clk = Clock()
    bad = BadInput(lines.append, period_s=1.0, clock=clk)
    for k in range(5000):  # 5000 bad messages in 5 s, two reasons
        clk.t = k * 0.001
        bad.note("mission", "not_json", "not JSON: \x1b[2J" + "x" * 500)
        clk.t = k * 0.001 + 0.0005
        bad.note("mission", "bad_version")
        bad.flush()
    clk.t = 10.0
    bad.flush()  # the flood stopped: its last summary still comes out
    assert bad.counts == {"mission": {"not_json": 5000, "bad_version": 5000}}
    assert bad.total() == 10000
    per_reason = {r: [ln for ln in lines if f"({r};" in ln] for r in ("not_json", "bad_version")}
    for r, ls in per_reason.items():
        assert 5 <= len(ls) <= 7, (r, ls)
        assert sum(int(ln.split()[1]) for ln in ls) == 5000  # every message in exactly one line
        assert ls[-1].endswith("so far)") or "5000 so far" in ls[-1]
    assert "5000 so far" in per_reason["not_json"][-1]
    assert all("\x1b" not in ln and len(ln) < 260 for ln in lines)  # hostile text cleaned and cut


def test_first_bad_message_is_logged_at_once():
    lines: list[str] = []
    bad = BadInput(lines.append, clock=Clock())
    bad.note("state", "bad_magic")
    assert lines == ["dropped 1 bad state message(s) (bad_magic; 1 so far)"]


def test_repeated_truth_snapshot_is_not_a_reject():
    rx = BusReceiver(0, 2, "u")
    pos = np.zeros((2, 3))
    assert rx.ingest_truth(encode_truth(0.0, pos))
    assert rx.ingest_truth(encode_truth(0.0, pos))  # a held clock repeats its snapshot
    assert rx.counters.truth_invalid["not_monotonic"] == 0 and rx.counters.truth_received == 1
    assert not rx.ingest_truth(encode_truth(-1.0, pos))
    assert rx.counters.truth_invalid["not_monotonic"] == 1
