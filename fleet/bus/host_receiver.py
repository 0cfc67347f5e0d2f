"""Receive path of a companion HOST: the radio emulation for K hosted receivers at once.

One process hosts K companions (K drones) with ONE Zenoh subscription. Every state message is
decoded once, validated once, and the radio emulation is decided for all hosted receivers at
once with numpy (a message x receivers block), instead of K `BusReceiver`s each doing the same
decode and a per-link scalar emulation.

Exactness: the counters, drop decisions and neighbour tables are IDENTICAL to running one
`BusReceiver` per hosted drone on the same inputs (tests/unit/test_host_receiver.py checks it
message by message). That holds because everything a BusReceiver keeps per link splits into
  - per SENDER state, identical for every receiver of that sender (all hosted receivers see the
    same stream): last seq / time (replay, restart, gaps), the bandwidth token bucket, `sent`;
  - per LINK state, kept as (n_senders, R) arrays: the Gilbert-Elliott chain; and the counter-
    based draws, which are pure functions of (link key, seq, stream) and are computed for all R
    receivers of a sender at once (link keys precomputed as an (n, R) uint64 array, blocks of
    `draw_block` seq numbers ahead);
  - per (receiver, sender) slot: the neighbour table ((R, n) arrays of the held send time and seq
    and an object array of the held `Neighbour`).
`ingest` only validates and queues per-message scalars; the queued messages' (message x
receiver) rows (due times, loss verdicts, GE steps) are written in one batch at the next
`deliver`. Delivery resolves every due (message, receiver) pair of a `deliver` call at once:
bandwidth, range (true distance at the send time from one shared `TruthCache`, positions
interpolated once per distinct send time, same floating-point expression as
`TruthCache.distance_m`), loss, then the
table's "newer and still fresh" rule; when several messages of one link are due in the same call
the per-link processing order of BusReceiver's heap (due time, seq, arrival) is reproduced with a
sort and a running maximum.

Neighbour objects are built once per message (not once per receiver) and shared, read-only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fleet.controllers.base import Neighbour
from swarm_wire.codec import StateMsg, decode_state, parse_state_key
from swarm_wire.truth import TruthCache, decode_truth

from .link_emulation import (
    MAX_GE_GAP,
    STREAM_GE_INIT,
    STREAM_GE_LOSS,
    STREAM_GE_TRANSITION,
    STREAM_JITTER,
    STREAM_LOSS,
    LinkParams,
    link_key,
)
from .neighbour_arrays import NeighbourArrays, NeighbourLists, message_rows, unpack_rows
from .neighbours import _readonly
from .receiver import LINK_FIELDS, BusCounters, BusReceiver

_U64 = np.uint64
_C0 = _U64(0x9E3779B97F4A7C15)
_C1 = _U64(0xBF58476D1CE4E5B9)
_C2 = _U64(0x94D049BB133111EB)
_S8, _S11, _S27, _S30, _S31 = _U64(8), _U64(11), _U64(27), _U64(30), _U64(31)
_INV_2_53 = 1.0 / (1 << 53)
DRAW_BLOCK = 64  # seq numbers of draws computed ahead per (sender, stream), for all receivers ...
DRAW_BLOCK_ELEMENTS = 8192  # ... at most this many (seq, receiver) values per block (memory at large K)

_F = {f: k for k, f in enumerate(LINK_FIELDS)}
_SENT, _GAPS = _F["sent"], _F["gaps"]
_DELIVERED, _RANGE, _LOSS = _F["delivered"], _F["dropped_range"], _F["dropped_loss"]
_BW, _NO_TRUTH, _LATE = _F["dropped_bandwidth"], _F["dropped_no_truth"], _F["late"]
_INF = math.inf


def uniform_grid(keys: np.ndarray, seq0: int, count: int, stream: int) -> np.ndarray:
    """(count, R) array: [s - seq0, r] = link_emulation.uniform(keys[r], s, stream), bit-identical."""
    x = ((np.arange(seq0, seq0 + count, dtype=_U64) << _S8) ^ _U64(stream)) + _C0
    x = (x ^ (x >> _S30)) * _C1
    x = (x ^ (x >> _S27)) * _C2
    x = x ^ (x >> _S31)
    y = (keys[None, :] ^ x[:, None]) + _C0
    y = (y ^ (y >> _S30)) * _C1
    y = (y ^ (y >> _S27)) * _C2
    return ((y ^ (y >> _S31)) >> _S11).astype(np.float64) * _INV_2_53


class HostReceiver:
    """The radio emulation for a set of hosted receivers at once (one process hosting many companions).

    Same inputs as a `BusReceiver` (raw samples with `ingest`, shared decodes with `ingest_msg`,
    truth with `ingest_truth`), but each is processed once for all hosted receivers; a message is
    queued for every hosted receiver except its sender. `counters(i)` / `neighbours(i, t)` are
    exactly what a `BusReceiver(i, ...)` fed the same calls would have. With a single hosted
    receiver it simply delegates to a BusReceiver (DELEGATE_SINGLE; tests turn it off to check the
    vectorised path at K = 1 too).
    """

    DELEGATE_SINGLE = True
    _single: BusReceiver | None = None
    # the pending-message arrays, (re)allocated by _alloc (_mrow once neighbour_arrays keeps rows)
    _tk: np.ndarray
    _lost: np.ndarray
    _snd: np.ndarray
    _seq: np.ndarray
    _ts: np.ndarray
    _over: np.ndarray
    _nb: np.ndarray
    _mrow: np.ndarray

    def __init__(
        self,
        receiver_ids: Sequence[int],
        n_drones: int,
        fleet: str,
        link: LinkParams | None = None,
        staleness_s: float = 0.5,
        future_tol_s: float = 1.0,
        truth_wait_s: float = 0.25,
        truth_capacity: int = 256,
    ) -> None:
        ids = tuple(int(i) for i in receiver_ids)
        if not ids:
            raise ValueError("HostReceiver needs at least one receiver")
        if len(set(ids)) != len(ids) or not all(0 <= i < n_drones for i in ids):
            raise ValueError(f"receiver ids must be distinct and in [0, {n_drones}): {ids}")
        if not staleness_s > 0:
            raise ValueError("staleness_s must be > 0")
        self.receiver_ids: tuple[int, ...] = ids
        self.n = n = n_drones
        self.fleet = fleet
        self.link = p = link or LinkParams()
        self.staleness_s = staleness_s
        self.future_tol_s = future_tol_s
        self.truth_wait_s = truth_wait_s
        self._index = {d: r for r, d in enumerate(ids)}
        if len(ids) == 1 and self.DELEGATE_SINGLE:
            self._delegate(BusReceiver(ids[0], n, fleet, p, staleness_s, future_tol_s, truth_wait_s, truth_capacity))
            return
        self.truth = TruthCache(n, truth_capacity)
        R = self._R = len(ids)
        self._rid = np.array(ids, dtype=np.int64)
        self._ri_of = np.full(n, -1, dtype=np.int64)  # drone id -> hosted index or -1
        self._ri_of[self._rid] = np.arange(R)
        self._rid_pos = np.arange(R)
        self._others = np.ones((n, R), dtype=np.int64)  # [j, r] = 1 if receiver r is not sender j
        self._others[self._rid, np.arange(R)] = 0
        self._n_others = self._others.sum(axis=1).tolist()
        self._keys = np.array([[link_key(p.seed, j, d) for d in ids] for j in range(n)], dtype=_U64)
        # counters: (field, receiver, sender), BusCounters arrays are live views of it
        self._cnt = np.zeros((len(LINK_FIELDS), R, n), dtype=np.int64)
        self._counters = []
        for r, d in enumerate(ids):
            c = BusCounters(n, d)
            for f, k in _F.items():
                c.links[f] = self._cnt[k, r]
            self._counters.append(c)
        # per-sender state (identical for all receivers of that sender)
        self._depth = p.bucket_depth_bytes
        self._last_seq = [-1] * n
        self._last_t = [-_INF] * n
        self._tokens = [self._depth] * n
        self._bucket_t = [-_INF] * n
        self._ge_bad = np.zeros((n, R), dtype=bool)
        B = self._draw_block = max(4, min(DRAW_BLOCK, DRAW_BLOCK_ELEMENTS // R))
        # loss and jitter draws of the current block of each sender, all receivers:
        # (sender, seq - seq0, receiver), seq0 = self._b0[sender], compared against the thresholds
        self._b0 = [-(1 << 62)] * n
        self._lossb = np.zeros((n, B, R), dtype=bool) if p.p_loss > 0 else None
        self._jitb = np.zeros((n, B, R)) if p.jitter_s > 0 else None
        self._blocks = self._lossb is not None or self._jitb is not None or p.burst is not None
        if p.burst is not None:  # GE transition draw u: stay bad = u >= p_bad_to_good, go bad = u < p_good_to_bad
            self._ge_stay = np.zeros((n, B, R), dtype=bool)
            self._ge_go = np.zeros((n, B, R), dtype=bool)
            self._ge_lb = np.zeros((n, B, R), dtype=bool)  # GE loss draw u < loss_bad
            self._ge_lg = np.zeros((n, B, R), dtype=bool)  # GE loss draw u < loss_good
        # accepted messages whose (message, receiver) rows are not written yet (_flush_new)
        self._new_j: list[int] = []
        self._new_i: list[int] = []
        self._new_seq: list[int] = []
        self._new_ts: list[float] = []
        self._new_over: list[bool] = []
        self._new_nb: list[Neighbour] = []
        self._new_ge: list[tuple[int, int]] = []  # per queued message: (GE mode, last seq)
        self._new_occ: list[int] = []  # per queued message: earlier queued messages of its sender
        self._occ: dict[int, int] = {}
        self._key_ids: dict[str, int] = {}
        self._sent_pend = [0] * n
        self._sent_dirty = False
        # neighbour tables: (receiver, sender)
        self._ht = np.full((R, n), -_INF)  # send time of the held entry, -inf none
        self._hs = np.full((R, n), -1, dtype=np.int64)
        self._hv = np.zeros((R, n), dtype=bool)
        self._hnb = np.full((R, n), None, dtype=object)
        self._dirty = np.ones(R, dtype=bool)  # neighbours() cache of receiver r is invalid
        self._c_from_a = np.full(R, _INF)  # neighbours() cache: computed at this time ...
        self._c_min_a = np.full(R, _INF)  # ... oldest send time in it (inf: empty list)
        self._c_list: list[list[Neighbour]] = [[] for _ in range(R)]
        # neighbour_arrays(): numeric rows of the queued messages and of the held entries, kept
        # from its first call on (block width self._aw; None: not kept)
        self._aw: int | None = None
        self.version = 0  # deliveries that changed a held entry, and restarts
        # pending (message row, receiver) pairs; rows in arrival order
        self._M = 0
        self._alloc(64)

    def _delegate(self, rx: BusReceiver) -> None:
        """K = 1: nothing to vectorise across, and BusReceiver's scalar path has no per-call numpy
        overhead (about half the cost per message at K = 1); same API, same results."""
        self._single = rx
        self.truth = rx.truth
        # rx's bound methods shadow this class's on the instance (deliberate; mypy still checks the signatures)
        self.ingest = rx.ingest  # type: ignore[method-assign]
        self.ingest_msg = rx.ingest_msg  # type: ignore[method-assign]
        self.ingest_truth = rx.ingest_truth  # type: ignore[method-assign]
        self.ingest_truth_snapshot = rx.ingest_truth_snapshot  # type: ignore[method-assign]
        self.reject = rx.reject  # type: ignore[method-assign]
        self.deliver = rx.deliver  # type: ignore[method-assign]

    # --- storage ---------------------------------------------------------------------------
    def _alloc(self, cap: int) -> None:
        R, M = self._R, self._M
        old = getattr(self, "_tk", None)
        tk = np.full((cap, R), _INF)
        lost = np.zeros((cap, R), dtype=bool)
        snd = np.zeros(cap, dtype=np.int64)
        seq = np.zeros(cap, dtype=np.int64)
        ts = np.zeros(cap)
        over = np.zeros(cap, dtype=bool)
        nb = np.full(cap, None, dtype=object)
        if old is not None and M:
            tk[:M], lost[:M], snd[:M], seq[:M] = self._tk[:M], self._lost[:M], self._snd[:M], self._seq[:M]
            ts[:M], over[:M], nb[:M] = self._ts[:M], self._over[:M], self._nb[:M]
        self._tk, self._lost, self._snd, self._seq, self._ts, self._over, self._nb = tk, lost, snd, seq, ts, over, nb
        self._cap = cap
        if self._aw is not None:
            mrow = np.zeros((cap, 10 + self._aw))
            mrow[:M] = self._mrow[:M]
            self._mrow = mrow

    def _msg_arrays(self) -> tuple[np.ndarray, ...]:
        arrs = (self._tk, self._lost, self._snd, self._seq, self._ts, self._over, self._nb)
        return arrs if self._aw is None else arrs + (self._mrow,)

    def _compact(self) -> None:
        M = self._M
        keep = np.flatnonzero((self._tk[:M] != _INF).any(axis=1))
        k = keep.size
        if k == M:
            return
        for a in self._msg_arrays():
            a[:k] = a[keep]
        self._tk[k:M] = _INF
        self._nb[k:M] = None
        self._M = k

    # --- public API ------------------------------------------------------------------------
    def counters(self, receiver_id: int) -> BusCounters:
        """Counters of one hosted receiver: the same object every call, up to date after every
        `counters()` or `deliver()` call (the `sent` counts of the ingests since are added then)."""
        r = self._index[receiver_id]
        if self._single is not None:
            return self._single.counters
        if self._sent_dirty:
            self._flush_sent()
        return self._counters[r]

    def _flush_sent(self) -> None:
        self._cnt[_SENT] += np.array(self._sent_pend, dtype=np.int64)[None, :] * self._others.T
        self._sent_pend = [0] * self.n
        self._sent_dirty = False

    def pending(self, receiver_id: int) -> int:
        """Messages queued for this receiver, not resolved yet (== BusReceiver.n_pending)."""
        r = self._index[receiver_id]
        if self._single is not None:
            return self._single.n_pending
        self._flush_new()
        return int(np.count_nonzero(self._tk[: self._M, r] != _INF))

    @property
    def n_pending(self) -> int:
        """(message, receiver) pairs not resolved yet, over all hosted receivers."""
        if self._single is not None:
            return self._single.n_pending
        self._flush_new()
        return int(np.count_nonzero(self._tk[: self._M] != _INF))

    def ingest_truth(self, payload: bytes) -> bool:
        """Add a truth snapshot, decoded once and shared by all hosted receivers."""
        res, reason = decode_truth(payload, self.n)
        if res is None:
            assert reason is not None  # decode_truth: (None, reason) or (snapshot, None)
            for c in self._counters:
                c.truth_invalid[reason] += 1
            return False
        return self.ingest_truth_snapshot(*res)

    def ingest_truth_snapshot(self, t_s: float, pos_ned_m: np.ndarray) -> bool:
        """Add an already decoded (`decode_truth`) snapshot."""
        if not self.truth.add(t_s, pos_ned_m):
            if t_s == self.truth.latest_t_s:  # the same snapshot again (a held clock repeats it): nothing new
                return True
            for c in self._counters:
                c.truth_invalid["not_monotonic"] += 1
            return False
        for c in self._counters:
            c.truth_received += 1
        return True

    def reject(self, reason: str) -> str:
        """Count one invalid message on every hosted receiver; returns reason."""
        for c in self._counters:
            c.invalid[reason] += 1
        return reason

    def ingest(self, key: str | None, payload: bytes, t_now_s: float) -> str | None:
        """One raw Zenoh sample: decoded once, queued for every hosted receiver except its sender.

        Returns the reject reason (counted on the hosted receivers, as BusReceiver.ingest would
        count it on each) or None. key None skips the key check.
        """
        key_id = None
        if key is not None:
            key_id = self._key_ids.get(key)
            if key_id is None:
                key_id = parse_state_key(key, self.fleet)
                if key_id is None:
                    return self.reject("bad_key")
                if key_id < self.n:
                    self._key_ids[key] = key_id
        msg, reason = decode_state(payload, self.n, t_now_s, self.future_tol_s)
        if msg is None:
            assert reason is not None  # decode_state: (None, reason) or (msg, None)
            return self.reject(reason)
        if key_id is not None and key_id != msg.drone_id:
            return self.reject("key_mismatch")
        return self._accept(msg)

    def ingest_msg(self, msg: StateMsg, t_now_s: float) -> str | None:
        """A message already decoded by `decode_state(payload, n)` (no t_now_s); see BusReceiver."""
        if msg.drone_id < 0 or msg.drone_id >= self.n:
            return self.reject("unknown_id")
        if msg.t_s > t_now_s + self.future_tol_s:
            return self.reject("future")
        return self._accept(msg)

    # --- ingest ----------------------------------------------------------------------------
    def _refill(self, j: int, seq: int) -> None:
        """New loss/jitter block of sender j from seq: u < p_loss, and jitter_s * u (the term
        BusReceiver adds to t_send + latency_s, same float expression)."""
        self._flush_new()  # queued messages of j index the old block
        p = self.link
        if self._lossb is not None:
            self._lossb[j] = uniform_grid(self._keys[j], seq, self._draw_block, STREAM_LOSS) < p.p_loss
        if self._jitb is not None:
            self._jitb[j] = p.jitter_s * uniform_grid(self._keys[j], seq, self._draw_block, STREAM_JITTER)
        ge = p.burst
        if ge is not None:
            u = uniform_grid(self._keys[j], seq, self._draw_block, STREAM_GE_TRANSITION)
            self._ge_stay[j] = u >= ge.p_bad_to_good
            self._ge_go[j] = u < ge.p_good_to_bad
            u = uniform_grid(self._keys[j], seq, self._draw_block, STREAM_GE_LOSS)
            self._ge_lb[j] = u < ge.loss_bad
            self._ge_lg[j] = u < ge.loss_good
        self._b0[j] = seq

    def _step_ge(self, ja: np.ndarray, ia: np.ndarray) -> np.ndarray:
        """Step the Gilbert-Elliott chains of the queued messages, (k, R) GE-lost.

        As LinkChannel: a message's chain is stepped once per seq since the sender's previous
        message (mode 0: one step, the common case, done for all senders of a wave at once; mode 2:
        a gap, stepped through; mode 1: first message or gap > MAX_GE_GAP, re-drawn from the
        stationary law). Waves: the w-th queued message of every sender, so each link's chain is
        stepped in seq order."""
        ge = self.link.burst
        assert ge is not None  # only called with a burst model (_flush_new)
        modes = self._new_ge
        occ = np.array(self._new_occ, dtype=np.int64)
        mode = np.array([m for m, _ in modes], dtype=np.int64)
        out = np.empty((ja.size, self._R), dtype=bool)
        n_waves = int(occ.max()) + 1
        for w in range(n_waves):
            idx = np.flatnonzero(occ == w) if n_waves > 1 else np.arange(ja.size)
            jw, iw = ja[idx], ia[idx]
            bad = self._ge_bad[jw]
            one = mode[idx] == 0
            if one.all():
                bad = np.where(bad, self._ge_stay[jw, iw], self._ge_go[jw, iw])
            else:
                for q in range(idx.size):
                    j, i = int(jw[q]), int(iw[q])
                    m, last = modes[idx[q]]
                    if m == 0:
                        bad[q] = np.where(bad[q], self._ge_stay[j, i], self._ge_go[j, i])
                    elif m == 1:
                        seq = self._b0[j] + i
                        bad[q] = uniform_grid(self._keys[j], seq, 1, STREAM_GE_INIT)[0] < ge.stationary_p_bad
                    else:
                        seq = self._b0[j] + i
                        b = bad[q]
                        for s0 in range(last + 1, seq + 1, 256):
                            u = uniform_grid(self._keys[j], s0, min(256, seq + 1 - s0), STREAM_GE_TRANSITION)
                            for row in u:
                                b = np.where(b, row >= ge.p_bad_to_good, row < ge.p_good_to_bad)
                        bad[q] = b
            self._ge_bad[jw] = bad
            out[idx] = np.where(bad, self._ge_lb[jw, iw], self._ge_lg[jw, iw])
        self._new_ge, self._new_occ, self._occ = [], [], {}
        return out

    def _flush_new(self) -> None:
        """Write the (message, receiver) rows of the messages accepted since the last flush, all at
        once: due times (t_send + latency_s + jitter draw, or the next float after t_send), loss
        (Bernoulli draw OR the Gilbert-Elliott loss decided at ingest), own messages excluded."""
        k = len(self._new_j)
        if not k:
            return
        m0 = self._M
        m1 = m0 + k
        while m1 > self._cap:
            self._alloc(2 * self._cap)
        p = self.link
        ja = np.array(self._new_j, dtype=np.int64)
        ts = np.array(self._new_ts)
        base = ts + p.latency_s
        tk = self._tk[m0:m1]
        if self._blocks:
            ia = np.array(self._new_i, dtype=np.int64)
        if self._jitb is not None:
            np.add(base[:, None], self._jitb[ja, ia], out=tk)
            if not (base > ts).all():  # zero latency: a zero jitter draw must wait for t > t_send
                np.copyto(tk, np.nextafter(ts, _INF)[:, None], where=~(tk > ts[:, None]))
        else:
            t_del = base + 0.0
            tk[:] = np.where(t_del > ts, t_del, np.nextafter(ts, _INF))[:, None]
        rj = self._ri_of[ja]
        own = np.flatnonzero(rj >= 0)
        tk[own, rj[own]] = _INF  # own messages are ignored
        lost = self._lost[m0:m1]
        if self._lossb is not None:
            lost[:] = self._lossb[ja, ia]
        else:
            lost[:] = False
        if self._new_ge:
            lost |= self._step_ge(ja, ia)
        self._snd[m0:m1] = ja
        self._seq[m0:m1] = self._new_seq
        self._ts[m0:m1] = ts
        self._over[m0:m1] = self._new_over
        nb = self._nb[m0:m1]
        for q, x in enumerate(self._new_nb):
            nb[q] = x
        if self._aw is not None:
            self._mrow[m0:m1] = message_rows(self._new_nb, self._aw)
        self._M = m1
        self._new_j, self._new_i, self._new_seq, self._new_ts = [], [], [], []
        self._new_over, self._new_nb = [], []

    def _restart(self, j: int) -> None:
        self._flush_new()  # queued messages of j step the chain it is about to reset
        self._last_seq[j] = -1
        self._last_t[j] = -_INF
        self._tokens[j] = self._depth
        self._bucket_t[j] = -_INF
        self._ge_bad[j] = False
        self._ht[:, j] = -_INF
        self._hs[:, j] = -1
        self._hv[:, j] = False
        self._hnb[:, j] = None
        self._dirty[:] = True
        self.version += 1

    def _accept(self, msg: StateMsg) -> str | None:
        j = msg.drone_id
        if self._n_others[j] == 0:
            return None  # the only hosted receiver is the sender itself
        seq = msg.seq
        t_s = msg.t_s
        last = self._last_seq[j]
        if last >= 0:
            if seq <= last:
                if t_s > self._last_t[j]:  # sender restarted: its seq starts again from 0
                    self._restart(j)
                    last = -1
                else:
                    rj = self._ri_of[j]
                    for r, c in enumerate(self._counters):
                        if r != rj:
                            c.invalid["replay"] += 1
                    return "replay"
            elif seq - last > 1:
                self._cnt[_GAPS, :, j] += (seq - last - 1) * self._others[j]
        self._sent_pend[j] += 1  # added to the (R, n) counters by _flush_sent
        self._sent_dirty = True
        p = self.link
        if self._blocks:
            i = seq - self._b0[j]
            if not 0 <= i < self._draw_block:
                self._refill(j, seq)  # flushes the queued messages first
                i = 0
            self._new_i.append(i)
        if p.burst is not None:  # stepped at the flush (_step_ge), in seq order per link
            self._new_ge.append((1 if last < 0 or seq - last > MAX_GE_GAP else (0 if seq == last + 1 else 2), last))
            o = self._occ.get(j, 0)
            self._new_occ.append(o)
            self._occ[j] = o + 1
        over = False
        if p.bandwidth_Bps is not None:
            bt = self._bucket_t[j]
            if bt > -_INF:
                dt = max(0.0, t_s - bt)
                self._tokens[j] = min(self._depth, self._tokens[j] + dt * p.bandwidth_Bps)
            self._bucket_t[j] = max(bt, t_s)
            if self._tokens[j] >= msg.size_bytes:
                self._tokens[j] -= msg.size_bytes
            else:
                over = True
        self._last_seq[j] = seq
        self._last_t[j] = t_s
        self._new_j.append(j)
        self._new_seq.append(seq)
        self._new_ts.append(t_s)
        self._new_over.append(over)
        self._new_nb.append(
            Neighbour(
                drone_id=j,
                t_s=t_s,
                pos_ned_m=_readonly(msg.pos_ned_m),
                vel_ned_mps=_readonly(msg.vel_ned_mps),
                block=_readonly(msg.block),
                status=msg.status,
            )
        )
        return None

    # --- deliver ---------------------------------------------------------------------------
    def deliver(self, t_now_s: float) -> int:
        """Resolve every (message, receiver) pair due at t_now_s; returns how many were applied.

        Due: t_deliver <= t_now_s AND t_send < t_now_s (the same rule as BusReceiver.deliver).
        """
        if self._sent_dirty:
            self._flush_sent()
        self._flush_new()
        M = self._M
        if M == 0:
            return 0
        tk = self._tk[:M]
        mi, ri = np.nonzero(tk <= t_now_s)
        if mi.size == 0:
            return 0
        n, R = self.n, self._R
        js = self._snd[mi]
        code = np.empty(mi.size, dtype=np.int64)  # outcome field per pair, -1 undecided
        code.fill(-1)
        over = self._over[mi]
        code[over] = _BW
        resolved = np.ones(mi.size, dtype=bool)
        range_m = self.link.range_m
        if not math.isinf(range_m):
            todo = np.flatnonzero(~over)
            if todo.size:
                mt = mi[todo]
                new_row = np.empty(mt.size, dtype=bool)  # mt is sorted (nonzero is row-major)
                new_row[0] = True
                np.not_equal(mt[1:], mt[:-1], out=new_row[1:])
                rows = mt[new_row]
                inv = np.cumsum(new_row) - 1
                truth = self.truth
                wait_s = self.truth_wait_s
                P = truth._pos
                # one truth bracket per distinct send time (all messages of a tick share it), the
                # positions of all drones interpolated at it: the same float expression as
                # TruthCache.distance_m, (1 - w) * pos[k0] + w * pos[k1] per coordinate
                gid: dict[float, int] = {}
                qs: list[np.ndarray] = []
                status = []  # per row: bracket index >= 0, -1 wait, -2 no truth
                for t_send in self._ts[rows].tolist():
                    g = gid.get(t_send)
                    if g is None:
                        waited = t_now_s >= t_send + wait_s
                        br = truth._bracket(t_send, waited)
                        if br is None:
                            g = -2 if waited else -1
                        else:
                            k0, k1, w = br
                            g = len(qs)
                            qs.append(P[k0] if k0 == k1 else (1.0 - w) * P[k0] + w * P[k1])
                        gid[t_send] = g
                    status.append(g)
                st = np.array(status, dtype=np.int64)[inv]
                resolved[todo[st == -1]] = False
                code[todo[st == -2]] = _RANGE if len(truth) else _NO_TRUTH
                ok = np.flatnonzero(st >= 0)
                if ok.size:
                    pidx = todo[ok]
                    if len(qs) == 1:  # one send time (the usual tick): rows of one position table
                        d3 = qs[0].take(js[pidx], axis=0) - qs[0].take(self._rid[ri[pidx]], axis=0)
                    else:
                        Q = np.stack(qs)
                        g = st[ok]
                        d3 = Q[g, js[pidx]] - Q[g, self._rid[ri[pidx]]]
                    dx, dy, dz = d3[:, 0], d3[:, 1], d3[:, 2]
                    d = np.sqrt(dx * dx + dy * dy + dz * dz)
                    far = ~(d < range_m)
                    code[pidx[far]] = _RANGE
        und = (code < 0) & resolved
        lost = self._lost[mi, ri]
        code[und & lost] = _LOSS
        cand = np.flatnonzero(und & ~lost)
        n_applied = 0
        if cand.size:
            cm, cr, cj = mi[cand], ri[cand], js[cand]
            ct = self._ts[cm]
            cs = self._seq[cm]
            ht, hs, hv = self._ht[cr, cj], self._hs[cr, cj], self._hv[cr, cj]
            acc = ~(t_now_s - ct > self.staleness_s) & (~hv | (ct > ht) | ((ct == ht) & (cs > hs)))
            grp = cr * n + cj
            crow = np.empty(cm.size, dtype=bool)  # cm is sorted: its distinct rows from a diff
            crow[0] = True
            np.not_equal(cm[1:], cm[:-1], out=crow[1:])
            if np.bincount(self._snd[cm[crow]], minlength=1).max() == 1:  # no sender in two rows
                sel = np.flatnonzero(acc)
            else:  # several messages of one link due at once: BusReceiver's heap order per link
                order = np.lexsort((cm, cs, tk[cm, cr], grp))
                o_ct, o_cs, o_g = ct[order], cs[order], grp[order]
                vo = np.lexsort((o_cs, o_ct))  # dense rank of (t_s, seq)
                sv_t, sv_s = o_ct[vo], o_cs[vo]
                newv = np.ones(vo.size, dtype=np.int64)
                newv[1:] = (sv_t[1:] != sv_t[:-1]) | (sv_s[1:] != sv_s[:-1])
                rank = np.empty(vo.size, dtype=np.int64)
                rank[vo] = np.cumsum(newv)
                v = o_g * (vo.size + 2) + rank
                inc = np.maximum.accumulate(v)
                exc = np.empty_like(inc)
                exc[0] = -1
                exc[1:] = inc[:-1]
                first = np.ones(v.size, dtype=bool)
                first[1:] = o_g[1:] != o_g[:-1]
                exc[first] = -1
                o_acc = acc[order] & (v > exc)
                acc = np.zeros_like(acc)
                acc[order] = o_acc
                # the held entry after this call: the last accepted message of each link
                a_sorted = order[o_acc]
                ga = grp[a_sorted]
                last = np.ones(a_sorted.size, dtype=bool)
                last[:-1] = ga[1:] != ga[:-1]
                sel = a_sorted[last]
            code[cand] = np.where(acc, _DELIVERED, _LATE)
            n_applied = int(np.count_nonzero(acc))
            if sel.size:
                sr, sj, sm = cr[sel], cj[sel], cm[sel]
                self._ht[sr, sj] = ct[sel]
                self._hs[sr, sj] = cs[sel]
                self._hv[sr, sj] = True
                self._hnb[sr, sj] = self._nb[sm]
                self._dirty[sr] = True
                if self._aw is not None:  # neighbour_arrays(): the held rows (flat (R * n) index: one put)
                    # each row's bytes as one item (a void view of the two float64 tables): the same copy
                    item = np.dtype((np.void, self._hrow.strides[0]))
                    self._hrow.view(item)[sr * n + sj, 0] = self._mrow.view(item)[sm, 0]
                self.version += 1
        done = np.flatnonzero(resolved)
        if done.size:
            flat = (code[done] * R + ri[done]) * n + js[done]
            np.add.at(self._cnt.reshape(-1), flat, 1)
            tk[mi[done], ri[done]] = _INF
            self._compact()
        return n_applied

    def neighbours(self, receiver_id: int, t_now_s: float) -> list[Neighbour]:
        """Fresh neighbours of one hosted receiver (== BusReceiver.neighbours); shared, read-only."""
        r = self._index[receiver_id]
        if self._single is not None:
            return self._single.neighbours(t_now_s)
        st = self.staleness_s
        lst = self._c_list[r]
        if not self._dirty[r] and t_now_s >= self._c_from_a[r] and (not lst or t_now_s - self._c_min_a[r] <= st):
            return list(lst)
        # rebuild the lists of every receiver whose cache is invalid, at once (exact: entries
        # change only in deliver, which marks the receivers dirty, and only go stale with time)
        rs = np.flatnonzero(self._dirty | (t_now_s < self._c_from_a) | (t_now_s - self._c_min_a > st))
        ht = self._ht[rs]
        fresh = t_now_s - ht <= st
        flat = self._hnb[rs][fresh].tolist()
        ends = np.cumsum(fresh.sum(axis=1)).tolist()
        t_min = np.where(fresh, ht, _INF).min(axis=1)
        self._dirty[rs] = False
        self._c_from_a[rs] = t_now_s
        self._c_min_a[rs] = t_min
        start = 0
        for q, end in zip(rs.tolist(), ends, strict=True):
            self._c_list[q] = flat[start:end]
            start = end
        out = self._c_list[r]
        return list(out)

    def neighbour_lists(self, receiver_ids: Sequence[int], t_now_s: float | Sequence[float]
                        ) -> NeighbourLists | list[list[Neighbour]]:
        """``[self.neighbours(i, t_i) for i in receiver_ids]`` as a lazy `NeighbourLists`, whose
        ``arrays(width)`` gives the same neighbours as flat numeric rows (`neighbour_arrays`). t_now_s:
        one time for all or one per receiver. A delegating (K = 1) receiver returns plain lists."""
        if self._single is not None:
            ts = [t_now_s] * len(receiver_ids) if isinstance(t_now_s, (int, float)) else list(t_now_s)
            return [self.neighbours(i, t) for i, t in zip(receiver_ids, ts, strict=True)]
        return NeighbourLists(self, receiver_ids, t_now_s)

    def _track_arrays(self, width: int) -> None:
        """Keep numeric rows of width `width` from now on: converted from the Neighbour objects of
        the queued messages and held entries once, then per new message (`_flush_new`) and per
        applied delivery (`deliver`)."""
        self._flush_new()
        self._aw = width
        cap, M, R, n = self._cap, self._M, self._R, self.n
        self._mrow = np.zeros((cap, 10 + width))
        if M:
            self._mrow[:M] = message_rows(self._nb[:M].tolist(), width)
        self._hrow = np.zeros((R * n, 10 + width))  # [receiver * n + sender]: message_rows of the held entry
        held = np.flatnonzero(self._hnb.reshape(-1) != None)  # noqa: E711 (elementwise on an object array)
        if held.size:
            self._hrow[held] = message_rows(self._hnb.reshape(-1)[held].tolist(), width)
        self._na_cache: dict[tuple, tuple[int, float, float, NeighbourArrays]] = {}

    def neighbour_arrays(self, receiver_ids: Sequence[int], t_now_s: float | Sequence[float],
                         block_width: int) -> NeighbourArrays:
        """The neighbours `neighbours(i, t_i)` of several hosted receivers as flat rows (see
        `NeighbourArrays`), in the same order as the lists: receiver by receiver, senders ascending.
        The first call (or one with another block_width) converts what is held; later calls only
        index arrays kept up to date by `deliver`."""
        if self._single is not None:
            raise ValueError("neighbour_arrays: not kept by a delegating (single receiver) HostReceiver")
        if self._aw != block_width:
            self._track_arrays(int(block_width))
        key = tuple(receiver_ids)
        # one time for all: nothing delivered since and every row still fresh: the same arrays (as neighbours())
        if isinstance(t_now_s, (int, float)):
            hit = self._na_cache.get(key)
            if (hit is not None and hit[0] == self.version and t_now_s >= hit[1]
                    and t_now_s - hit[2] <= self.staleness_s):
                return hit[3]
        rows = self._ri_of[np.asarray(key, dtype=np.int64)]
        if (rows < 0).any():
            raise KeyError(f"neighbour_arrays: not hosted here: {np.asarray(key)[rows < 0].tolist()}")
        n = self.n
        t = np.asarray(t_now_s, dtype=float)
        ht = self._ht[rows]
        fresh = (t[:, None] if t.ndim else t) - ht <= self.staleness_s  # == neighbours(): held and fresh
        f = np.flatnonzero(fresh)  # (position, sender) row-major: the lists' order
        owner = f // n
        sender = f - owner * n
        if rows.size == self._R and (rows == self._rid_pos).all():
            flat = f  # all hosted receivers in their order (the batch runner)
        else:
            flat = rows[owner] * n + sender  # into the (R * n) tables
        t_s = self._ht.reshape(-1).take(flat)
        vals, ok, st = unpack_rows(self._hrow.take(flat, axis=0))
        out = NeighbourArrays(counts=np.bincount(owner, minlength=rows.size), owner=owner, sender=sender, t_s=t_s,
                              vals=vals, ok=ok, status=st, version=self.version)
        for a in (out.counts, owner, sender, t_s, vals, ok, st):
            a.flags.writeable = False  # handed out again while nothing changes
        if isinstance(t_now_s, (int, float)):
            if len(self._na_cache) > 8:
                self._na_cache.clear()
            self._na_cache[key] = (self.version, float(t_now_s), float(t_s.min()) if t_s.size else math.inf, out)
        return out
