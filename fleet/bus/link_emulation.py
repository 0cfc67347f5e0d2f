"""Radio emulation for one (sender -> receiver) link, evaluated at the receiver on sim time.

Why at the receiver: a broadcast radio delivers the same transmission to some receivers and not
others (range, fading). Over Zenoh every companion subscribes to the whole fleet, so each
receiver decides for itself, per incoming link, whether a message "would have arrived".

Why counter-based randomness: every random draw is a hash of (fleet seed, sender, receiver,
seq, stream) (SplitMix64), not the next value of a stateful RNG. The decision for message `seq`
on link j->i is therefore the same whatever the thread timing, the poll rate, or which other
links' messages arrived first; a rerun with the same seed drops exactly the same messages.

Why sim time: latency and jitter add to the sender's sim timestamp; a message is delivered once
the receiver's sim time reaches t_send + latency + jitter. Lockstep or faster-than-real-time
runs therefore see the same network as real-time runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

_M64 = (1 << 64) - 1
_INV_2_53 = 1.0 / (1 << 53)

# Independent random streams per message.
STREAM_LOSS = 1
STREAM_GE_TRANSITION = 2
STREAM_GE_LOSS = 3
STREAM_JITTER = 4
STREAM_GE_INIT = 5

MAX_GE_GAP = 10_000  # a seq gap larger than this re-initialises the chain from its stationary law


def splitmix64(x: int) -> int:
    """SplitMix64 finaliser: a fast, well-mixed 64-bit hash."""
    x = (x + 0x9E3779B97F4A7C15) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    return x ^ (x >> 31)


def link_key(seed: int, sender: int, receiver: int) -> int:
    """64-bit key of the link sender -> receiver under a fleet seed."""
    h = splitmix64(seed & _M64)
    h = splitmix64(h ^ (sender & _M64))
    return splitmix64(h ^ ((receiver + 0x51ED) & _M64))


def uniform(key: int, seq: int, stream: int) -> float:
    """Deterministic U[0, 1) for (link key, seq, stream): splitmix64(key ^ splitmix64((seq << 8) ^ stream)).

    The two SplitMix64 rounds are inlined (same bits as `splitmix64`, ~2x faster in CPython).
    """
    x = (((seq << 8) ^ stream) + 0x9E3779B97F4A7C15) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    x = ((key ^ x ^ (x >> 31)) + 0x9E3779B97F4A7C15) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    return ((x ^ (x >> 31)) >> 11) * _INV_2_53


_U64 = np.uint64
_DRAW_BLOCK = 256  # per-link draws computed ahead, vectorised, for the loss/jitter streams


def uniform_block(key: int, seq0: int, count: int, stream: int) -> list[float]:
    """[uniform(key, s, stream) for s in seq0 .. seq0 + count - 1], bit-identical, vectorised."""
    x = ((np.arange(seq0, seq0 + count, dtype=_U64) << _U64(8)) ^ _U64(stream)) + _U64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> _U64(27))) * _U64(0x94D049BB133111EB)
    x = (_U64(key) ^ x ^ (x >> _U64(31))) + _U64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> _U64(27))) * _U64(0x94D049BB133111EB)
    return (((x ^ (x >> _U64(31))) >> _U64(11)).astype(np.float64) * _INV_2_53).tolist()


@dataclass(frozen=True)
class GilbertElliott:
    """Two-state burst-loss chain, stepped once per message of a link.

    In state good a message is lost with probability loss_good, in state bad with loss_bad.
    Before each message the chain moves good->bad with p_good_to_bad, bad->good with
    p_bad_to_good. With loss_good = 0 and loss_bad = 1 loss bursts are the bad sojourns, of mean
    length 1 / p_bad_to_good messages.
    """

    p_good_to_bad: float = 0.0
    p_bad_to_good: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"GilbertElliott.{name} = {v} not in [0, 1]")
        if self.p_good_to_bad > 0 and self.p_bad_to_good == 0:
            raise ValueError("p_bad_to_good = 0 makes the bad state absorbing")

    @property
    def stationary_p_bad(self) -> float:
        s = self.p_good_to_bad + self.p_bad_to_good
        return 0.0 if s == 0 else self.p_good_to_bad / s

    @property
    def mean_loss(self) -> float:
        pb = self.stationary_p_bad
        return pb * self.loss_bad + (1 - pb) * self.loss_good


@dataclass(frozen=True)
class LinkParams:
    """Radio parameters, one set per fleet (every link uses the same values and the fleet seed).

    range_m: a message from j reaches i only if their TRUE distance at send time is < range_m.
    p_loss: independent (Bernoulli) loss probability per message, on top of burst loss.
    burst: optional Gilbert-Elliott burst loss.
    latency_s, jitter_s: delivery at t_send + latency_s + U[0, jitter_s) (sim seconds). Jitter
        can reorder messages; a message older than the one already held is counted "late".
    bandwidth_Bps: optional cap in payload bytes per sim second PER SENDER (a token bucket of
        depth bandwidth_burst_bytes, default 0.1 s worth and at least one 4 KiB message). Over
        budget the sender "could not transmit": dropped for every receiver alike.
    seed: fleet seed for all random draws.
    """

    range_m: float = math.inf
    p_loss: float = 0.0
    burst: GilbertElliott | None = None
    latency_s: float = 0.0
    jitter_s: float = 0.0
    bandwidth_Bps: float | None = None
    bandwidth_burst_bytes: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.range_m > 0):
            raise ValueError(f"range_m = {self.range_m} must be > 0")
        if not (0.0 <= self.p_loss <= 1.0):
            raise ValueError(f"p_loss = {self.p_loss} not in [0, 1]")
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0):
            raise ValueError(f"latency_s = {self.latency_s} must be finite and >= 0")
        if not (math.isfinite(self.jitter_s) and self.jitter_s >= 0):
            raise ValueError(f"jitter_s = {self.jitter_s} must be finite and >= 0")
        if self.bandwidth_Bps is not None and not (self.bandwidth_Bps > 0):
            raise ValueError(f"bandwidth_Bps = {self.bandwidth_Bps} must be > 0 or None")

    @property
    def bucket_depth_bytes(self) -> float:
        if self.bandwidth_Bps is None:
            return math.inf
        if self.bandwidth_burst_bytes is not None:
            return float(self.bandwidth_burst_bytes)
        return max(0.1 * self.bandwidth_Bps, 4096.0)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LinkParams:
        """Build from a scenario table, e.g. {range_m, p_loss, latency_s, burst = {...}}."""
        d = dict(d)
        burst = d.pop("burst", None)
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown link parameters: {sorted(unknown)}")
        return cls(burst=GilbertElliott(**burst) if burst else None, **d)


@dataclass
class Decision:
    """Outcome of the random part of the emulation for one message (range is decided later)."""

    lost: bool
    over_bandwidth: bool
    t_deliver_s: float


@dataclass
class LinkChannel:
    """State of one link sender -> receiver at the receiver: GE chain, token bucket, last seq."""

    params: LinkParams
    sender: int
    receiver: int
    key: int = field(init=False)
    ge_bad: bool = field(default=False, init=False)
    last_seq: int = field(default=-1, init=False)
    last_t_s: float = field(default=-math.inf, init=False)
    tokens: float = field(default=0.0, init=False)
    bucket_t_s: float = field(default=-math.inf, init=False)
    _draws: dict[int, tuple[int, list[float]]] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        self.key = link_key(self.params.seed, self.sender, self.receiver)
        self.tokens = self.params.bucket_depth_bytes

    def draw(self, seq: int, stream: int) -> float:
        """uniform(self.key, seq, stream), served from a block computed ahead (same bits)."""
        blk = self._draws.get(stream)
        if blk is not None:
            i = seq - blk[0]
            if 0 <= i < _DRAW_BLOCK:
                return blk[1][i]
        vals = uniform_block(self.key, seq, _DRAW_BLOCK, stream)
        self._draws[stream] = (seq, vals)
        return vals[0]

    def reset(self) -> None:
        """Sender restarted (seq went back while time went forward)."""
        self.last_seq = -1
        self.last_t_s = -math.inf
        self.ge_bad = False
        self.tokens = self.params.bucket_depth_bytes
        self.bucket_t_s = -math.inf

    def _step_ge(self, seq: int) -> None:
        ge = self.params.burst
        assert ge is not None
        if self.last_seq < 0 or seq - self.last_seq > MAX_GE_GAP:
            self.ge_bad = uniform(self.key, seq, STREAM_GE_INIT) < ge.stationary_p_bad
            return
        for m in range(self.last_seq + 1, seq + 1):
            u = uniform(self.key, m, STREAM_GE_TRANSITION)
            self.ge_bad = (u >= ge.p_bad_to_good) if self.ge_bad else (u < ge.p_good_to_bad)

    def decide(self, seq: int, t_send_s: float, size_bytes: int) -> Decision:
        """Draw loss/jitter for message `seq` (must be called in increasing seq order)."""
        return Decision(*self.decide_tuple(seq, t_send_s, size_bytes))

    def decide_tuple(self, seq: int, t_send_s: float, size_bytes: int) -> tuple[bool, bool, float]:
        """`decide` without the Decision object: (lost, over_bandwidth, t_deliver_s) (hot path)."""
        p = self.params
        lost = p.p_loss > 0 and self.draw(seq, STREAM_LOSS) < p.p_loss
        if p.burst is not None:
            self._step_ge(seq)
            q = p.burst.loss_bad if self.ge_bad else p.burst.loss_good
            lost = (self.draw(seq, STREAM_GE_LOSS) < q) or lost
        over = False
        if p.bandwidth_Bps is not None:
            if self.bucket_t_s > -math.inf:
                dt = max(0.0, t_send_s - self.bucket_t_s)
                self.tokens = min(p.bucket_depth_bytes, self.tokens + dt * p.bandwidth_Bps)
            self.bucket_t_s = max(self.bucket_t_s, t_send_s)
            if self.tokens >= size_bytes:
                self.tokens -= size_bytes
            else:
                over = True
        self.last_seq = seq
        self.last_t_s = t_send_s
        if p.jitter_s > 0:
            return lost, over, t_send_s + p.latency_s + p.jitter_s * self.draw(seq, STREAM_JITTER)
        return lost, over, t_send_s + p.latency_s + 0.0
