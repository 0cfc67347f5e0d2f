"""Paper 000's flocking law u_i = u_alpha + u_beta + u_gamma, as pure vectorised functions.

    u_alpha = k1 sum_j phi(r_ij) (p_j - p_i),
              phi(r) = (1/alpha) [(1 + r^2)^-beta - (1 + d_max^2)^-beta] for r <= d_max, else 0
    u_beta  = k2 sum_j a_ij [ sigma1/(2 r^2) <p_j - p_i, q_j - q_i> (q_j - q_i)
                              + sigma2/(2 r) (r - R0) (q_j - q_i) ],   a_ij = 1 iff r_ij < d_max
    u_gamma = gamma_i [ u_hat - k3 (q_i - q_hat) - k4 (p_i - p_hat) ]

Frames: any consistent Cartesian frame (NED here); q in m, p in m/s, u in m/s^2.
alpha, beta are not in the paper's table: defaults alpha = 0.5, beta = 1 (docs/flocking.md).

``potential = "paper"`` (default) is the law above. ``potential = "near"`` is a documented
variant: the sigma2 spring acts only on neighbours with r_ij < near_ratio * R0 (Olfati-Saber's
lattice flocking, interaction range r = kappa d with kappa = 1.2), so far agents no longer pull
the flock together; the sigma1 and alignment terms are unchanged.
The output is then limited in norm to ``a_max_mps2`` (direction kept).

Obstacle neighbours (`flocking_accel_one`'s ``obstacle`` mask: landed or crashed drones, by their
bus status; issue 12) take no part in the consensus terms: no velocity coupling (u_alpha and the
sigma1 part are 0 for them, and they leave the coupling gains) and only the repulsive half of the
sigma2 spring (r < R0). The paper's law has no such agents: a flight where every neighbour flies
is exactly the paper's.

``coupling_dt_s > 0`` (variant, off by default) scales the velocity-coupling terms (u_alpha and
the sigma1 part of u_beta) of agent i by min(1, coupling_cap / (dt G_i)), where
G_i = k1 sum_j phi(r_ij) + k2 sigma1/2 |N_i| is its total velocity-coupling gain: with 50 agents
inside d_max, G_i ~ 190 1/s and a sampled (explicit) law at dt = 20 ms has dt G_i ~ 3.7 > 2,
i.e. it chatters on the acceleration limit. The cap keeps dt G_i <= coupling_cap.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np


@dataclass(frozen=True)
class FlockingParams:
    k1: float = 7.5
    k2: float = 5.0
    k3: float = 0.75
    k4: float = 0.75
    sigma1: float = 1.5
    sigma2: float = 0.8
    R0_m: float = 15.0
    d_max_m: float = 60.0
    alpha: float = 0.5
    beta: float = 1.0
    R_max_m: float = 60.0
    a_max_mps2: float = 10.0  # norm limit of u_i; <= 0 disables
    potential: str = "paper"  # "paper" | "near"
    near_ratio: float = 1.2
    coupling_dt_s: float = 0.0  # > 0: cap velocity coupling for this control period (variant)
    coupling_cap: float = 0.5
    interaction_tau_s: float = 0.0  # > 0: scale u_alpha + u_beta for an inner loop of this lag (6-DOF variant)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "potential":
                if v not in ("paper", "near"):
                    raise ValueError(f"potential: {v!r} not 'paper' or 'near'")
            elif not np.isfinite(v):
                raise ValueError(f"{f.name}: must be finite")
        for name in ("alpha", "beta", "d_max_m", "R0_m", "near_ratio"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be > 0")

    @classmethod
    def from_mapping(cls, m: dict[str, Any]) -> FlockingParams:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in m.items() if k in names})


def phi(r_m: np.ndarray, alpha: float, beta: float, d_max_m: float) -> np.ndarray:
    """Alignment weight phi(r) (1/s^0, multiplied by k1 gives 1/s): 0 for r > d_max."""
    r = np.asarray(r_m, dtype=float)
    val = ((1.0 + r * r) ** -beta - (1.0 + d_max_m * d_max_m) ** -beta) / alpha
    return np.where(r <= d_max_m, val, 0.0)


def flocking_terms(
    q_i: np.ndarray,
    p_i: np.ndarray,
    q_j: np.ndarray,
    p_j: np.ndarray,
    valid: np.ndarray | None,
    leader_q: np.ndarray | None,
    leader_p: np.ndarray | None,
    leader_u: np.ndarray | None,
    gamma: np.ndarray | None,
    prm: FlockingParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three terms (u_alpha, u_beta, u_gamma), each (N, 3), over padded neighbour arrays.

    q_i, p_i: (N, 3); q_j, p_j: (N, K, 3) neighbour states; valid: (N, K) bool (padding/self
    excluded), None = all valid. leader_*: (N, 3) each agent's leader estimate (NaN or None = no
    estimate); gamma: (N,) 0/1 indicator (None = 1 where an estimate exists).
    """
    q_i = np.atleast_2d(np.asarray(q_i, dtype=float))
    p_i = np.atleast_2d(np.asarray(p_i, dtype=float))
    n = q_i.shape[0]
    dq = np.asarray(q_j, dtype=float).reshape(n, -1, 3) - q_i[:, None, :]
    dp = np.asarray(p_j, dtype=float).reshape(n, -1, 3) - p_i[:, None, :]
    ok = np.all(np.isfinite(dq), axis=2) & np.all(np.isfinite(dp), axis=2)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool).reshape(ok.shape)
    r = np.linalg.norm(np.where(ok[..., None], dq, 0.0), axis=2)
    ok &= r > 1e-9  # coincident agents: direction undefined, skip the pair
    dq = np.where(ok[..., None], dq, 0.0)
    dp = np.where(ok[..., None], dp, 0.0)
    r_safe = np.where(ok, r, 1.0)

    w_align = np.where(ok, phi(r, prm.alpha, prm.beta, prm.d_max_m), 0.0)
    u_alpha = prm.k1 * np.einsum("nk,nkd->nd", w_align, dp)

    a_ij = ok & (r < prm.d_max_m)
    inner = np.einsum("nkd,nkd->nk", dp, dq)
    c1 = np.where(a_ij, prm.sigma1 / (2.0 * r_safe**2) * inner, 0.0)
    spring = a_ij if prm.potential == "paper" else a_ij & (r < prm.near_ratio * prm.R0_m)
    c2 = np.where(spring, prm.sigma2 / (2.0 * r_safe) * (r - prm.R0_m), 0.0)
    u_damp = prm.k2 * np.einsum("nk,nkd->nd", c1, dq)
    u_beta = u_damp + prm.k2 * np.einsum("nk,nkd->nd", c2, dq)
    if prm.coupling_dt_s > 0:
        # total velocity-coupling gain of agent i (1/s): alignment plus the sigma1 line-of-sight
        # damping; explicit updates at period dt are stable only for dt * G_i < 2.
        g_i = prm.k1 * w_align.sum(axis=1) + prm.k2 * prm.sigma1 / 2.0 * a_ij.sum(axis=1)
        s_i = np.minimum(1.0, prm.coupling_cap / (prm.coupling_dt_s * np.maximum(g_i, 1e-12)))
        u_alpha = u_alpha * s_i[:, None]
        u_beta = u_damp * s_i[:, None] + (u_beta - u_damp)
    if prm.interaction_tau_s > 0:
        g_i = prm.k1 * w_align.sum(axis=1) + prm.k2 * prm.sigma1 / 2.0 * a_ij.sum(axis=1)
        s_i = np.minimum(1.0, prm.coupling_cap / (prm.interaction_tau_s * np.maximum(g_i, 1e-12)))
        u_alpha = u_alpha * s_i[:, None]
        u_beta = u_beta * s_i[:, None]

    u_gamma = np.zeros((n, 3))
    if leader_q is not None and leader_p is not None:
        lq = np.broadcast_to(np.asarray(leader_q, dtype=float), (n, 3))
        lp = np.broadcast_to(np.asarray(leader_p, dtype=float), (n, 3))
        lu = np.zeros((n, 3)) if leader_u is None else np.broadcast_to(np.asarray(leader_u, float), (n, 3))
        have = np.all(np.isfinite(lq), 1) & np.all(np.isfinite(lp), 1) & np.all(np.isfinite(lu), 1)
        g = have.astype(float) if gamma is None else np.where(have, np.asarray(gamma, float).reshape(n), 0.0)
        term = np.where(have[:, None], lu - prm.k3 * (q_i - lq) - prm.k4 * (p_i - lp), 0.0)
        u_gamma = g[:, None] * term
    return u_alpha, u_beta, u_gamma


def limit_norm(u: np.ndarray, a_max: float) -> np.ndarray:
    """Scale rows of u (..., 3) whose norm exceeds a_max (a_max <= 0: no limit)."""
    if a_max <= 0:
        return u
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    return np.where(norm > a_max, u * (a_max / np.where(norm > 0, norm, 1.0)), u)


def flocking_accel(
    q_i: np.ndarray,
    p_i: np.ndarray,
    q_j: np.ndarray,
    p_j: np.ndarray,
    leader_q: np.ndarray | None,
    leader_p: np.ndarray | None,
    leader_u: np.ndarray | None,
    gamma: float | np.ndarray | None,
    prm: FlockingParams,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """u_i (m/s^2) for one agent ((3,) in, (3,) out, neighbours (K, 3)) or many ((N, 3), (N, K, 3))."""
    single = np.ndim(q_i) == 1
    n = 1 if single else np.shape(q_i)[0]
    k = np.size(q_j) // (3 * n) if np.size(q_j) else 0
    qj = np.asarray(q_j, dtype=float).reshape(n, k, 3)
    pj = np.asarray(p_j, dtype=float).reshape(n, k, 3)
    g = None if gamma is None else np.asarray(gamma, dtype=float).reshape(n)
    lq = None if leader_q is None else np.asarray(leader_q, dtype=float).reshape(-1, 3)
    lp = None if leader_p is None else np.asarray(leader_p, dtype=float).reshape(-1, 3)
    lu = None if leader_u is None else np.asarray(leader_u, dtype=float).reshape(-1, 3)
    ua, ub, ug = flocking_terms(q_i, p_i, qj, pj, valid, lq, lp, lu, g, prm)
    u = limit_norm(ua + ub + ug, prm.a_max_mps2)
    return u[0] if single else u


def flocking_accel_one(
    q_i: np.ndarray,
    p_i: np.ndarray,
    q_j: np.ndarray,
    p_j: np.ndarray,
    leader_q: np.ndarray,
    leader_p: np.ndarray,
    leader_u: np.ndarray,
    gamma: float,
    prm: FlockingParams,
    obstacle: np.ndarray | None = None,
) -> np.ndarray:
    """Fast single-agent u_i (3,): the same law as :func:`flocking_accel`, neighbours (K, 3) all finite.

    obstacle (K,) bool: neighbours that only repel (module docstring); None or all False: none.

    The per-tick path of the controller (one drone, up to ~49 neighbours); equality with
    :func:`flocking_accel` is tested. Non-finite neighbours must be removed by the caller.
    """
    dq = q_j - q_i
    dp = p_j - p_i
    r = np.sqrt(np.einsum("kd,kd->k", dq, dq))
    ok = r > 1e-9
    if not ok.all():
        dq, dp, r = dq[ok], dp[ok], r[ok]
        if obstacle is not None:
            obstacle = obstacle[ok]
    u = np.zeros(3)
    if r.size:
        inside = r <= prm.d_max_m
        w = np.where(inside, ((1.0 + r * r) ** -prm.beta - (1.0 + prm.d_max_m**2) ** -prm.beta) / prm.alpha, 0.0)
        a_ij = r < prm.d_max_m
        inner = np.einsum("kd,kd->k", dp, dq)
        c1 = np.where(a_ij, prm.sigma1 / (2.0 * r * r) * inner, 0.0)
        spring = a_ij if prm.potential == "paper" else a_ij & (r < prm.near_ratio * prm.R0_m)
        c2 = np.where(spring, prm.sigma2 / (2.0 * r) * (r - prm.R0_m), 0.0)
        if obstacle is not None and obstacle.any():  # landed / crashed: repel only, no consensus
            w, c1 = np.where(obstacle, 0.0, w), np.where(obstacle, 0.0, c1)
            c2, a_ij = np.where(obstacle, np.minimum(c2, 0.0), c2), a_ij & ~obstacle
        if prm.coupling_dt_s > 0:
            g_i = prm.k1 * w.sum() + prm.k2 * prm.sigma1 / 2.0 * a_ij.sum()
            s_i = min(1.0, prm.coupling_cap / (prm.coupling_dt_s * max(g_i, 1e-12)))
            w = w * s_i
            c1 = c1 * s_i
        if prm.interaction_tau_s > 0:
            g_i = prm.k1 * w.sum() + prm.k2 * prm.sigma1 / 2.0 * a_ij.sum()
            s_i = min(1.0, prm.coupling_cap / (prm.interaction_tau_s * max(g_i, 1e-12)))
            w, c1, c2 = w * s_i, c1 * s_i, c2 * s_i
        u = prm.k1 * (w @ dp) + prm.k2 * ((c1 + c2) @ dq)
    if gamma and np.isfinite(leader_q).all() and np.isfinite(leader_p).all() and np.isfinite(leader_u).all():
        u = u + gamma * (leader_u - prm.k3 * (q_i - leader_q) - prm.k4 * (p_i - leader_p))
    if prm.a_max_mps2 > 0:
        nrm = float(np.sqrt(u @ u))
        if nrm > prm.a_max_mps2:
            u = u * (prm.a_max_mps2 / nrm)
    return u


def flocking_accel_all(
    q: np.ndarray,
    p: np.ndarray,
    leader_q: np.ndarray | None,
    leader_p: np.ndarray | None,
    leader_u: np.ndarray | None,
    gamma: np.ndarray | None,
    prm: FlockingParams,
) -> np.ndarray:
    """All-to-all version for simulation (every agent sees every other): q, p (N, 3) -> u (N, 3)."""
    q = np.asarray(q, dtype=float)
    p = np.asarray(p, dtype=float)
    n = q.shape[0]
    qj = np.broadcast_to(q[None, :, :], (n, n, 3))
    pj = np.broadcast_to(p[None, :, :], (n, n, 3))
    valid = ~np.eye(n, dtype=bool)
    ua, ub, ug = flocking_terms(q, p, qj, pj, valid, leader_q, leader_p, leader_u, gamma, prm)
    return limit_norm(ua + ub + ug, prm.a_max_mps2)


def flocking_accel_batch(
    q_i: np.ndarray,
    p_i: np.ndarray,
    q_j: np.ndarray,
    p_j: np.ndarray,
    counts: np.ndarray,
    leader_q: np.ndarray,
    leader_p: np.ndarray,
    leader_u: np.ndarray,
    gamma: np.ndarray,
    prm: FlockingParams,
) -> np.ndarray:
    """Many agents' :func:`flocking_accel_one` at once: (B, 3) out, bit-identical row by row.

    Row b is ``flocking_accel_one(q_i[b], p_i[b], q_j[b, :counts[b]], p_j[b, :counts[b]],
    leader_q[b], leader_p[b], leader_u[b], gamma[b], prm)``: q_j, p_j (B, K, 3) hold each agent's
    neighbours left-aligned (all finite; padding ignored). Agents with the same neighbour count
    are computed together with the same numpy operations as the one-agent function (a reduction
    over k sums exactly the same K numbers in the same kernel), so the result does not depend on
    how agents are grouped; an agent with a coincident neighbour (r <= 1e-9) takes the scalar path.
    """
    q_i = np.asarray(q_i, dtype=float)
    p_i = np.asarray(p_i, dtype=float)
    nb = q_i.shape[0]
    counts = np.asarray(counts, dtype=np.int64).reshape(nb)
    u = np.zeros((nb, 3))
    scalar: list[int] = []
    if nb and counts.max() > 0:
        # The elementwise part (distances, weights, coefficients) for every (agent, slot) at once:
        # elementwise operations give each element the same value whatever the array around it, and
        # the 3-term einsum reductions sum each slot's d = 0, 1, 2 in the same kernel either way;
        # padding slots are computed (errors ignored) and never used. What sums over k (the coupling
        # gains' sum of w, the two matmuls) runs per neighbour count k on (m, k) slices of the agents
        # sorted by count: each agent's k numbers in the same kernel as the one-agent function.
        q_j = np.asarray(q_j, dtype=float)
        p_j = np.asarray(p_j, dtype=float)
        K = q_j.shape[1]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            DQ = q_j - q_i[:, None, :]
            DP = p_j - p_i[:, None, :]
            R = np.sqrt(np.einsum("bkd,bkd->bk", DQ, DQ))
            used = np.arange(K)[None, :] < counts[:, None]
            # an agent with a coincident (or NaN-distance) neighbour takes the scalar path
            bad = (used & ~(R > 1e-9)).any(axis=1)
            if bad.any():
                scalar.extend(np.flatnonzero(bad).tolist())
            order = np.argsort(counts, kind="stable")
            order = order[(counts[order] > 0) & ~bad[order]]
            if order.size:
                cs = counts[order]
                # cs is sorted: each count's first position from where it changes (== np.unique's return_index)
                first = np.flatnonzero(np.concatenate(([True], cs[1:] != cs[:-1])))
                ks = cs[first]
                bounds = list(zip(ks.tolist(), first.tolist(), [*first[1:].tolist(), order.size], strict=True))
                # agents sorted by count: a group is a contiguous slice
                DQ, DP, R = DQ[order], DP[order], R[order]
                W = np.where(R <= prm.d_max_m, ((1.0 + R * R) ** -prm.beta - (1.0 + prm.d_max_m**2) ** -prm.beta)
                             / prm.alpha, 0.0)
                A = R < prm.d_max_m
                INNER = np.einsum("bkd,bkd->bk", DP, DQ)
                C1 = np.where(A, prm.sigma1 / (2.0 * R * R) * INNER, 0.0)
                SPRING = A if prm.potential == "paper" else A & (R < prm.near_ratio * prm.R0_m)
                C2 = np.where(SPRING, prm.sigma2 / (2.0 * R) * (R - prm.R0_m), 0.0)
                n_a = None
                for variant, period in (("coupling", prm.coupling_dt_s), ("interaction", prm.interaction_tau_s)):
                    if not period > 0:
                        continue
                    if n_a is None:  # integer counts: exact in any order
                        n_a = (A & used[order]).sum(axis=1)
                    wsum = np.empty(order.size)
                    for k, s0, s1 in bounds:
                        wsum[s0:s1] = W[s0:s1, :k].sum(axis=1)
                    g_i = prm.k1 * wsum + prm.k2 * prm.sigma1 / 2.0 * n_a
                    s_i = np.minimum(1.0, prm.coupling_cap / (period * np.maximum(g_i, 1e-12)))[:, None]
                    W = W * s_i
                    C1 = C1 * s_i
                    if variant == "interaction":  # it scales the spring term too
                        C2 = C2 * s_i
                C = C1 + C2
                M1 = np.empty((order.size, 3))
                M2 = np.empty((order.size, 3))
                for k, s0, s1 in bounds:
                    m = s1 - s0
                    M1[s0:s1] = np.matmul(W[s0:s1, :k].reshape(m, 1, k), DP[s0:s1, :k])[:, 0]
                    M2[s0:s1] = np.matmul(C[s0:s1, :k].reshape(m, 1, k), DQ[s0:s1, :k])[:, 0]
                u[order] = prm.k1 * M1 + prm.k2 * M2
    lq = np.asarray(leader_q, dtype=float)
    lp = np.asarray(leader_p, dtype=float)
    lu = np.asarray(leader_u, dtype=float)
    g = np.asarray(gamma, dtype=float).reshape(nb)
    lead = (g != 0) & np.isfinite(lq).all(axis=1) & np.isfinite(lp).all(axis=1) & np.isfinite(lu).all(axis=1)
    if lead.all():  # every agent (the usual tick): no row selection, the same elementwise operations
        u = u + g[:, None] * (lu - prm.k3 * (q_i - lq) - prm.k4 * (p_i - lp))
    elif lead.any():
        li = np.flatnonzero(lead)
        u[li] = u[li] + g[li, None] * (lu[li] - prm.k3 * (q_i[li] - lq[li]) - prm.k4 * (p_i[li] - lp[li]))
    if prm.a_max_mps2 > 0:
        nrm = np.sqrt(np.matmul(u[:, None, :], u[:, :, None])[:, 0, 0])
        over = nrm > prm.a_max_mps2
        if over.any():
            u[over] = u[over] * (prm.a_max_mps2 / nrm[over])[:, None]
    for b in scalar:
        k = int(counts[b])
        u[b] = flocking_accel_one(q_i[b], p_i[b], q_j[b, :k], p_j[b, :k], lq[b], lp[b], lu[b], float(g[b]), prm)
    return u
