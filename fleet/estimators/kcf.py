"""Kalman-Consensus Filter (paper 000, section 3.1), one instance per drone.

Continuous form in the paper:
    x_hat' = A x_hat + K (z - H x_hat) + mu P sum_j (x_hat_j - x_hat),  K = P H^T R^-1
    P'     = A P + P A^T + B Q B^T - K R K^T

Discretisation at the control step dt (each call of :meth:`KalmanConsensusFilter.step`):
  1. predict with the exact transition F = expm(A dt) and Qd from Van Loan (filterpy predict);
  2. consensus: x_hat += g P sum_j (x_hat_j - x_hat) with g = min(mu dt, c / (|N| lambda_max(P)))
     and c = ``consensus_cap`` (< 1, default 0.5). Writing M = g |N| P, the step is
     x_hat <- (I - M) x_hat + M mean_j(x_hat_j), and the eigenvalues of M (P is symmetric
     positive definite) lie in (0, c] subset (0, 1): along every eigen-direction of P the estimate
     moves a fraction < 1 of the way to the neighbour mean, never past it. That is the discrete
     analogue of the paper's consensus flow; without the cap an explicit Euler step of mu P at a
     large P (a drone that has not seen the leader for a while) would overshoot and diverge.
     Neighbour estimates are propagated to the current time with expm(A age) first; stale
     (age > max_age_s), wrong-sized or non-finite ones are ignored;
  3. measurement update when z is present: the discrete Kalman update (filterpy update) with
     R = R_i (the paper's K R K^T term in the P flow is what the discrete update does).
P is not changed by consensus (the paper's P flow has no consensus term); to keep a drone that
never sees the leader numerically sane, P is scaled down when lambda_max(P) > p_max.

Leader state x = [q, p, u] (NED m, m/s, m/s^2). Q: continuous jerk PSD (m^2/s^5), R: per-sample
measurement covariance (m^2, (m/s)^2, (m/s^2)^2). Before the first measurement or neighbour
estimate, the filter is uninitialised and :attr:`x` is NaN (neighbours ignore NaN blocks).
"""

from __future__ import annotations

import operator
from collections.abc import Iterable, Sequence
from typing import cast

import numpy as np
from filterpy.kalman import KalmanFilter

from simulator.worlds.leader import A_LEADER, B_LEADER, discretise

DIM = 9
DT_BUCKET_S = 1e-4  # transition-cache resolution (see KalmanConsensusFilter._transition)
_TRANSITIONS: dict[tuple[bytes, int], tuple[np.ndarray, np.ndarray]] = {}
_TRANSITIONS_MAX = 4096


def measurement_matrix(kind: str = "full") -> np.ndarray:
    """H_i: "full" = I9 (the leader sensor reports [q, p, u]), "pos_vel" = first 6 states."""
    if kind == "full":
        return np.eye(DIM)
    if kind == "pos_vel":
        return np.eye(DIM)[:6]
    raise ValueError(f"unknown measurement kind {kind!r}")


class KalmanConsensusFilter:
    """Per-drone KCF over the 9-state leader model; call :meth:`step` once per control tick."""

    _batch_key: tuple  # set on first use by _config_key
    _state_bank: _StateBank  # set on a group's first filter by _bank

    def __init__(
        self,
        q_psd: float | np.ndarray = 1.0,
        r_meas: float | np.ndarray = 0.5,
        mu: float = 1.0,
        *,
        H: np.ndarray | None = None,
        p0_diag: float | np.ndarray | Sequence[float] = (100.0,) * 3 + (25.0,) * 3 + (4.0,) * 3,
        consensus_cap: float = 0.5,
        max_age_s: float = 1.0,
        p_max: float = 1e6,
    ) -> None:
        if mu < 0 or not 0 < consensus_cap < 1:
            raise ValueError("need mu >= 0 and 0 < consensus_cap < 1")
        self.H = measurement_matrix() if H is None else np.asarray(H, dtype=float)
        m = self.H.shape[0]
        self.Q = np.asarray(q_psd, dtype=float) * np.eye(3) if np.ndim(q_psd) == 0 else np.asarray(q_psd)
        r = np.asarray(r_meas, dtype=float)
        self.R = r * np.eye(m) if r.ndim == 0 else (np.diag(r) if r.ndim == 1 else r)
        self.mu = float(mu)
        self.consensus_cap = float(consensus_cap)
        self.max_age_s = float(max_age_s)
        self.p_max = float(p_max)
        self.P0 = np.diag(np.broadcast_to(np.asarray(p0_diag, dtype=float), (DIM,)))
        self.kf = KalmanFilter(dim_x=DIM, dim_z=m)
        self.kf.H = self.H.copy()
        self.kf.R = self.R.copy()
        self.kf.P = self.P0.copy()
        self.initialised = False
        self.last_consensus_gain = 0.0
        self.last_n_neighbours = 0
        self.last_innovation = np.full(m, np.nan)
        self._q_key = np.asarray(self.Q, dtype=float).tobytes()

    # -- state -----------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """Estimate [q, p, u] (9,), NaN until initialised."""
        return self.kf.x.ravel().copy() if self.initialised else np.full(DIM, np.nan)

    @property
    def P(self) -> np.ndarray:
        return self.kf.P.copy()

    def _transition(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(F, Qd) for a step of dt_s, from a cache shared by every filter with the same Q.

        discretise() costs ~4 ms (Van Loan), so it must not run per drone and tick. In lockstep every
        dt is a multiple of the control period and all filters see the same floats, so a handful of
        entries serve the whole fleet (bit-identical to computing each). In real time dt jitters: it
        is bucketed to DT_BUCKET_S (0.1 ms; the matrices of the bucket's first dt are used, a step
        length error of at most 0.1 ms, a 0.2 mm leader position error at 2 m/s)."""
        key = (self._q_key, round(dt_s / DT_BUCKET_S))
        hit = _TRANSITIONS.get(key)
        if hit is None:
            if len(_TRANSITIONS) >= _TRANSITIONS_MAX:
                _TRANSITIONS.clear()
            hit = _TRANSITIONS[key] = discretise(A_LEADER, B_LEADER, self.Q, dt_s)
        return hit

    def _init_from(self, x0: np.ndarray) -> None:
        self.kf.x = np.asarray(x0, dtype=float).reshape(DIM, 1).copy()
        self.kf.P = self.P0.copy()
        self.initialised = True

    # -- one tick --------------------------------------------------------------------------
    def step(
        self,
        dt_s: float,
        z: np.ndarray | None = None,
        neighbour_estimates: Iterable[np.ndarray] = (),
        neighbour_ages_s: Iterable[float] | None = None,
    ) -> np.ndarray:
        """Predict by dt_s, fuse neighbour estimates (consensus), then the measurement z (or None).

        ``neighbour_estimates``: their x_hat_j (9,) as received; ``neighbour_ages_s``: how old
        each is (s), used to propagate them to now and to drop stale ones. Returns the estimate.
        """
        ests = list(neighbour_estimates)
        ages = None if neighbour_ages_s is None else np.asarray(list(neighbour_ages_s), dtype=float).ravel()
        valid = [k for k, xj in enumerate(ests) if np.size(xj) == DIM]
        if valid:
            arr = np.array([np.asarray(ests[k], dtype=float).ravel() for k in valid])
            age = np.zeros(len(valid)) if ages is None else ages[valid]
        else:
            arr, age = np.zeros((0, DIM)), np.zeros(0)
        return self.step_arrays(dt_s, z, arr, age)

    def step_arrays(self, dt_s: float, z: np.ndarray | None, ests: np.ndarray, ages_s: np.ndarray) -> np.ndarray:
        """:meth:`step` with the neighbour estimates as one (K, 9) array and their ages (K,) (fast path)."""
        ests = np.asarray(ests, dtype=float).reshape(-1, DIM)
        ages_s = np.asarray(ages_s, dtype=float).reshape(-1)
        ok = np.isfinite(ests).all(axis=1) & np.isfinite(ages_s) & (ages_s <= self.max_age_s) & (ages_s >= -1e-6)
        xs = ests[ok]
        a = np.where(ages_s[ok] > 1e-9, ages_s[ok], 0.0)[:, None]
        if xs.shape[0]:  # propagate to now: expm(A age) = I + A age + A^2 age^2 / 2 (A^3 = 0)
            q, p, u = xs[:, :3], xs[:, 3:6], xs[:, 6:]
            xs = np.concatenate([q + p * a + 0.5 * u * a * a, p + u * a, u], axis=1)
        nbrs = xs
        zv = None
        if z is not None:
            zv = np.asarray(z, dtype=float).ravel()
            if zv.shape != (self.H.shape[0],) or not np.all(np.isfinite(zv)):
                zv = None

        if not self.initialised:
            if zv is not None:
                x0 = np.linalg.lstsq(self.H, zv, rcond=None)[0]
                self._init_from(x0)
                self.last_innovation = np.zeros(self.H.shape[0])
                self.last_n_neighbours = len(nbrs)
                return self.x
            if len(nbrs):
                self._init_from(np.mean(nbrs, axis=0))
                self.last_n_neighbours = len(nbrs)
                return self.x
            return self.x

        if dt_s > 0:
            f, qd = self._transition(dt_s)
            self.kf.F, self.kf.Q = f, qd
            self.kf.predict()

        self.last_n_neighbours = len(nbrs)
        self.last_consensus_gain = 0.0
        if len(nbrs) and self.mu > 0:
            x = self.kf.x.ravel()
            disagreement = np.sum(nbrs, axis=0) - len(nbrs) * x
            lam = float(np.linalg.eigvalsh(self.kf.P)[-1])
            g = min(self.mu * max(dt_s, 0.0), self.consensus_cap / (len(nbrs) * max(lam, 1e-12)))
            self.last_consensus_gain = g
            self.kf.x = (x + g * (self.kf.P @ disagreement)).reshape(DIM, 1)

        if zv is not None:
            self.kf.update(zv)
            self.last_innovation = np.asarray(self.kf.y).ravel().copy()

        if np.trace(self.kf.P) > self.p_max:  # trace >= lambda_max (P >= 0): cheap pre-check
            lam = float(np.linalg.eigvalsh(self.kf.P)[-1])
            if lam > self.p_max:
                self.kf.P *= self.p_max / lam
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)
        return self.x


def _config_key(f: KalmanConsensusFilter) -> tuple:
    """What must be equal for filters to be stepped in one batch (model, noise, gains, limits).

    Computed once per filter (the configuration is fixed at construction).
    """
    key = f.__dict__.get("_batch_key")
    if key is None:
        key = f._batch_key = _make_key(f)
    return key


def _make_key(f: KalmanConsensusFilter) -> tuple:
    return (f.H.tobytes(), f.H.shape, f.R.tobytes(), f.Q.tobytes(), f.mu, f.consensus_cap, f.max_age_s, f.p_max,
            getattr(f.kf, "_alpha_sq", 1.0), f.kf.inv, f.kf.R.tobytes(), f.kf.H.tobytes())


def pack_rows(owner: np.ndarray, sel: np.ndarray, vals: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows vals[sel] grouped by owner (ascending) into (n, K, ...) left-aligned, zero padded; counts (n,)."""
    outs, cnt = pack_rows_many(owner, sel, (vals,), n)
    return outs[0], cnt


def pack_rows_many(owner: np.ndarray, sel: np.ndarray, vals: Sequence[np.ndarray], n: int
                   ) -> tuple[list[np.ndarray], np.ndarray]:
    """`pack_rows` of several arrays with the same owner and selection (the index is computed once)."""
    o = owner[sel]
    cnt = np.bincount(o, minlength=n) if o.size else np.zeros(n, dtype=np.int64)
    k = int(cnt.max()) if n else 0
    dest = None
    if o.size:
        start = np.cumsum(cnt) - cnt
        dest = o * k + (np.arange(o.size) - start[o])  # flat row in the (n * k) padded layout
    outs = []
    for vals_ in vals:
        out = np.zeros((n * k,) + vals_.shape[1:])
        if dest is not None:
            out[dest] = vals_[sel]
        outs.append(out.reshape((n, k) + vals_.shape[1:]))
    return outs, cnt


def _neighbour_sums_np(xs: np.ndarray, ag: np.ndarray) -> np.ndarray:
    """Reference of `neighbour_sums`: propagate the padded (B, K, 9) rows by their ages (as
    step_arrays does; padding rows stay 0) and sum them over k (numpy's reduce: row by row)."""
    a = np.where(ag > 1e-9, ag, 0.0)[:, :, None]
    if xs.shape[1]:
        q, p, u = xs[:, :, :3], xs[:, :, 3:6], xs[:, :, 6:]
        prop = np.empty(xs.shape)
        prop[:, :, :3] = q + p * a + 0.5 * u * a * a
        prop[:, :, 3:6] = p + u * a
        prop[:, :, 6:] = u
        xs = prop
    return np.sum(xs, axis=1)


def _neighbour_sums_py(xs: np.ndarray, ag: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Kernel of `neighbour_sums`: the reference's float operations per element, in its order
    (q + p a + ((0.5 u) a) a, p + u a, u; numpy's sum starts from +0.0 and adds rows 0.. K-1).
    out (B, 9) must hold zeros."""
    nb, kk = ag.shape
    for b in range(nb):
        for k in range(kk):
            a = ag[b, k]
            if not a > 1e-9:
                a = 0.0
            for d in range(3):
                q = xs[b, k, d]
                p = xs[b, k, 3 + d]
                u = xs[b, k, 6 + d]
                v0 = (q + p * a) + ((0.5 * u) * a) * a
                v1 = p + u * a
                out[b, d] += v0
                out[b, 3 + d] += v1
                out[b, 6 + d] += u


try:
    from simulator.physics._numba import jit as _jit

    _neighbour_sums_kernel = _jit(_neighbour_sums_py)
except Exception:  # pragma: no cover - numba is a dependency; keep working without it
    _neighbour_sums_kernel = None


def neighbour_sums(xs: np.ndarray, ag: np.ndarray) -> np.ndarray:
    """sum_k expm(A age_bk) x_bk of padded neighbour rows xs (B, K, 9) with ages ag (B, K): the
    consensus sum of step_arrays_batch, bit-identical to `_neighbour_sums_np` (compiled: one
    pass, no (B, K, 9) temporaries; basic IEEE operations in the same order, no fused multiply-add)."""
    nb = ag.shape[0]
    out = np.zeros((nb, DIM))
    if _neighbour_sums_kernel is None or xs.dtype != np.float64 or ag.dtype != np.float64:
        return _neighbour_sums_np(xs, ag)
    if xs.shape[1]:
        _neighbour_sums_kernel(xs, ag, out)
    return out


def pack_index(owner: np.ndarray, sel: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The destinations `pack_rows` puts the rows sel into: (dest (m,) flat rows of the (n * k)
    padded layout, counts (n,), k = max count). Rows must be sorted by owner (stable) for `pack_rows`'s
    order, which is what `pack_rows_many` assumes too."""
    o = owner[sel]
    cnt = np.bincount(o, minlength=n) if o.size else np.zeros(n, dtype=np.int64)
    k = int(cnt.max()) if n else 0
    if not o.size:
        return np.zeros(0, dtype=np.int64), cnt, k
    start = np.cumsum(cnt) - cnt
    return o * k + (np.arange(o.size) - start[o]), cnt, k


def scatter_rows(dest: np.ndarray, rows: np.ndarray, sel: np.ndarray | None, n: int, k: int) -> np.ndarray:
    """(n, k, W) zeros with the rows[sel] (all rows if sel is None) of rows (M, W) put at the flat
    rows dest (`pack_index`): each row's bytes copied as one item (a void view), not element by
    element; the same array as ``out[dest] = rows[sel]``."""
    rows = np.asarray(rows, dtype=float)
    width = rows.shape[1]
    out = np.zeros((n * k, width))
    if dest.size:
        item = np.dtype((np.void, 8 * width))
        try:
            src = rows.view(item)  # (M, 1); needs a contiguous last axis
        except ValueError:
            out[dest] = rows if sel is None else rows[sel]
        else:
            out.view(item)[dest] = src if sel is None else src[sel]
    return out.reshape(n, k, width)


class _StateBank:
    """The x (B, 9, 1) and P (B, 9, 9) of a group of filters in two stacked arrays.

    Each filter's ``kf.x`` / ``kf.P`` is a view of its row (what the batched step writes), so a
    tick neither builds the stacks from 2B arrays nor writes 2B rows back. A filter whose x or P
    was rebound since (its scalar step, a re-initialisation, a caller's assignment) is noticed by
    identity and its row is copied in again (`sync`), so the bank never serves stale values.
    """

    __slots__ = ("filters", "x", "P", "xv", "Pv", "same_config")

    def __reduce__(self) -> tuple:
        # a copied or unpickled filter's x / P are no views of a copied bank: the copy starts empty
        # (its group builds a new bank and copies the rows in)
        return (_StateBank, ([],))

    def __init__(self, filters: Sequence[KalmanConsensusFilter]) -> None:
        self.filters = list(filters)
        nb = len(self.filters)
        self.x = np.zeros((nb, DIM, 1))
        self.P = np.zeros((nb, DIM, DIM))
        self.xv: list[np.ndarray | None] = [None] * nb  # the views handed to the filters
        self.Pv: list[np.ndarray | None] = [None] * nb
        # every filter configured like the first (`_config_key`, fixed at construction): no per-tick check
        self.same_config = bool(nb) and all(_config_key(f) == _config_key(self.filters[0]) for f in self.filters)

    def same(self, filters: Sequence[KalmanConsensusFilter]) -> bool:
        fl = self.filters
        return len(fl) == len(filters) and all(map(operator.is_, fl, filters))

    def sync(self, rows: Sequence[int]) -> None:
        """Copy in the x / P of the filters at rows that no longer hold their bank views."""
        fl, xv, Pv, X, P = self.filters, self.xv, self.Pv, self.x, self.P
        if len(rows) == len(fl):  # every filter (the usual call): all still on their views?
            kfs = [f.kf for f in fl]
            if all(map(operator.is_, [k.x for k in kfs], xv)) and all(map(operator.is_, [k.P for k in kfs], Pv)):
                return
        for b in rows:
            kf = fl[b].kf
            if kf.x is not xv[b]:
                X[b] = kf.x
                kf.x = xv[b] = X[b]
            if kf.P is not Pv[b]:
                P[b] = kf.P
                kf.P = Pv[b] = P[b]


def _bank(filters: list[KalmanConsensusFilter]) -> _StateBank:
    """The group's `_StateBank`, kept on its first filter (a new one when the group changed)."""
    f0 = filters[0]
    bank = f0.__dict__.get("_state_bank")
    if bank is None or not bank.same(filters):
        bank = f0._state_bank = _StateBank(filters)
    return bank


def _transitions(fl: list[KalmanConsensusFilter], pr: list[int], dts: list[float]
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[fl[k]._transition(d) for k, d in zip(pr, dts)]`` with one call per distinct dt.

    The filters share their configuration (so their Q and transition cache key); a repeated dt
    gets the same cache entry back, unless the shared cache could be cleared within these calls
    (then every call is made, as before)."""
    if len(_TRANSITIONS) + len(dts) >= _TRANSITIONS_MAX:
        return [fl[k]._transition(d) for k, d in zip(pr, dts, strict=True)]
    if dts and dts.count(dts[0]) == len(dts):  # one dt for all (lockstep)
        return [fl[pr[0]]._transition(dts[0])] * len(dts)
    memo: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    out = []
    for k, d in zip(pr, dts, strict=True):
        tr = memo.get(d)
        if tr is None:
            tr = memo[d] = fl[k]._transition(d)
        out.append(tr)
    return out


def step_arrays_batch(filters: list[KalmanConsensusFilter], dt_s: np.ndarray, zs: list[np.ndarray | None],
                      ests: np.ndarray, ages_s: np.ndarray, counts: np.ndarray, prepacked: bool = False,
                      z_checked: bool = False) -> np.ndarray:
    """Many filters' :meth:`KalmanConsensusFilter.step_arrays` at once; returns their x (B, 9).

    Row b is ``filters[b].step_arrays(dt_s[b], zs[b], ests[b, :counts[b]], ages_s[b, :counts[b]])``
    and the result is bit-identical to that call: the same numpy operations on stacked arrays
    (stacked matmul/inv/eigvalsh run the same BLAS/LAPACK kernel per matrix, the neighbour sum
    accumulates rows in the same order). Filters with a different configuration than the first,
    uninitialised ones and (B < 2) groups go through the scalar method. Each filter keeps its own
    x and P (views of the group's `_StateBank` rows after this call); filterpy's diagnostics
    (x_prior, S, K, ...) are not kept on the batched path.

    The consensus gain g = min(mu dt, cap / (k lambda_max(P))) needs lambda_max only when the
    second term can be the smaller: lambda_max <= ||P||_F and <= ||P^2||_F^(1/2) for a symmetric P,
    so a filter with cap / (k bound (1 + 1e-6)) >= mu dt has g = mu dt exactly and skips its
    eigvalsh (the margin covers the rounding of the bounds and of eigvalsh's own result).

    prepacked: the caller guarantees that every row b, k < counts[b] passes the filters' own
    neighbour check (finite estimate, finite age in [-1e-6, max_age_s] of filters[0]) and that
    the rows are left-aligned with zero padding (what `pack_rows` gives): they are used as they are
    instead of being checked and packed again (the same arrays result). z_checked: every z is None
    or a finite float64 (9,) array (what the KCF controller's `_prelude` passes), not checked again.
    """
    nb = len(filters)
    out = np.full((nb, DIM), np.nan)
    if nb == 0:
        return out
    ests = np.asarray(ests, dtype=float).reshape(nb, -1, DIM)
    ages_s = np.asarray(ages_s, dtype=float).reshape(nb, -1)
    counts = np.asarray(counts)
    dt_s = np.asarray(dt_s, dtype=float).reshape(nb)
    f0 = filters[0]
    key0 = _config_key(f0)
    m = f0.H.shape[0]
    zv: list[np.ndarray | None] = []
    for z in zs:
        v = None
        if z is not None:
            if z_checked and m == DIM:
                v = z
            else:
                v = np.asarray(z, dtype=float).ravel()
                if v.shape != (m,) or not np.all(np.isfinite(v)):
                    v = None
        zv.append(v)
    if prepacked:
        xs, ag, k_nb = ests, ages_s, counts
    else:
        col = np.arange(ests.shape[1])
        ok = (col[None, :] < counts[:, None]) & np.isfinite(ests).all(axis=2) & np.isfinite(ages_s)
        ok &= (ages_s <= f0.max_age_s) & (ages_s >= -1e-6)
        owner = np.repeat(np.arange(nb), ests.shape[1])
        (xs, ag), k_nb = pack_rows_many(owner, ok.ravel(), (ests.reshape(-1, DIM), ages_s.reshape(-1)), nb)
    vec = []
    bank = _bank(filters) if nb >= 2 else None
    same_cfg = bank is not None and bank.same_config
    for b, f in enumerate(filters):
        if bank is None or not f.initialised or (not same_cfg and f is not f0 and _config_key(f) != key0):
            out[b] = f.step_arrays(dt_s[b], zv[b], ests[b, :counts[b]], ages_s[b, :counts[b]])
        else:
            vec.append(b)
    if bank is None or not vec:
        return out
    bank.sync(vec)
    full = len(vec) == nb  # every filter: work on the bank itself, no row selection
    idx = np.array(vec)
    fl = [filters[b] for b in vec]
    if full:
        x, P = bank.x, bank.P  # (V, 9, 1), (V, 9, 9): updated in place (the filters' views)
    else:
        x, P = bank.x[idx], bank.P[idx]
    dt = dt_s[idx]
    pr = np.flatnonzero(dt > 0)
    if pr.size:
        # each filter's own cache (it keeps the first dt of a rounded key, as the scalar step does)
        trans = _transitions(fl, pr.tolist(), dt[pr].tolist())
        F0 = trans[0][0]
        if all(tr[0] is F0 for tr in trans):  # one dt for all (lockstep): the same matrices, broadcast
            F = np.broadcast_to(np.ascontiguousarray(F0), (pr.size, DIM, DIM))
            Qd = trans[0][1]
        else:
            # C-ordered cores: np.dot of the (Fortran-ordered) F equals a C-ordered matmul, not an F-ordered one
            F = np.ascontiguousarray(np.stack([tr[0] for tr in trans]))
            Qd = np.stack([tr[1] for tr in trans])
        for kp, tr in zip(pr.tolist(), trans, strict=True):
            kf = fl[kp].kf
            kf.F, kf.Q = tr
        if pr.size == len(vec):
            x[:] = np.matmul(F, x)
            P[:] = np.matmul(np.matmul(F, P), F.transpose(0, 2, 1)) + Qd
        else:
            x[pr] = np.matmul(F, x[pr])
            P[pr] = np.matmul(np.matmul(F, P[pr]), F.transpose(0, 2, 1)) + Qd

    kv = k_nb[idx]
    gains = np.zeros(len(vec))
    cs = np.flatnonzero(kv > 0) if f0.mu > 0 else np.zeros(0, dtype=np.int64)
    if cs.size:
        every = cs.size == len(vec)
        xc = x[cs, :, 0]
        kc = kv[cs]
        Pc = P if every else P[cs]
        # each neighbour row propagated to now (expm(A age) = I + A age + A^2 age^2 / 2, A^3 = 0) and summed
        sums = neighbour_sums(xs, ag)
        disagreement = (sums if every and full else sums[idx[cs]]) - kc[:, None] * xc
        g0 = f0.mu * np.maximum(dt[cs], 0.0)
        # lambda_max <= ||P||_F: where even that bound leaves mu dt the smaller term, g = mu dt
        bound = np.sqrt(np.einsum("bij,bij->b", Pc, Pc)) * (1.0 + 1e-6)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            easy = np.isfinite(bound) & (f0.consensus_cap / (kc * np.maximum(bound, 1e-12)) >= g0)
        if easy.all():
            g = g0
        else:
            g = g0.copy()
            hard = np.flatnonzero(~easy)
            # the tighter lambda_max <= ||P^2||_F^(1/2) for the others (9 x 9 products are cheaper than eigvalsh)
            Ph = Pc[hard]
            P2 = np.matmul(Ph, Ph)
            bound2 = np.sqrt(np.sqrt(np.einsum("bij,bij->b", P2, P2))) * (1.0 + 1e-6)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                easy2 = np.isfinite(bound2) & (f0.consensus_cap / (kc[hard] * np.maximum(bound2, 1e-12)) >= g0[hard])
            hard = hard[~easy2]
            if hard.size:
                lam = np.linalg.eigvalsh(Pc[hard])[:, -1]
                g[hard] = np.minimum(g0[hard], f0.consensus_cap / (kc[hard] * np.maximum(lam, 1e-12)))
        gains[cs] = g
        x[cs, :, 0] = xc + g[:, None] * np.matmul(Pc, disagreement[:, :, None])[:, :, 0]

    up = [k for k, b in enumerate(vec) if zv[b] is not None]
    innov = None
    if up:
        H, R = f0.kf.H, f0.kf.R
        ui = np.array(up)
        # up: rows with a sample
        z = np.array(cast("list[np.ndarray]", [zv[vec[k]] for k in up]), dtype=float)[:, :, None]
        xu, Pu = x[ui], P[ui]
        y = z - np.matmul(H, xu)
        PHT = np.matmul(Pu, H.T)
        S = np.matmul(H, PHT) + R
        SI = np.linalg.inv(S)
        K = np.matmul(PHT, SI)
        x[ui] = xu + np.matmul(K, y)
        I_KH = f0.kf._I - np.matmul(K, H)
        P[ui] = np.matmul(np.matmul(I_KH, Pu), I_KH.transpose(0, 2, 1)) + np.matmul(np.matmul(K, R),
                                                                                   K.transpose(0, 2, 1))
        innov = y[:, :, 0]

    # with a non-negative diagonal, 9 max(diag) bounds the trace (and its rounding): where even that
    # stays under p_max (the usual case) no filter is over it
    diag = P.diagonal(axis1=1, axis2=2)
    small = len(P) and diag.min() >= 0.0 and diag.max() * DIM * (1.0 + 1e-9) <= f0.p_max
    big = np.zeros(0, dtype=np.int64) if small else np.flatnonzero(np.trace(P, axis1=1, axis2=2) > f0.p_max)
    if big.size:
        lam = np.linalg.eigvalsh(P[big])[:, -1]
        for kb, lk in zip(big, lam, strict=True):
            if lk > f0.p_max:
                P[kb] *= f0.p_max / float(lk)
    if full:
        np.multiply(0.5, P + P.transpose(0, 2, 1), out=P)
    else:
        bank.x[idx] = x
        bank.P[idx] = 0.5 * (P + P.transpose(0, 2, 1))
    for f, kn, g_ in zip(fl, kv.tolist(), gains.tolist(), strict=True):
        f.last_n_neighbours = kn
        f.last_consensus_gain = g_
    if innov is not None:
        for j, k in enumerate(up):
            fl[k].kf.y = innov[j][:, None]
            fl[k].last_innovation = innov[j].copy()
    out[idx] = x[:, :, 0]
    return out
