"""Neighbour lists as arrays: the held messages of many receivers without walking Neighbour objects.

`HostReceiver.neighbour_lists(receiver_ids, t)` returns a `NeighbourLists`: a sequence with one
``list[Neighbour]`` per receiver, exactly ``[rx.neighbours(i, t) ...]`` (built only when indexed),
so every ``Controller.update_batch`` takes it as before. A controller that knows the fast path
calls ``.arrays(block_width)`` instead and gets the same neighbours as flat numeric rows
(`NeighbourArrays`), in the same order as the lists (receiver by receiver, senders ascending):
the receiver converts each message once, when it is queued, and copies the rows of the held
messages into (receiver, sender) arrays when it delivers them (docs/performance.md, "Batch
runner"). The values are the message's own float64 numbers, so a controller computes the same
results from them as from the lists (tests/unit/test_neighbour_arrays.py).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from fleet.controllers.base import vec_row

if TYPE_CHECKING:
    from fleet.bus.host_receiver import HostReceiver
    from fleet.controllers.base import Neighbour


def message_rows(nbs: Sequence[Neighbour], width: int) -> np.ndarray:
    """Packed rows of messages, (k, 10 + width): [pos(3), vel(3), block[:width], ok(3), status].

    ok (1.0 / 0.0): pos / vel / block usable (pos and vel of exactly 3 values, a block of at least
    width) and all finite; unusable parts are NaN. The same conversion as `vec_row` per part, for a
    whole list at once when the arrays have the usual shapes. One row holds everything a held
    entry needs, so the receiver copies one array per delivery (`unpack_rows` splits them).
    """
    k = len(nbs)
    out = np.empty((k, 10 + width))
    vals = out[:, :6 + width]
    usable = np.ones((k, 3), dtype=bool)
    out[:, -1] = np.fromiter((getattr(nb, "status", 0) for nb in nbs), dtype=float, count=k)
    if not k:
        return out
    fast = False
    try:
        q = np.array([nb.pos_ned_m for nb in nbs], dtype=float)
        v = np.array([nb.vel_ned_mps for nb in nbs], dtype=float)
        b = np.array([nb.block for nb in nbs], dtype=float)
        fast = q.shape == (k, 3) and v.shape == (k, 3) and b.ndim == 2 and b.shape[0] == k
    except (ValueError, TypeError):  # ragged blocks, odd shapes: row by row
        pass
    if fast:
        vals[:, :3], vals[:, 3:6] = q, v
        if b.shape[1] >= width:
            vals[:, 6:] = b[:, :width]
        else:
            vals[:, 6:] = np.nan
            usable[:, 2] = False
    else:
        for r, nb in enumerate(nbs):
            for c, (a, w, exact, lo) in enumerate(((nb.pos_ned_m, 3, True, 0), (nb.vel_ned_mps, 3, True, 3),
                                                   (nb.block, width, False, 6))):
                vals[r, lo:lo + w], usable[r, c] = vec_row(a, w, exact)
    fin = np.isfinite(vals)
    out[:, 6 + width:9 + width] = usable & np.stack([fin[:, :3].all(axis=1), fin[:, 3:6].all(axis=1),
                                                     fin[:, 6:].all(axis=1)], axis=1)
    return out


def unpack_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vals (k, 6 + width) view, ok (k, 3) bool, status (k,) int64) of `message_rows` output."""
    return rows[:, :-4], rows[:, -4:-1] != 0.0, rows[:, -1].astype(np.int64)


@dataclass
class NeighbourArrays:
    """The neighbour lists of B receivers as M flat rows, in list order (receiver, then sender).

    counts (B,): list lengths; owner (M,): receiver position 0..B-1 of each row; sender (M,):
    drone id (== Neighbour.drone_id); t_s (M,): send time; vals (M, 6 + width): [pos, vel,
    block[:width]]; ok (M, 3): pos, vel, block usable and finite (see `message_rows`); status (M,).
    version: the receiver's `version` when taken (it counts the changes of held entries). Read-only:
    the receiver may hand the same arrays out again while nothing changed.
    """

    counts: np.ndarray
    owner: np.ndarray
    sender: np.ndarray
    t_s: np.ndarray
    vals: np.ndarray
    ok: np.ndarray
    status: np.ndarray
    version: int


class NeighbourLists(Sequence):
    """``[rx.neighbours(i, t_i) for i in receiver_ids]`` as a lazy sequence, plus `arrays()`."""

    __slots__ = ("_rx", "_ids", "_t")

    def __init__(self, rx: HostReceiver, receiver_ids: Sequence[int], t_now_s: float | Sequence[float]) -> None:
        self._rx = rx
        self._ids = [int(i) for i in receiver_ids]
        if isinstance(t_now_s, (int, float)):
            self._t: list[float] = [float(t_now_s)] * len(self._ids)
        else:
            self._t = [float(x) for x in t_now_s]
            if len(self._t) != len(self._ids):
                raise ValueError(f"neighbour_lists: {len(self._ids)} receivers, {len(self._t)} times")

    def __len__(self) -> int:
        return len(self._ids)

    def __getitem__(self, b: Any) -> Any:
        if isinstance(b, slice):
            return [self._rx.neighbours(i, t) for i, t in zip(self._ids[b], self._t[b], strict=True)]
        return self._rx.neighbours(self._ids[b], self._t[b])

    def __iter__(self) -> Iterator[list[Neighbour]]:
        for i, t in zip(self._ids, self._t, strict=True):
            yield self._rx.neighbours(i, t)

    def arrays(self, block_width: int) -> NeighbourArrays:
        """The same neighbours as flat arrays (`NeighbourArrays`), block rows cut to block_width."""
        t = self._t
        return self._rx.neighbour_arrays(self._ids, t[0] if t and t.count(t[0]) == len(t) else t, block_width)
