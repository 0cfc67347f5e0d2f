"""simulator/lockstep.py: whom the lockstep clock waits for, who is away, when they rejoin (pure arrays)."""

from __future__ import annotations

import numpy as np

from simulator.lockstep import LockstepBarrier

TICK_MS = 20


def _fleet_run(barrier: LockstepBarrier, ticks: int, late_s: dict[int, float], wall_per_tick_s: float = 0.004,
               n: int = 8) -> tuple[int, int]:
    """A model of the simulator's loop: every tick sends each drone its state (at wall time
    k * wall_per_tick_s) and waits for the drones the barrier names. A drone in late_s answers, at
    each tick, the state it was sent that many wall seconds earlier (a host working off a backlog, or
    answering after its own 1 s waits: late_s = 1.0; a host merely a few ticks behind a clock that
    does not wait for it: 0.02); the others answer at once. A wait the late drones cannot satisfy
    costs the timeout. Returns (timeouts, ticks that waited for a late drone)."""
    candidate = np.ones(n, dtype=bool)
    timeouts = waited = 0
    wall = 0.0
    for k in range(ticks):
        wall += wall_per_tick_s
        barrier.note_sent(k * TICK_MS, wall)
        sent = np.full(n, k * TICK_MS, dtype=np.int64)
        answer = sent.copy()
        for i, late in late_s.items():
            answer[i] = max(0, k - round(late / wall_per_tick_s)) * TICK_MS
        w = barrier.waiting(candidate, answer, sent, k * TICK_MS / 1000, wall)
        if any(w[i] for i in late_s):
            waited += 1
            timeouts += 1
            wall += 1.0  # the lockstep timeout
            barrier.detach(w, answer, k * TICK_MS / 1000)
    return timeouts, waited


def test_a_host_answering_stale_ticks_costs_one_timeout_not_one_per_tick() -> None:
    """The wedge: a returned host that answers each tick 1 s late. Taking each new (stale) answer as
    its return put it back into the barrier, whose next tick then waited the full timeout for it
    again: one tick per second for the whole fleet. The barrier waits for it once."""
    timeouts, waited = _fleet_run(LockstepBarrier(8), 500, {i: 1.0 for i in (4, 5, 6, 7)})
    assert timeouts == 1 and waited == 1


def test_a_host_a_few_ticks_behind_a_clock_that_does_not_wait_for_it_gets_back_in() -> None:
    """Away, a host answers every state 5 ticks late only because the clock runs ahead without it:
    it answers in time (20 ms of wall), so it rejoins and is waited for from then on."""
    b = LockstepBarrier(8)
    cand = np.ones(8, dtype=bool)
    b.note_sent(0, 0.0)
    b.detach(np.arange(8) == 4, np.zeros(8, dtype=np.int64), 0.0)
    for k in range(1, 7):
        b.note_sent(k * TICK_MS, k * 0.004)
    ans = np.full(8, 6 * TICK_MS, dtype=np.int64)
    ans[4] = 1 * TICK_MS  # the state of tick 1, answered at wall 0.024 s: 20 ms after it went out
    w = b.waiting(cand, ans, np.full(8, 6 * TICK_MS, dtype=np.int64), 0.12, 0.024)
    assert not b.away[4] and w.tolist() == [i == 4 for i in range(8)]


def test_an_answer_to_a_state_sent_long_ago_or_unknown_does_not_rejoin() -> None:
    b = LockstepBarrier(3)
    cand = np.ones(3, dtype=bool)
    for k in range(60):
        b.note_sent(k * TICK_MS, 10.0 + k * 0.02)
    sent = np.full(3, 59 * TICK_MS, dtype=np.int64)
    ans = np.full(3, 59 * TICK_MS, dtype=np.int64)
    assert b.detach(np.array([False, True, False]), ans - 20, 1.16) == [1]
    assert b.away.tolist() == [False, True, False] and b.changed
    ans[1] = 10 * TICK_MS  # sent at wall 10.2 s, answered at 11.2 s: 1 s late
    assert not b.waiting(cand, ans, sent, 1.18, 11.2)[1] and b.away[1]
    ans[1] = 59 * TICK_MS + 7  # a stamp that was never sent
    assert not b.waiting(cand, ans, sent, 1.18, 11.2)[1] and b.away[1]
    ans[1] = 58 * TICK_MS  # sent at 11.16 s: in time
    w = b.waiting(cand, ans, sent, 1.18, 11.2)
    assert w.tolist() == [False, True, False] and not b.away[1]
    assert [a.as_dict() for a in b.absences] == [{"drone": 1, "from_t_s": 1.16, "to_t_s": 1.18}]
    assert [a.drone for a in b.pop_rejoined()] == [1] and b.pop_rejoined() == []


def test_drones_that_never_answered_or_are_disarmed_are_not_waited_for() -> None:
    b = LockstepBarrier(3)
    sent = np.full(3, 200, dtype=np.int64)
    ans = np.array([-1, 180, 180], dtype=np.int64)  # drone 0: no companion attached
    cand = np.array([True, True, False])  # drone 2 disarmed
    assert b.waiting(cand, ans, sent, 0.2, 0.0).tolist() == [False, True, False]
