"""swarm_wire/barrier.py: the simulator's barrier status payload round-trips; malformed ones are refused."""

from __future__ import annotations

import numpy as np

from swarm_wire.barrier import decode_barrier, encode_barrier


def test_round_trip_and_refusals() -> None:
    absent = np.zeros(11, dtype=bool)
    absent[[4, 5, 10]] = True
    attached = np.ones(11, dtype=bool)
    attached[0] = False
    buf = encode_barrier(12.34, True, absent, attached)
    st = decode_barrier(buf)
    assert st is not None and st.t_s == 12.34 and st.held
    assert st.absent == {4, 5, 10} and st.attached == set(range(1, 11))
    assert decode_barrier(buf[:-1]) is None  # truncated
    assert decode_barrier(b"X" + buf[1:]) is None  # magic
    assert decode_barrier(buf[:1] + b"\x09" + buf[2:]) is None  # version
    assert decode_barrier(encode_barrier(float("nan"), False, absent, attached)) is None
    assert decode_barrier(b"") is None
