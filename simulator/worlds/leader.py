"""Virtual-leader world for the KCF flocking paper (paper 000).

Leader state x = [q, p, u] in R^9 (NED position m, velocity m/s, acceleration m/s^2) with the
paper's model x' = A x + B w, A = [[0,I,0],[0,0,I],[0,0,0]], B = [0;0;I], w ~ N(0, Q) (Q is the
continuous jerk power spectral density, m^2/s^5 per axis).

Nominal path (option ``path``): ``"paper_helix"`` (default) is the paper's helix, quoted in the
paper's z-up coordinates and converted to NED as (north, east, down) = (y, x, -z_up):

    x_up = 60 sin(pi/120 (tau - 90)) + 135,  y_up = 60 cos(pi/120 (tau - 90)) + 128,
    z_up = 0.5 tau + 128,                    tau = t - t0_s + path_tau0_s

then shifted by ``offset_ned_m``. ``t0_s`` is the sim time at which the paper's clock reads
``path_tau0_s`` (default 0 and 0: paper time = sim time). The formula is used for every t (also
t < t0, where tau < path_tau0_s), so the nominal state is always a consistent [q, p, u]
trajectory. ``"hover"`` is a fixed point at ``offset_ned_m`` (tests).

True leader (option ``noise_mode``): the paper's unbounded random walk (integrated white jerk with
Q = I for 120 s gives accelerations of ~11 m/s^2 rms) is not a leader a swarm can follow, so the
default ``"tracked"`` is x_true = x_nominal + d with the deviation d obeying
d' = (A - B K) d + B w, K = [w0^3, 3 w0^2, 3 w0] (triple pole at -dev_bw_radps): the same A, B,
Q noise injection as the paper's model, held near the nominal path by a stable loop, discretised
exactly (expm + Van Loan). ``"open"`` is the literal random walk d' = A d + B w, ``"none"``
the noiseless nominal.

Sensor: drones within ``R_max_m`` of the true leader get z_i = H x + v_i with H = I9 and
R_i = blockdiag(r_q I3, r_p I3, r_u I3) (the paper's R_i = 0.5 I3 read as one 3-D covariance
per block; defaults 0.5 each), keyed "leader" in ``sensors()``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from scipy.linalg import expm

from simulator.worlds.base import Spawn, World
from swarm_wire.schema import Field, ScenarioError, validate_section

I3 = np.eye(3)
Z3 = np.zeros((3, 3))
A_LEADER = np.block([[Z3, I3, Z3], [Z3, Z3, I3], [Z3, Z3, Z3]])
B_LEADER = np.vstack([Z3, Z3, I3])

PATHS = ("paper_helix", "hover")
NOISE_BLOCK = 512  # deviation draws (rows of 9) fetched from the generator at once
NOISE_MODES = ("tracked", "open", "none")

F = Field
CONFIG_SCHEMA: dict[str, Field] = {
    "kind": F("str", "leader", choices=("leader",)),
    "path": F("str", "paper_helix", choices=PATHS),
    "t0_s": F("float", 0.0, 0.0),
    "path_tau0_s": F("float", 0.0),
    "offset_ned_m": F("vec3", [0.0, 0.0, 0.0]),
    "noise_mode": F("str", "tracked", choices=NOISE_MODES),
    "q_psd": F("float", 1.0, 0.0, 1e4),
    "dev_bw_radps": F("float", 1.0, 1e-3, 100.0),
    "R_max_m": F("float", 60.0, 0.0),
    "r_q": F("float", 0.5, 0.0, 1e6),
    "r_p": F("float", 0.5, 0.0, 1e6),
    "r_u": F("float", 0.5, 0.0, 1e6),
    "spawn_half_extent_m": F("vec3", [40.0, 40.0, 40.0], 0.0, 1e4),
    "spawn_offset_ned_m": F("vec3", [0.0, 0.0, 0.0]),
    "spawn_speed_mps": F("float", 1.0, 0.0, 100.0),
    "spawn_min_sep_m": F("float", 2.0, 0.0, 100.0),
    "spawn_min_alt_m": F("float", 5.0, 0.0),
}


class LeaderConfigError(ScenarioError):
    """Bad leader-world configuration; the message names the key."""


def validate_leader_config(config: Mapping[str, Any], where: str = "world") -> dict[str, Any]:
    """Check keys, types and ranges (CONFIG_SCHEMA); return a full config with defaults filled in."""
    return validate_section(config, CONFIG_SCHEMA, where, LeaderConfigError)


def paper_helix_ned(tau_s: float | np.ndarray) -> np.ndarray:
    """Paper 000's helix at paper time tau (s) as NED [q, p, u] (..., 9), no offset."""
    tau = np.asarray(tau_s, dtype=float)
    w = math.pi / 120.0
    s, c = np.sin(w * (tau - 90.0)), np.cos(w * (tau - 90.0))
    one = np.ones_like(tau)
    # z-up paper components
    x_up, vx_up, ax_up = 60 * s + 135, 60 * w * c, -60 * w * w * s
    y_up, vy_up, ay_up = 60 * c + 128, -60 * w * s, -60 * w * w * c
    z_up, vz_up, az_up = 0.5 * tau + 128, 0.5 * one, 0.0 * one
    # NED = (y_up, x_up, -z_up)
    return np.stack([y_up, x_up, -z_up, vy_up, vx_up, -vz_up, ay_up, ax_up, -az_up], axis=-1)


def _paper_helix_scalar(tau_s: float, off_n: float, off_e: float, off_d: float) -> np.ndarray:
    """``paper_helix_ned(tau)`` + [offset, 0...] for one scalar tau, bit-identical and ~5x cheaper.

    The same float operations in the same order as paper_helix_ned on a 0-d array (numpy's sin and
    cos on the same 0-d argument, then IEEE double arithmetic on Python floats, which is what
    numpy's scalar operations compute; -0.0 kept), without the ~20 temporary arrays and np.stack.
    """
    tau = np.asarray(tau_s, dtype=float)
    w = math.pi / 120.0
    arg = w * (tau - 90.0)
    s, c = float(np.sin(arg)), float(np.cos(arg))
    t = float(tau)
    x_up, vx_up, ax_up = 60 * s + 135, 60 * w * c, -60 * w * w * s
    y_up, vy_up, ay_up = 60 * c + 128, -60 * w * s, -60 * w * w * c
    z_up = 0.5 * t + 128
    return np.array([y_up + off_n, x_up + off_e, -z_up + off_d, vy_up, vx_up, -0.5, ay_up, ax_up, -0.0])


def discretise(a: np.ndarray, b: np.ndarray, q: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of x' = a x + b w, E[w w^T] = q delta: (F, Qd) by Van Loan."""
    n = a.shape[0]
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -a
    m[:n, n:] = b @ q @ b.T
    m[n:, n:] = a.T
    g = expm(m * dt_s)
    f = g[n:, n:].T
    qd = f @ g[:n, n:]
    return f, 0.5 * (qd + qd.T)


class LeaderWorld(World):
    """Open sky with a virtual leader and a range-gated noisy leader sensor (kind "leader")."""

    kind: ClassVar[str] = "leader"

    def __init__(self, config: Mapping[str, Any], n: int, seed: int) -> None:
        cfg = validate_leader_config(config)
        super().__init__(cfg, n, seed)
        self.cfg = cfg
        self.rng = np.random.default_rng([seed, 0x1EAD])
        self.offset = np.array(cfg["offset_ned_m"])
        self.R_max_m = cfg["R_max_m"]
        self.R_diag = np.repeat([cfg["r_q"], cfg["r_p"], cfg["r_u"]], 3)
        w0 = cfg["dev_bw_radps"]
        self.K = np.hstack([w0**3 * I3, 3 * w0**2 * I3, 3 * w0 * I3])
        self.Q = cfg["q_psd"] * I3
        self.dev = np.zeros(9)  # deviation from the nominal path
        self.t_s = 0.0
        self._disc: dict[float, tuple[np.ndarray, np.ndarray]] = {}  # dt -> (F, sqrt(Qd))
        self._last_disc: tuple[float, tuple[np.ndarray, np.ndarray]] | None = None  # the last step's dt, entry
        self._helix = cfg["path"] == "paper_helix"
        self._tau_shift = (cfg["t0_s"], cfg["path_tau0_s"])
        self._off = [float(v) for v in self.offset]
        self._noisy = cfg["noise_mode"] != "none"
        # standard normal draws of the deviation, fetched NOISE_BLOCK rows at a time: row k is what the
        # k-th rng.standard_normal(9) call would return (Generator fills arrays draw by draw), so the
        # stream, hence the run, is unchanged
        self._noise = np.zeros((0, 9))
        self._noise_i = 0
        self.state = self.nominal(0.0)

    def nominal(self, t_s: float) -> np.ndarray:
        """Nominal leader state [q, p, u] (9,) NED at sim time t_s."""
        if self._helix and isinstance(t_s, float):  # the per-step path: scalar, same numbers
            t0, tau0 = self._tau_shift
            return _paper_helix_scalar(t_s - t0 + tau0, *self._off)
        if self.cfg["path"] == "hover":
            x = np.zeros(9)
        else:
            tau = t_s - self.cfg["t0_s"] + self.cfg["path_tau0_s"]
            x = paper_helix_ned(tau)
        x[:3] = x[:3] + self.offset
        return x

    def _transition(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        key = round(dt_s, 12)
        if key not in self._disc:
            a = A_LEADER - B_LEADER @ self.K if self.cfg["noise_mode"] == "tracked" else A_LEADER
            f, qd = discretise(a, B_LEADER, self.Q, dt_s)
            evals, evecs = np.linalg.eigh(qd)  # Qd is PSD, possibly numerically singular
            self._disc[key] = (f, evecs * np.sqrt(np.clip(evals, 0.0, None)))
            if len(self._disc) > 64:  # irregular steps: keep the cache small
                self._disc.pop(next(iter(self._disc)))
        return self._disc[key]

    def spawn(self, rng: np.random.Generator) -> Spawn:
        """n drones uniform in a box around the leader's start, min separation, random velocity."""
        centre = self.nominal(0.0)[:3] + np.array(self.cfg["spawn_offset_ned_m"])
        half = np.array(self.cfg["spawn_half_extent_m"])
        sep = self.cfg["spawn_min_sep_m"]
        pos = np.zeros((self.n, 3))
        for i in range(self.n):
            for _ in range(1000):
                cand = centre + rng.uniform(-half, half)
                cand[2] = min(cand[2], -self.cfg["spawn_min_alt_m"])  # stay above ground (z_ned = 0)
                if i == 0 or np.min(np.linalg.norm(pos[:i] - cand, axis=1)) >= sep:
                    break
            else:
                raise LeaderConfigError("world.spawn_min_sep_m: cannot place drones that far apart")
            pos[i] = cand
        vmax = self.cfg["spawn_speed_mps"]
        vel = rng.uniform(-vmax, vmax, size=(self.n, 3))
        return Spawn(pos, np.zeros(self.n), vel)

    def step(self, t_s: float, dt_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray) -> None:
        """Advance the leader to t_s (dt_s since the last step)."""
        if dt_s > 0 and self._noisy:
            last = self._last_disc
            if last is not None and last[0] == dt_s:  # the same dt: the same cache entry
                f, sq = last[1]
            else:
                f, sq = self._transition(dt_s)
                self._last_disc = (dt_s, (f, sq))
            if self._noise_i >= self._noise.shape[0]:
                self._noise = self.rng.standard_normal((NOISE_BLOCK, 9))
                self._noise_i = 0
            z = self._noise[self._noise_i]
            self._noise_i += 1
            self.dev = f @ self.dev + sq @ z
        self.t_s = t_s
        self.state = self.nominal(t_s) + self.dev

    def in_range(self, pos_ned_m: np.ndarray) -> np.ndarray:
        """(n,) bool: drones within R_max_m of the true leader."""
        return np.linalg.norm(np.asarray(pos_ned_m) - self.state[:3], axis=1) <= self.R_max_m

    def sensors(
        self, t_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, rng: np.random.Generator
    ) -> dict[str, dict[int, np.ndarray]]:
        """{"leader": {i: z_i (9,)}} for drones within R_max_m; z_i = x + v_i, v_i ~ N(0, R_i)."""
        idx = np.flatnonzero(self.in_range(pos_ned_m))
        if idx.size == 0:
            return {}
        noise = rng.standard_normal((idx.size, 9)) * np.sqrt(self.R_diag)
        z = self.state[None, :] + noise
        return {"leader": {int(i): z[k] for k, i in enumerate(idx)}}

    def truth(self) -> dict[str, np.ndarray]:
        return {"leader_state": self.state.copy(), "leader_nominal": self.nominal(self.t_s)}

    def metrics(self) -> dict[str, Any]:
        return {"leader_dev_pos_m": float(np.linalg.norm(self.dev[:3]))}
