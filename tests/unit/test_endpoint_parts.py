"""The endpoint's pure parts: the stream schedule (stream_schedule.py), the command dedupe
(commands.py), the parameter service (params_protocol.py), datagram packing (transport.py)."""

from __future__ import annotations

import itertools

import numpy as np

from simulator.mavlink.stream_schedule import StreamSchedule, next_on_grid
from simulator.mavlink.transport import drop_silent_clients, pack_datagrams


def test_a_stream_goes_out_on_the_sim_time_grid_whenever_its_rate_was_set() -> None:
    s = StreamSchedule(1, 2)
    s.rate_hz[0] = [1.0, 50.0]
    for k in range(2):
        s.recompute(0, k, 0.0, initial=True)
    sent = []
    for tick in range(101):  # 2 s of 20 ms ticks
        t = tick * 0.02
        due = s.due(t)
        sent.append(due[0].copy())
        s.advance(due, t)
    sent = np.array(sent)
    assert sent[:, 1].all()  # 50 Hz: every tick
    assert np.flatnonzero(sent[:, 0]).tolist() == [0, 50, 100]  # 1 Hz: t = 0, 1, 2 s
    s.rate_hz[0, 0] = 4.0
    s.recompute(0, 0, 2.01)  # a new rate set between ticks starts on its grid: 2.25 s
    assert np.isclose(s.next_due[0, 0], 2.25) and np.isclose(float(next_on_grid(2.01, np.float64(0.25))), 2.25)


def test_overrides_stop_restore_and_report_the_interval() -> None:
    s = StreamSchedule(2, 1)
    s.rate_hz[:] = 10.0
    for i in range(2):
        s.recompute(i, 0, 0.0, initial=True)
    assert s.interval_us(0, 0) == 100_000
    s.set_override(0, 0, -1, 1.0)
    assert s.interval_us(0, 0) == -1 and not s.due(5.0)[0, 0] and s.enabled(0).tolist() == [False, True]
    s.set_override(0, 0, 250_000, 1.0)
    assert s.interval_us(0, 0) == 250_000 and np.isclose(s.next_due[0, 0], 1.25)
    s.set_override(0, 0, 0, 1.3)  # back to SR_*'s 10 Hz, on the grid
    assert s.interval_us(0, 0) == 100_000 and np.isclose(s.next_due[0, 0], 1.4)


def test_a_stream_that_fell_behind_resumes_on_the_grid_without_a_burst() -> None:
    s = StreamSchedule(1, 1)
    s.rate_hz[0, 0] = 10.0
    s.recompute(0, 0, 0.0, initial=True)
    due = s.due(1.03)  # ten periods missed (a held clock)
    s.advance(due, 1.03)
    assert np.isclose(s.next_due[0, 0], 1.1)


def test_command_retransmissions_get_the_first_result_and_run_once() -> None:
    from pymavlink.dialects.v20 import ardupilotmega as M

    from simulator.mavlink.commands import DUPLICATE_WINDOW_S, AckCache, CommandRequest

    arm = CommandRequest(M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0), 255, 190)
    again = CommandRequest(arm.command, arm.params, 255, 190, confirmation=1)
    acks = AckCache()
    assert acks.duplicate(again, 0.0) is None  # nothing executed yet
    acks.store(arm, 0, 0.0)
    assert acks.duplicate(again, 1.0) == 0  # a retransmission: the cached ACK
    assert acks.duplicate(arm, 1.0) is None  # confirmation 0 is a new command, executed again
    other = CommandRequest(arm.command, (0.0, 0, 0, 0, 0, 0, 0), 255, 190, confirmation=1)
    assert acks.duplicate(other, 1.0) is None  # different params (disarm)
    assert acks.duplicate(again, DUPLICATE_WINDOW_S + 0.1) is None  # too late to be a retransmission
    ping = CommandRequest(M.MAV_CMD_REQUEST_MESSAGE, (0.0,) * 7, 255, 190, confirmation=1)
    acks.store(ping, 0, 0.0)
    assert acks.duplicate(ping, 0.5) is None  # not stateful: never cached


def test_param_service_paces_the_list_checks_sets_and_always_answers() -> None:
    import struct

    from pymavlink.dialects.v20 import ardupilotmega as M

    from simulator.autopilot.params import ParamDef, ParamStore
    from simulator.mavlink.params_protocol import COUNTER_PARAMS, ParamService, ParamTable

    store = ParamStore([ParamDef(f"P{k}", 1.0, 0.0, 10.0) for k in range(45)])
    counters = {"rejected_params": 0}
    table = ParamTable(store, counters)
    sent: list[int] = []
    warned: list[str] = []
    svc = ParamService([table], lambda i, k, t: sent.append(k), lambda i, text, t: warned.append(text),
                       lambda i, name, v: store.set(name, v), per_poll=20)
    svc.request_list(0)
    polls = 0
    while svc.streaming:
        svc.poll(0.0)
        polls += 1
    assert sent == list(range(table.count)) and polls == -(-table.count // 20)  # 20 per poll, in order
    sent.clear()
    svc.request_read(0, -1, b"P3\x00", 0.0)
    svc.request_read(0, table.count, b"", 0.0)
    svc.request_read(0, -1, "NOPE", 0.0)
    assert sent == [3] and warned == [f"no parameter at index {table.count}", "unknown parameter NOPE"]
    f32 = struct.pack("<f", 7.5)
    assert svc.set(0, "P4", f32, M.MAV_PARAM_TYPE_REAL32, 0.0) == "P4" and store["P4"] == 7.5
    assert svc.set(0, "P4", struct.pack("<f", 99.0), M.MAV_PARAM_TYPE_REAL32, 0.0) is None  # out of range
    assert store["P4"] == 7.5
    assert svc.set(0, COUNTER_PARAMS[0][0], f32, M.MAV_PARAM_TYPE_REAL32, 0.0) is None  # read-only counter
    assert svc.set(0, "TYPO", f32, M.MAV_PARAM_TYPE_REAL32, 0.0) is None
    assert counters["rejected_params"] == 3 and sent[-3:] == [4, 4, table.index[COUNTER_PARAMS[0][0]]]


# ---- transport: datagram packing and client expiry (simulator/mavlink/transport.py) -------------------
def test_pack_datagrams_keeps_order_and_the_size_limit():
    rng = np.random.default_rng(1)
    frames = [bytes([k % 256]) * int(n) for k, n in enumerate(rng.integers(12, 280, 200))]
    for max_bytes in (300, 1200, 65000):
        chunks = pack_datagrams(frames, max_bytes)
        assert b"".join(chunks) == b"".join(frames)  # every frame once, in order
        assert all(len(c) <= max_bytes for c in chunks)
        # greedy: no two neighbouring datagrams would have fitted in one
        assert all(len(a) + len(b) > max_bytes for a, b in itertools.pairwise(chunks))
    big = [b"x" * 500, b"y" * 10]
    assert pack_datagrams(big, 300) == big  # a frame larger than the limit goes alone, never split
    assert pack_datagrams(frames, 0) == frames  # 0: one frame per datagram


def test_drop_silent_clients():
    clients = {("127.0.0.1", 1): 10.0, ("127.0.0.1", 2): 14.5}
    assert not drop_silent_clients(clients, 15.0, 5.0)
    assert drop_silent_clients(clients, 15.1, 5.0) and list(clients) == [("127.0.0.1", 2)]
