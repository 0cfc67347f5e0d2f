"""fleet/agent.py: the companion logic shared by the companion host and the batch runner (pure logic, no I/O)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.agent import (
    MODE_RETRY_S,
    TYPE_MASK_IGNORE_RATES,
    Agent,
    CommandTable,
    next_tick_after,
    wire_setpoint,
)
from fleet.controllers.base import Setpoint


class _Ctrl:
    """A controller stand-in that records its mission-start hook calls."""

    def __init__(self) -> None:
        self.started: list[object] = []

    def on_mission_start(self, obs: object) -> None:
        self.started.append(obs)


def _sp(q=(1.0, 0.0, 0.0, 0.0), thr=0.5, rates=None) -> Setpoint:
    return Setpoint(np.asarray(q, dtype=float), thr, None if rates is None else np.asarray(rates, dtype=float))


# ---- tick grid ---------------------------------------------------------------------------------

def test_next_tick_after_is_on_the_grid_and_strictly_later() -> None:
    p = 0.02
    assert next_tick_after(0.0, p) == pytest.approx(0.02)
    assert next_tick_after(0.019, p) == pytest.approx(0.02)
    # float noise just under a grid point counts as the grid point (no double tick)
    assert next_tick_after(0.04 - 1e-12, p) == pytest.approx(0.06)
    assert next_tick_after(0.0405, p) == pytest.approx(0.06)


def test_tick_due_begin_tick_and_late_ticks() -> None:
    a = Agent(0, _Ctrl(), control_rate_hz=50.0)
    assert a.tick_due(0.0)  # first state is always due
    a.begin_tick(0.0)
    assert a.ticks == 1 and a.next_tick_t_s == pytest.approx(0.02)
    assert not a.tick_due(0.018)
    assert a.tick_due(0.02 - 1e-9)
    a.begin_tick(0.02)
    assert a.late_ticks == 0
    a.begin_tick(0.08)  # 0.04 and 0.06 were missed
    assert a.late_ticks == 1 and a.ticks == 3 and a.next_tick_t_s == pytest.approx(0.10)


# ---- setpoint validation ------------------------------------------------------------------------

def test_wire_setpoint_clips_thrust_and_rounds_to_float32() -> None:
    q = np.array([0.9, 0.1 + 1e-12, -0.2, 0.3])
    for thr, want in ((1.7, 1.0), (-0.3, 0.0), (0.123456789, float(np.float32(0.123456789)))):
        cmd = wire_setpoint(_sp(q, thr))
        assert cmd is not None
        assert cmd.thrust_01 == want
        assert cmd.type_mask == TYPE_MASK_IGNORE_RATES
        np.testing.assert_array_equal(cmd.q_wxyz, q.astype(np.float32).astype(float))
        np.testing.assert_array_equal(cmd.rates_body_radps, np.zeros(3))
    cmd = wire_setpoint(_sp(q, 0.5, rates=[0.1, -0.2, 1e-9]))
    assert cmd is not None and cmd.type_mask == 0
    np.testing.assert_array_equal(cmd.rates_body_radps, np.array([0.1, -0.2, 1e-9]).astype(np.float32).astype(float))


@pytest.mark.parametrize("sp", [
    _sp((np.nan, 0, 0, 1)), _sp((1, 0, 0, np.inf)), _sp(thr=math.nan), _sp(thr=math.inf),
    _sp(rates=[0.0, np.nan, 0.0]), _sp(rates=[0.0, 0.0]), _sp(q=(1.0, 0.0, 0.0)),
])
def test_wire_setpoint_rejects_non_finite_and_wrong_shapes(sp: Setpoint) -> None:
    assert wire_setpoint(sp) is None


def test_accept_keeps_the_last_valid_command_and_first_setpoint_time() -> None:
    a = Agent(0, _Ctrl())
    assert a.last_command is None and a.first_setpoint_t_s == math.inf
    assert a.accept(0.0, _sp(thr=math.nan)) is None
    assert a.last_command is None and a.first_setpoint_t_s == math.inf
    good = a.accept(0.02, _sp(thr=0.4))
    assert good is not None and a.last_command is good and a.first_setpoint_t_s == 0.02
    assert a.accept(0.04, _sp(q=(np.nan, 0, 0, 0))) is None
    assert a.last_command is good and a.first_setpoint_t_s == 0.02  # the valid one keeps streaming


def _random_setpoints(rng: np.random.Generator, n: int) -> list[Setpoint]:
    out = []
    for _ in range(n):
        q = rng.normal(size=4)
        thr = float(rng.choice([rng.uniform(-0.5, 1.5), -0.0, 0.0, 1.0, math.nan]))
        if rng.random() < 0.1:
            q[rng.integers(4)] = rng.choice([np.nan, np.inf])
        rates = None if rng.random() < 0.5 else rng.normal(size=3)
        if rates is not None and rng.random() < 0.1:
            rates[0] = np.nan
        out.append(_sp(q, thr, rates))
    return out


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return (a.type_mask == b.type_mask and np.array_equal(a.q_wxyz, b.q_wxyz)
            and np.array_equal(a.rates_body_radps, b.rates_body_radps)
            and math.copysign(1.0, a.thrust_01) == math.copysign(1.0, b.thrust_01) and a.thrust_01 == b.thrust_01)


def test_command_table_accept_equals_agent_accept_per_drone() -> None:
    rng = np.random.default_rng(5)
    n = 40
    scalar = [Agent(i, _Ctrl()) for i in range(n)]
    batched = [Agent(i, _Ctrl()) for i in range(n)]
    table = CommandTable(batched)
    for k in range(30):
        t = 0.02 * k
        sps = _random_setpoints(rng, n)
        want = [a.accept(t, sp) is not None for a, sp in zip(scalar, sps, strict=True)]
        idx = table.accept(t, sps)
        assert idx.tolist() == [i for i, ok in enumerate(want) if ok]
        for a, b in zip(scalar, batched, strict=True):
            assert _same(a.last_command, b.last_command)
            assert a.first_setpoint_t_s == b.first_setpoint_t_s
    # mixing the scalar path on an attached agent writes the table
    cmd = batched[3].accept(1.0, _sp(thr=0.25))
    assert cmd is not None and table.has[3] and table.thrust_01[3] == 0.25
    # odd shapes take the per-agent path with the same results
    sps = _random_setpoints(rng, n)
    sps[7] = _sp(q=(1.0, 0.0, 0.0))
    want = [a.accept(2.0, sp) is not None for a, sp in zip(scalar, sps, strict=True)]
    assert table.accept(2.0, sps).tolist() == [i for i, ok in enumerate(want) if ok]


# ---- bus publish schedule -----------------------------------------------------------------------

def test_publish_schedule_is_rate_limited_on_sim_time() -> None:
    a = Agent(0, _Ctrl(), control_rate_hz=50.0, bus_rate_hz=20.0)
    ticks = [0.02 * k for k in range(51)]
    due = [t for t in ticks if a.publish_due(t)]
    assert len(due) == 21  # 20 Hz over 1 s of 50 Hz ticks, both ends included
    assert due[:3] == pytest.approx([0.0, 0.06, 0.1])  # fixed 50 ms schedule, first tick at or after it
    b = Agent(1, _Ctrl(), bus_rate_hz=20.0)
    assert b.publish_due(5.0) and not b.publish_due(5.02)
    assert b.publish_due(1.0)  # time went backwards (sim reset): resynchronise


# ---- mission start ------------------------------------------------------------------------------

def test_mission_starts_at_once_or_at_the_scheduled_time() -> None:
    ctrl = _Ctrl()
    a = Agent(0, ctrl)
    assert not a.mission_due(0.0) and not a.mission_pending
    a.schedule_mission("m1", None)
    assert a.mission_pending and a.mission_due(0.0)
    a.start_mission("obs0")
    assert a.mission_active and a.mission_id == "m1" and ctrl.started == ["obs0"]
    assert not a.mission_due(0.02) and not a.mission_pending
    a.stop_mission()
    a.schedule_mission("m2", 3.0)
    assert not a.mission_due(2.98) and a.mission_due(3.0 - 1e-9) and a.mission_due(3.5)
    a.start_mission("obs1")
    assert a.mission_id == "m2" and ctrl.started == ["obs0", "obs1"]


def test_start_mission_without_hook() -> None:
    a = Agent(0, object())  # type: ignore[arg-type]
    a.schedule_mission("m", None)
    a.start_mission(None)  # type: ignore[arg-type]
    assert a.mission_active


# ---- OFFBOARD entry rule ------------------------------------------------------------------------

def test_offboard_rule_waits_for_the_stream_and_retries() -> None:
    a = Agent(0, _Ctrl(), offboard_stream_s=0.3)
    a.accept(0.0, _sp())
    assert not a.offboard_request_due(1.0, armed=True, offboard=False)  # no mission yet
    a.schedule_mission("m", None)
    a.start_mission(None)  # type: ignore[arg-type]
    assert not a.offboard_request_due(0.28, True, False)  # streamed 0.28 s < COM_OF_STRM_T
    assert a.offboard_request_due(0.30, True, False)
    assert not a.offboard_request_due(0.32, True, False)  # retry only every MODE_RETRY_S
    assert not a.offboard_request_due(0.30 + MODE_RETRY_S - 0.02, True, False)
    assert a.offboard_request_due(0.30 + MODE_RETRY_S, True, False)
    assert not a.offboard_request_due(2.0, armed=False, offboard=False)
    assert not a.offboard_request_due(2.0, armed=True, offboard=True)


def test_offboard_rule_needs_a_valid_setpoint_first() -> None:
    a = Agent(0, _Ctrl(), offboard_stream_s=0.3)
    a.schedule_mission("m", None)
    a.start_mission(None)  # type: ignore[arg-type]
    a.accept(0.0, _sp(thr=math.nan))  # rejected: the stream has not started
    assert not a.offboard_request_due(5.0, True, False)
    a.accept(5.0, _sp())
    assert not a.offboard_request_due(5.2, True, False)
    assert a.offboard_request_due(5.3, True, False)


def test_offboard_is_taken_back_only_from_the_failsafe_hold() -> None:
    """Once flown, OFFBOARD is asked for again only while the drone holds (the offboard-loss
    failsafe's HOLD); a drone the failsafe moved on to LAND stays there; a new mission starts afresh."""
    a = Agent(0, _Ctrl(), offboard_stream_s=0.3)
    a.accept(0.0, _sp())
    a.schedule_mission("m", None)
    a.start_mission(None)  # type: ignore[arg-type]
    assert a.offboard_request_due(0.3, True, False, holding=False)  # first entry: from any armed mode
    assert not a.offboard_request_due(1.0, True, True)  # in OFFBOARD: flown
    assert not a.offboard_request_due(5.0, True, False, holding=False)  # lost it, now in LAND: left alone
    assert a.offboard_request_due(5.5, True, False, holding=True)  # lost it, holding: taken back
    a.stop_mission()
    assert not a.offboard_request_due(9.0, True, False, holding=True)  # no mission: never
    a.schedule_mission("m2", None)
    a.start_mission(None)  # type: ignore[arg-type]
    assert a.offboard_request_due(10.0, True, False, holding=False)  # a new mission: first entry again
