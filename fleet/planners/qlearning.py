"""Tabular Q-learning leader planner on a 3-D grid (paper 002), vectorised with numpy.

State: a grid cell (i, j, k) = (north, east, altitude level), see `simulator.worlds.obstacles.GridSpec`.
Actions: the 26 neighbour moves {-1, 0, 1}^3 minus zero (`ACTIONS`). Reward of a move s -> s':
    r = -(move_weight * |a| + proximity_weight * max(0, 1 - d(s') / proximity_m))   (|a| = 1, sqrt2, sqrt3)
    + goal_reward if s' is the goal (terminal);
a move into a blocked cell or out of the grid leaves the walker in place with r = -collision_penalty.
d(s') is the Euclidean distance (m) from the cell centre to the nearest blocked cell centre.

Update (the paper's Bellman rule): Q(s,a) += alpha [r + zeta max_a' Q(s',a') - Q(s,a)], with
alpha = 0.1, zeta = 0.8, epsilon-greedy exploration epsilon = 0.1 by default (paper table 2).

Walkers: `n_walkers` independent episode walkers advance in lock-step and update one shared table
(a numba kernel `_iterate` per lock-step iteration; the walkers' updates are applied in order, so two
walkers on the same (s,a) in one step both update; the earlier numpy fancy-indexing version kept one).
A fraction `start_fraction` of episodes start at the start cell, the rest at random free cells
(exploring starts). This is still sample-based Q-learning, not a model sweep. Training stops when the
greedy path from the start reaches the goal and is unchanged for `converge_k` consecutive evaluations
(every `eval_every` lock-step iterations), or at `max_iterations`. Everything is seeded: the same
map, parameters and seed give the same table and path on any machine (no wall-clock dependence).
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Generator, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from scipy.ndimage import distance_transform_edt, label

from simulator.physics._numba import jit

ACTIONS: np.ndarray = np.array(
    [d for d in itertools.product((-1, 0, 1), repeat=3) if d != (0, 0, 0)], dtype=np.int64
)  # (26, 3)
ACTION_LENGTHS: np.ndarray = np.linalg.norm(ACTIONS, axis=1)  # 1, sqrt2, sqrt3 (cells)


@dataclass(frozen=True)
class QLearningConfig:
    """Planner parameters (scenario section [formation.planner]); units in the names."""

    alpha: float = 0.1  # learning rate (paper)
    gamma: float = 0.8  # discount factor zeta (paper)
    epsilon: float = 0.1  # exploration rate (paper)
    goal_reward: float = 1.0e6  # must dominate zeta^L for path length L (see docs/formation.md)
    move_weight: float = 1.0  # cost per cell of move length
    proximity_weight: float = 2.0  # cost at zero distance from a blocked cell
    proximity_m: float = 6.0  # proximity penalty range from blocked cell centres (m)
    collision_penalty: float = 100.0  # reward -penalty for a move into a blocked cell / outside
    n_walkers: int = 1024  # parallel episode walkers
    start_fraction: float = 0.25  # share of episodes that start at the start cell
    max_episode_steps: int = 0  # 0: 4 * max(grid shape)
    eval_every: int = 100  # lock-step iterations between greedy-path evaluations
    converge_k: int = 8  # unchanged greedy path for K evaluations = converged
    min_iterations: int = 200
    max_iterations: int = 20000
    seed: int = 0
    init: str = "heuristic"  # "heuristic": optimistic Q0 from the Chebyshev step bound; "zero"

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> QLearningConfig:
        data = dict(data or {})
        known = {f.name: f for f in fields(cls)}
        bad = sorted(set(data) - set(known))
        if bad:
            raise ValueError(f"planner: unknown key(s) {bad}; known: {sorted(known)}")
        kw: dict[str, Any] = {}
        for k, v in data.items():
            t = known[k].type
            if t in ("str", str):
                if v not in ("heuristic", "zero"):
                    raise ValueError(f"planner: 'init' must be 'heuristic' or 'zero', got {v!r}")
                kw[k] = v
            else:
                kw[k] = int(v) if t in ("int", int) else float(v)
        return cls(**kw)


@dataclass
class TrainResult:
    converged: bool
    episodes: int  # finished episodes (goal reached or step limit)
    iterations: int  # lock-step iterations
    updates: int  # Q-table updates (iterations * n_walkers)
    wall_s: float
    path: np.ndarray | None  # (L, 3) int cells from start to goal, or None
    path_cost: float = float("nan")  # sum of move + proximity costs along the path
    history: list[int] = field(default_factory=list)  # greedy path length per evaluation (-1: no path)


def action_set() -> np.ndarray:
    """The 26 actions (26, 3) int: every 3-D neighbour move."""
    return ACTIONS.copy()


@jit
def _iterate(q: np.ndarray, nxt: np.ndarray, rew: np.ndarray, term: np.ndarray, s: np.ndarray, steps: np.ndarray,
             free_flat: np.ndarray, start_flat: int, start_fraction: float, epsilon: float, alpha: float,
             gamma: float, max_steps: int, seed: int) -> int:  # fmt: skip
    """One lock-step iteration of all walkers (sequential in-place Q updates); returns finished episodes.

    Reseeds numba's generator with `seed` on every call, so results depend only on the arguments."""
    np.random.seed(seed)
    n_a = q.shape[1]
    episodes = 0
    for b in range(s.shape[0]):
        st = s[b]
        if np.random.random() < epsilon:
            a = np.random.randint(0, n_a)
        else:
            a = 0
            best = q[st, 0]
            for k in range(1, n_a):
                if q[st, k] > best:
                    best = q[st, k]
                    a = k
        s2 = nxt[st, a]
        if term[s2]:
            v2 = 0.0
        else:
            v2 = q[s2, 0]
            for k in range(1, n_a):
                if q[s2, k] > v2:
                    v2 = q[s2, k]
        q[st, a] += alpha * (rew[st, a] + gamma * v2 - q[st, a])
        steps[b] += 1
        if term[s2] or steps[b] >= max_steps:
            episodes += 1
            steps[b] = 0
            if np.random.random() < start_fraction:
                s[b] = start_flat
            else:
                s[b] = free_flat[np.random.randint(0, free_flat.shape[0])]
        else:
            s[b] = s2
    return episodes


class QLearningPlanner:
    """Q-learning on a bool occupancy grid `blocked (X, Y, Z)`; start/goal are cell indices."""

    def __init__(
        self,
        blocked: np.ndarray,
        start: tuple[int, int, int] | np.ndarray,
        goal: tuple[int, int, int] | np.ndarray,
        config: QLearningConfig | None = None,
        cell_m: float = 1.0,
    ) -> None:
        self.cfg = config or QLearningConfig()
        self.blocked = np.asarray(blocked, dtype=bool).copy()
        self.shape = tuple(int(s) for s in self.blocked.shape)
        self.cell_m = float(cell_m)
        self.start = np.asarray(start, dtype=int)
        self.goal = np.asarray(goal, dtype=int)
        for nm, c in (("start", self.start), ("goal", self.goal)):
            if c.shape != (3,) or np.any(c < 0) or np.any(c >= self.shape):
                raise ValueError(f"{nm} cell {c.tolist()} outside grid {self.shape}")
        self.rng = np.random.default_rng(self.cfg.seed)
        self.total_episodes = 0
        self._build()
        self.q_flat = self.initial_q() if self.cfg.init == "heuristic" else np.zeros((self.blocked.size, 26))

    # ---- tables -------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """The Q-table viewed as (X, Y, Z, 26)."""
        return self.q_flat.reshape(*self.shape, 26)

    def flat(self, cell: np.ndarray) -> int:
        return int(np.ravel_multi_index(tuple(np.asarray(cell, dtype=int)), self.shape))

    def _build(self) -> None:
        """Transition (S, 26) and reward (S, 26) tables from the current occupancy."""
        if self.blocked[tuple(self.start)] or self.blocked[tuple(self.goal)]:
            raise ValueError("start or goal cell is blocked")
        cfg = self.cfg
        X, Y, Z = self.shape
        idx = np.stack(np.unravel_index(np.arange(self.blocked.size), self.shape), axis=1)  # (S, 3)
        nxt = idx[:, None, :] + ACTIONS[None]  # (S, 26, 3)
        inb = np.all((nxt >= 0) & (nxt < np.array(self.shape)), axis=-1)
        nxt_c = np.clip(nxt, 0, np.array(self.shape) - 1)
        nflat = np.ravel_multi_index((nxt_c[..., 0], nxt_c[..., 1], nxt_c[..., 2]), self.shape)
        ok = inb & ~self.blocked.reshape(-1)[nflat]
        s_self = np.arange(self.blocked.size)[:, None]
        self.next = np.where(ok, nflat, s_self).astype(np.int64)
        if self.blocked.any():
            dist_m = distance_transform_edt(~self.blocked) * self.cell_m
        else:
            dist_m = np.full(self.shape, np.inf)
        self.proximity_cost = cfg.proximity_weight * np.clip(1.0 - dist_m / cfg.proximity_m, 0.0, 1.0)
        cost = cfg.move_weight * ACTION_LENGTHS[None, :] + self.proximity_cost.reshape(-1)[self.next]
        self.cost = np.where(ok, cost, np.inf)  # (S, 26) move cost; inf = not allowed
        g = self.flat(self.goal)
        self.reward = np.where(ok, -cost, -cfg.collision_penalty)
        self.reward[self.next == g] += cfg.goal_reward
        self.goal_flat = g
        self.terminal = np.zeros(self.blocked.size, dtype=bool)
        self.terminal[g] = True
        self.free_flat = np.flatnonzero(~self.blocked.reshape(-1) & ~self.terminal)

    def initial_q(self) -> np.ndarray:
        """Optimistic initial table (S, 26): Q0(s,a) = r(s,a) + gamma V0(s'), with V0 an upper bound
        of the true value: the goal is at least h = Chebyshev(s, goal) moves away and each move costs
        at least move_weight, so V0 = -move_weight (1 - g^h) / (1 - g) + g^(h-1) R (V0(goal) = 0).
        Optimistic initial values only speed exploration; the fixed point is the same Q*."""
        cfg = self.cfg
        idx = np.stack(np.unravel_index(np.arange(self.blocked.size), self.shape), axis=1)
        h = np.abs(idx - self.goal[None]).max(axis=1).astype(float)
        g = cfg.gamma
        geo = h if g >= 1.0 else (1.0 - g**h) / (1.0 - g)  # sum_{t<h} g^t
        v0 = -cfg.move_weight * geo + g ** np.maximum(h - 1.0, 0.0) * cfg.goal_reward
        v0[self.goal_flat] = 0.0
        return self.reward + g * v0[self.next]

    # ---- learning -----------------------------------------------------------------------
    def _respawn(self, k: int, start_flat: int) -> np.ndarray:
        at_start = self.rng.random(k) < self.cfg.start_fraction
        rnd = self.free_flat[self.rng.integers(len(self.free_flat), size=k)]
        return np.where(at_start, start_flat, rnd)

    def train(self, start: np.ndarray | None = None) -> TrainResult:
        """Run Q-learning until the greedy path from start converges; returns counts and wall time."""
        gen = self.train_steps(start)
        while True:
            try:
                next(gen)
            except StopIteration as stop:
                return stop.value

    def train_steps(self, start: np.ndarray | None = None) -> Generator[None, None, TrainResult]:
        """`train` as a generator: yields after every lock-step iteration, returns the TrainResult.

        Lets a caller spread training over many control ticks (a fixed iteration budget per tick:
        deterministic, no threads). wall_s counts only the time spent inside the iterations.
        """
        if start is not None:
            self.start = np.asarray(start, dtype=int)
        cfg = self.cfg
        wall = 0.0
        t0 = time.perf_counter()
        B = cfg.n_walkers
        max_steps = cfg.max_episode_steps or 4 * max(self.shape)
        q, nxt, rew, term = self.q_flat, self.next, self.reward, self.terminal
        start_flat = self.flat(self.start)
        s = self._respawn(B, start_flat)
        steps = np.zeros(B, dtype=np.int64)
        episodes = 0
        last: np.ndarray | None = None
        same = 0
        history: list[int] = []
        converged = False
        it = 0
        path = None
        base_seed = int(self.rng.integers(2**31 - 1))
        for it in range(1, cfg.max_iterations + 1):
            episodes += _iterate(q, nxt, rew, term, s, steps, self.free_flat, start_flat, cfg.start_fraction,
                                 cfg.epsilon, cfg.alpha, cfg.gamma, max_steps, (base_seed + 7919 * it) % (2**31 - 1))
            if it % cfg.eval_every == 0:
                path = self.greedy_path()
                history.append(-1 if path is None else len(path))
                if path is not None and last is not None and path.shape == last.shape and np.all(path == last):
                    same += 1
                else:
                    same = 0
                last = path
                if path is not None and same >= cfg.converge_k and it >= cfg.min_iterations:
                    converged = True
                    break
            wall += time.perf_counter() - t0
            yield None
            t0 = time.perf_counter()
        self.total_episodes += episodes
        path = self.greedy_path()
        wall += time.perf_counter() - t0
        return TrainResult(
            converged=converged, episodes=episodes, iterations=it, updates=it * B,
            wall_s=wall, path=path,
            path_cost=self.path_cost(path) if path is not None else float("nan"), history=history,
        )  # fmt: skip

    def greedy_path(self, start: np.ndarray | None = None) -> np.ndarray | None:
        """Follow argmax Q from start; (L, 3) int cells incl. start and goal, None on a loop/dead end."""
        s = self.flat(self.start if start is None else start)
        out = [s]
        seen = {s}
        for _ in range(self.blocked.size):
            if s == self.goal_flat:
                return np.stack(np.unravel_index(np.array(out), self.shape), axis=1)
            a = int(self.q_flat[s].argmax())
            s2 = int(self.next[s, a])
            if s2 in seen:
                return None
            seen.add(s2)
            out.append(s2)
            s = s2
        return None

    def path_cost(self, path: np.ndarray) -> float:
        """Sum of move + proximity costs along a cell path (the quantity Dijkstra minimises)."""
        f = np.ravel_multi_index(tuple(np.asarray(path).T), self.shape)
        d = np.asarray(path)[1:] - np.asarray(path)[:-1]
        a = np.array([int(np.flatnonzero(np.all(ACTIONS == x, axis=1))[0]) for x in d], dtype=int)
        return float(self.cost[f[:-1], a].sum())

    # ---- replanning ---------------------------------------------------------------------
    def replan(self, known_obstacle_cells: np.ndarray, start: np.ndarray | None = None) -> TrainResult:
        """Add newly known blocked cells ((k, 3) int indices or a bool (X, Y, Z) mask) and retrain,
        warm-starting from the current Q-table. `start` (cell) defaults to the current start."""
        gen = self.replan_steps(known_obstacle_cells, start)
        while True:
            try:
                next(gen)
            except StopIteration as stop:
                return stop.value

    def replan_steps(self, known_obstacle_cells: np.ndarray,
                     start: np.ndarray | None = None) -> Generator[None, None, TrainResult]:  # fmt: skip
        """`replan` as a generator (see `train_steps`); the tables are updated before the first yield."""
        cells = np.asarray(known_obstacle_cells)
        if cells.dtype == bool and cells.shape == self.shape:
            new = cells & ~self.blocked
        else:
            cells = cells.reshape(-1, 3).astype(int)
            cells = cells[np.all((cells >= 0) & (cells < np.array(self.shape)), axis=1)]
            new = np.zeros(self.shape, dtype=bool)
            new[tuple(cells.T)] = True
            new &= ~self.blocked
        if start is not None:
            self.start = np.asarray(start, dtype=int)
        new[tuple(self.start)] = False
        new[tuple(self.goal)] = False
        self.blocked |= new
        self.blocked[tuple(self.start)] = False  # the leader is there: it must be able to leave
        # if the start is cut off from the goal, restart from the nearest free cell joined to the goal
        lab, _ = label(~self.blocked, structure=np.ones((3, 3, 3), dtype=bool))
        if lab[tuple(self.start)] != lab[tuple(self.goal)]:
            cand = np.argwhere(lab == lab[tuple(self.goal)])
            self.start = cand[np.argmin(np.linalg.norm(cand - self.start, axis=1))]
        self._build()
        self.q_flat[new.reshape(-1)] = 0.0
        return (yield from self.train_steps())


def reference_shortest_path(planner: QLearningPlanner) -> tuple[float, np.ndarray | None]:
    """Dijkstra on the planner's own move-cost table (test oracle): (cost, (L, 3) cells) or (inf, None)."""
    S = planner.blocked.size
    src, dst = planner.flat(planner.start), planner.goal_flat
    dist = np.full(S, np.inf)
    prev = np.full(S, -1, dtype=np.int64)
    dist[src] = 0.0
    heap = [(0.0, src)]
    while heap:
        d, s = heapq.heappop(heap)
        if d > dist[s]:
            continue
        if s == dst:
            break
        for a in range(26):
            c = planner.cost[s, a]
            if not np.isfinite(c):
                continue
            s2 = int(planner.next[s, a])
            if d + c < dist[s2]:
                dist[s2] = d + c
                prev[s2] = s
                heapq.heappush(heap, (d + c, s2))
    if not np.isfinite(dist[dst]):
        return float("inf"), None
    chain = [dst]
    while chain[-1] != src:
        chain.append(int(prev[chain[-1]]))
    return float(dist[dst]), np.stack(np.unravel_index(np.array(chain[::-1]), planner.shape), axis=1)
