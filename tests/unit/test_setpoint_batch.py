"""The endpoint's batched SET_ATTITUDE_TARGET receive (one Autopilot.set_attitude_targets per poll)
leaves the autopilot and the counters exactly as one set_attitude_target per setpoint does.
Real loopback UDP, a real Autopilot (Simulation), pymavlink-packed frames."""

from __future__ import annotations

import math
import os
import socket
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from simulator.mavlink import PARAM_DEFS, MavlinkEndpoints
from simulator.sim import Simulation

PORT_BASE = int(os.environ.get("SWARM_TEST_PORT_BASE", 12000 + (os.getpid() % 400) * 20)) + 8


class ScalarOnly:
    """The autopilot without its batched setpoint call: the endpoint applies one at a time."""

    def __init__(self, ap: object) -> None:
        self._ap = ap

    def __getattr__(self, name: str) -> object:
        if name == "set_attitude_targets":
            raise AttributeError(name)
        return getattr(self._ap, name)


def _frames() -> list[list[tuple[int, bytes]]]:
    """Rounds of (drone, datagram): two setpoints for drone 0 in one round (the last wins), a
    non-unit quaternion, a thrust above 1, a wrong target, a NaN roll rate that is not ignored, a NaN
    thrust that is (mask 0x40)."""
    tx = M.MAVLink(None, 255, 190)

    def sat(t_ms: int, sysid: int, mask: int, q: list[float], rates: tuple, thrust: float) -> bytes:
        return tx.set_attitude_target_encode(t_ms, sysid, 1, mask, q, *rates, thrust).pack(tx)

    q = [math.cos(0.1), 0.0, math.sin(0.1), 0.0]
    return [
        [(0, sat(100, 1, 0, q, (0.1, 0.0, 0.0), 0.5)), (1, sat(100, 2, 0, q, (0, 0, 0), 0.6)),
         (2, sat(100, 3, 7, [1, 0, 0, 0], (0, 0, 0), 0.4)), (0, sat(120, 1, 0, [1, 0, 0, 0], (0, 0, 0.2), 0.7)),
         (3, sat(100, 4, 0, q, (0, 0, 0), 0.55))],
        [(1, sat(140, 2, 0, [0.5, 0, 0, 0], (0, 0, 0), 0.6)), (2, sat(140, 3, 0, q, (0, 0, 0), 3.0)),
         (3, sat(140, 9, 0, q, (0, 0, 0), 0.5)), (0, sat(140, 1, 0x80, [0, 0, 0, 0], (math.nan, 0, 0), 0.3)),
         (3, sat(160, 4, 0x40, q, (0, 0.3, 0), math.nan))],
    ]


def _fly(ports_at: int, scalar: bool) -> tuple[dict[str, np.ndarray], list[dict[str, int]], np.ndarray, list[int]]:
    sim = Simulation(4, seed=1, extra_param_defs=PARAM_DEFS)
    ap = sim.autopilot
    batch_sizes: list[int] = []
    many = ap.set_attitude_targets

    def counted(idx, *rest):
        batch_sizes.append(len(idx))
        return many(idx, *rest)

    ap.set_attitude_targets = counted
    ep = MavlinkEndpoints(ScalarOnly(ap) if scalar else ap, base_port=ports_at, seed=1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for rnd in _frames():
            for i, data in rnd:
                sock.sendto(data, ("127.0.0.1", ports_at + i))
            deadline = time.monotonic() + 2.0
            got = 0
            while got < len(rnd) and time.monotonic() < deadline:
                time.sleep(0.02)  # all of the round's datagrams wait in the sockets: one poll takes them
                ep.poll(sim.t_s)
                got = sum(ep.counters(i)["rx_datagrams"] for i in range(4))
            for _ in range(5):
                sim.step()
        state = {k: getattr(ap, k).copy() for k in ("sp_q", "sp_rates", "sp_thrust_01", "sp_mask", "sp_rx_t_s",
                                                    "sp_kind", "sp_stream_start_t_s", "rejected_setpoints")}
        return state, [ep.counters(i) for i in range(4)], ep.answer_ms().copy(), batch_sizes
    finally:
        sock.close()
        ep.close()


def test_batched_receive_matches_one_at_a_time(monkeypatch):
    import simulator.mavlink.endpoint as endpoint

    monkeypatch.setattr(endpoint, "BATCH_SETPOINTS_FROM", 2)  # 4 drones: batched from two setpoints on
    batched = _fly(PORT_BASE, scalar=False)
    one_by_one = _fly(PORT_BASE + 4, scalar=True)
    for k, v in batched[0].items():
        assert np.array_equal(v, one_by_one[0][k], equal_nan=True), k
    assert batched[1] == one_by_one[1]
    assert np.array_equal(batched[2], one_by_one[2])
    c = batched[1]
    assert [c[i]["rejected_setpoints"] for i in range(4)] == [1, 1, 1, 0] and c[3]["wrong_target"] == 1
    assert batched[2].tolist() == [120, 100, 100, 160]  # drone 0's round-2 setpoint has a NaN roll rate
    assert batched[0]["sp_thrust_01"][0] == np.float32(0.7)  # drone 0's second setpoint of round 1 won
    assert batched[3] and min(batched[3]) >= 2 and not one_by_one[3]  # the batched call did the work
