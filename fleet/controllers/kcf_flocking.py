"""Controller "kcf": paper 000's KCF leader estimate + flocking law + accel -> attitude/thrust.

Per tick: (1) the drone's KCF predicts to obs.t_s, fuses the neighbours' published estimates
(Neighbour.block = their x_hat, propagated by their age) and its own leader measurement
obs.sensors["leader"] when present and new (the runtime offers one sensor sample for up to
0.25 s, i.e. on ~25 ticks at 100 Hz; fusing it every tick would shrink R by that factor, so a
sample equal to the last fused one is skipped); (2) the flocking law uses the drone's own position and
velocity, the neighbours' (extrapolated by age: q_j + p_j age), and the KCF estimate; (3)
accel_to_attitude turns u_i into thrust_01 and a quaternion (desired yaw ``yaw_rad``).

gamma_i (the paper's indicator ||q_i - q_gamma|| <= R_max uses the true leader, which a drone
never has). ``gamma_mode``:
  "estimate" (default): 1 iff the KCF is initialised and ||q_i - q_hat_i|| <= R_max_m;
  "sensed":  1 iff the leader was measured within the last ``sensed_hold_s``;
  "always":  1 whenever the KCF is initialised.
block(): x_hat (9,) [q, p, u] NED, NaN while uninitialised (neighbours ignore NaN).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping, Sequence
from operator import attrgetter
from typing import Any, ClassVar, cast

import numpy as np

from fleet.control.accel_to_attitude import attitude_fast, attitude_fast_batch
from fleet.control.separation import SeparationParams, separation_accel, separation_fields
from fleet.controllers.base import (
    Controller,
    Neighbour,
    Observation,
    Setpoint,
    TrajectorySetpoint,
    VehicleInfo,
    register,
    vec_row,
)
from fleet.controllers.flocking import FlockingParams, flocking_accel_batch, flocking_accel_one
from fleet.estimators.kcf import (
    KalmanConsensusFilter,
    pack_index,
    pack_rows_many,
    scatter_rows,
    step_arrays_batch,
)
from fleet.scenario import controller_params, register_controller_schema
from swarm_wire.schema import Field

KCF_SCHEMA: dict[str, Field] = {
    "k1": Field("float", 7.5, 0.0, 1e3, doc="alignment gain"),
    "k2": Field("float", 5.0, 0.0, 1e3, doc="potential gain"),
    "k3": Field("float", 0.75, 0.0, 1e3, doc="leader position gain (1/s^2)"),
    "k4": Field("float", 0.75, 0.0, 1e3, doc="leader velocity gain (1/s)"),
    "sigma1": Field("float", 1.5, 0.0, 1e3),
    "sigma2": Field("float", 0.8, 0.0, 1e3),
    "R0_m": Field("float", 15.0, 1e-3, 1e4, doc="desired spacing"),
    "d_max_m": Field("float", 60.0, 1e-3, 1e4, doc="interaction range"),
    "alpha": Field("float", 0.5, 1e-6, 1e6, doc="phi scale (not in the paper)"),
    "beta": Field("float", 1.0, 1e-6, 100.0, doc="phi exponent (not in the paper)"),
    "potential": Field("str", "paper", choices=("paper", "near")),
    "near_ratio": Field("float", 1.2, 1e-3, 100.0, doc="'near' spring range / R0"),
    "a_max_mps2": Field("float", 10.0, 0.0, 100.0, doc="norm limit of u_i (0 = none)"),
    "coupling_dt_s": Field("float", 0.0, 0.0, 1.0, doc="variant: velocity-coupling cap period (0 = off)"),
    "coupling_cap": Field("float", 0.5, 1e-3, 1.99),
    "interaction_tau_s": Field("float", 0.0, 0.0, 5.0, doc="inner-loop lag for scaling u_alpha+u_beta (0 = off)"),
    "mu": Field("float", 1.0, 0.0, 1e6, doc="KCF consensus gain"),
    "R_max_m": Field("float", 60.0, 0.0, 1e6, doc="leader tracking radius"),
    "q_psd": Field("float", 1.0, 0.0, 1e6, doc="leader jerk PSD Q (m^2/s^5)"),
    "r_q": Field("float", 0.5, 1e-9, 1e6, doc="R_i position block (m^2)"),
    "r_p": Field("float", 0.5, 1e-9, 1e6, doc="R_i velocity block"),
    "r_u": Field("float", 0.5, 1e-9, 1e6, doc="R_i acceleration block"),
    "p0_q": Field("float", 100.0, 1e-9, 1e9, doc="initial P position block"),
    "p0_p": Field("float", 25.0, 1e-9, 1e9),
    "p0_u": Field("float", 4.0, 1e-9, 1e9),
    "consensus_cap": Field("float", 0.5, 1e-6, 0.999, doc="max eig of the consensus step"),
    "neighbour_max_age_s": Field("float", 1.0, 0.0, 60.0, doc="older neighbour data is ignored"),
    "gamma_mode": Field("str", "estimate", choices=("estimate", "sensed", "always")),
    "sensed_hold_s": Field("float", 1.0, 0.0, 1e4),
    "yaw_rad": Field("float", 0.0, -math.pi, math.pi, doc="desired yaw psi_d"),
    "max_tilt_deg": Field("float", 45.0, 0.0, 89.0),
    "min_thrust_01": Field("float", 0.0, 0.0, 1.0),
    "dt_s": Field("float", 0.02, 1e-4, 1.0, doc="step assumed at the first tick"),
    # the shared short-range separation layer, off by default: the paper's law has none
    # (separation_max_age_s is not used: the neighbours are the flocking law's, neighbour_max_age_s)
    **separation_fields(default_on=False),
}
register_controller_schema("kcf", KCF_SCHEMA)


_DRONE_ID, _T_S = attrgetter("drone_id"), attrgetter("t_s")
_IS = operator.is_
_POS, _VEL, _BLOCK = attrgetter("pos_ned_m"), attrgetter("vel_ned_mps"), attrgetter("block")


class _NeighbourRows:
    """Neighbour -> numeric row [pos(3), vel(3), block(9)] + usable flags, converted once per message.

    A receiver's NeighbourTable hands out the same (read-only) Neighbour object for a sender
    until a newer message replaces it, and the receivers of one batch share the decoded payload
    arrays. So rows live in a slot store, found per Neighbour object (one C-level id lookup per
    pair and tick) and, for a Neighbour not seen before, per (pos, vel, block) array triple (one
    conversion per message, not per receiver). The slots hold references to the Neighbours they
    came from, so cached ids cannot be reused while cached; slots not used in a tick are freed.
    Neighbours are treated as immutable; ones with writeable arrays are converted every time.
    """

    def __init__(self) -> None:
        self._by_nb: dict[int, int] = {}  # id(Neighbour) -> slot
        self._by_arrays: dict[tuple[int, int, int], int] = {}  # (id pos, id vel, id block) -> slot
        self._vals = np.zeros((0, 15))
        self._flags = np.zeros((0, 6), dtype=bool)  # usable pos, vel, block; then usable and all finite
        self._frozen = np.zeros(0, dtype=bool)  # slot's arrays are read-only (cacheable)
        self._live = np.zeros(0, dtype=bool)  # slot in use
        self._per_rx: list[tuple[Any, list[Neighbour], np.ndarray, np.ndarray, np.ndarray, list[int]]] = []
        self._last_ids: list[int] = []
        self._owner: list[Any] = []  # slot -> the Neighbour it was converted from (keeps ids alive)
        self._free: list[int] = []

    def _slot(self) -> int:
        if not self._free:
            cap = len(self._owner)
            new = max(64, cap)
            self._vals = np.concatenate([self._vals, np.zeros((new, 15))])
            self._flags = np.concatenate([self._flags, np.zeros((new, 6), dtype=bool)])
            self._frozen = np.concatenate([self._frozen, np.zeros(new, dtype=bool)])
            self._live = np.concatenate([self._live, np.zeros(new, dtype=bool)])
            self._owner.extend([None] * new)
            self._free = list(range(cap + new - 1, cap - 1, -1))
        slot = self._free.pop()
        self._live[slot] = True
        return slot

    def _convert(self, nb: Neighbour, slot: int) -> None:
        q, fq = vec_row(nb.pos_ned_m, 3, True)
        v, fv = vec_row(nb.vel_ned_mps, 3, True)
        blk, fb = vec_row(nb.block, 9, False)
        self._vals[slot, :3], self._vals[slot, 3:6], self._vals[slot, 6:] = q, v, blk
        fin = np.isfinite(self._vals[slot])
        self._flags[slot] = (fq, fv, fb, fq and fin[:3].all(), fv and fin[3:6].all(), fb and fin[6:].all())
        self._frozen[slot] = all(type(x) is np.ndarray and not x.flags.writeable
                                 for x in (nb.pos_ned_m, nb.vel_ned_mps, nb.block))
        self._owner[slot] = nb

    def _slots(self, nbs: list[Neighbour]) -> np.ndarray:
        """Slots of one receiver's Neighbours (converting the ones not seen before)."""
        ids = list(map(id, nbs))
        got = list(map(self._by_nb.get, ids))
        if None in got:
            miss = [j for j, g in enumerate(got) if g is None]
            new = [nbs[j] for j in miss]
            keys = list(zip(map(id, map(_POS, new)), map(id, map(_VEL, new)), map(id, map(_BLOCK, new)),
                            strict=True))
            by_arrays = self._by_arrays
            found = list(map(by_arrays.get, keys))
            if None in found:  # a message no receiver of this group has converted yet
                for k, (nb, key) in enumerate(zip(new, keys, strict=True)):
                    if found[k] is None:
                        slot = by_arrays.get(key)
                        if slot is None:
                            slot = self._slot()
                            self._convert(nb, slot)
                            if self._frozen[slot]:
                                by_arrays[key] = slot
                        found[k] = slot
            new_ids = [ids[j] for j in miss]
            slots = cast("list[int]", found)  # no None left: each one was filled in above
            fz = self._frozen[slots]
            if fz.all():
                self._by_nb.update(zip(new_ids, slots, strict=True))
            else:
                self._by_nb.update((i, g) for i, g, f in zip(new_ids, slots, fz.tolist(), strict=True) if f)
            if len(miss) == len(got):
                got = found
            else:
                for j, g in zip(miss, slots, strict=True):
                    got[j] = g
        self._last_ids = ids
        return np.fromiter(got, dtype=np.int64, count=len(got))

    def gather(self, ctrls: Sequence[Controller], neighbours: Sequence[list[Neighbour]]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(counts (B,), drone ids (M,), send times (M,), slots (M,)) of the group's neighbour lists.

        A receiver whose list holds the same Neighbour objects as at the previous call (its table
        did not change) reuses its arrays without touching the objects.
        """
        prev = self._per_rx
        cur: list[tuple[Any, list[Neighbour], np.ndarray, np.ndarray, np.ndarray, list[int]]] = []
        changed = len(prev) != len(ctrls)
        for b, (c, nbs) in enumerate(zip(ctrls, neighbours, strict=True)):
            p = prev[b] if b < len(prev) else None
            if p is not None and p[0] is c and len(p[1]) == len(nbs) and all(map(_IS, nbs, p[1])):
                cur.append(p)
                continue
            changed = True
            nbs = list(nbs)
            sl = self._slots(nbs)
            cur.append((c, nbs, np.fromiter(map(_DRONE_ID, nbs), dtype=np.int64, count=len(nbs)),
                        np.fromiter(map(_T_S, nbs), dtype=float, count=len(nbs)), sl, self._last_ids))
        self._per_rx = cur
        cnt = np.array([len(e[1]) for e in cur], dtype=np.int64)
        if cur:
            ids = np.concatenate([e[2] for e in cur])
            ts = np.concatenate([e[3] for e in cur])
            slots = np.concatenate([e[4] for e in cur])
        else:
            ids, ts, slots = np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)
        if changed:
            # only Neighbours still held in self._per_rx stay in the id cache (no id reuse), and
            # slots nobody refers to any more are freed
            by_nb: dict[int, int] = {}
            for e in cur:
                by_nb.update(zip(e[5], e[4].tolist(), strict=True))
            if not self._frozen[slots].all():
                by_nb = {i: g for i, g in by_nb.items() if self._frozen[g]}
            self._by_nb = by_nb
            used = np.zeros(len(self._owner), dtype=bool)
            used[slots] = True
            stale = np.flatnonzero(~used & self._live)
            if stale.size:
                self._live[stale] = False
                for g in stale.tolist():
                    self._owner[g] = None
                    self._free.append(g)
                self._by_arrays = {k: g for k, g in self._by_arrays.items() if used[g]}
        return cnt, ids, ts, slots

    def values(self, slots: np.ndarray, finite: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(M, 15) rows [pos, vel, block] and the (M,) flags pos_ok, vel_ok, block_ok of slots
        (finite: ok also means all of that part's values are finite, e.g. np.isfinite(pos).all())."""
        f = self._flags[slots]
        c = 3 if finite else 0
        return self._vals[slots], f[:, c], f[:, c + 1], f[:, c + 2]


@register
class KcfFlockingController(Controller):
    """KCF + flocking + accel_to_attitude for one drone (pure; no sockets)."""

    name: ClassVar[str] = "kcf"
    block_size: ClassVar[int] = 9

    def __init__(self, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo,
                 shared: dict[str, Any] | None = None) -> None:
        p = controller_params(params, KCF_SCHEMA)
        super().__init__(drone_id, n_drones, p, vehicle, shared)
        self.p = p
        self.flock = FlockingParams.from_mapping(p)
        self.sep = SeparationParams.from_params(p, default_on=False)
        self.kcf = KalmanConsensusFilter(
            q_psd=p["q_psd"],
            r_meas=np.repeat([p["r_q"], p["r_p"], p["r_u"]], 3),
            mu=p["mu"],
            p0_diag=np.repeat([p["p0_q"], p["p0_p"], p["p0_u"]], 3),
            consensus_cap=p["consensus_cap"],
            max_age_s=p["neighbour_max_age_s"],
        )
        self._t_last: float | None = None
        self._t_sensed = -math.inf
        self.gamma = 0.0
        self.last_u = np.zeros(3)
        self.last_z: np.ndarray | None = None
        self._rows = _NeighbourRows()  # update_batch's conversion cache (used on the group's first controller)
        self._pack: tuple | None = None  # update_batch's last neighbour packing (`_packed`, the first controller's)
        self._veh_cache: tuple | None = None  # update_batch's vehicle arrays (`_vehicle_arrays`)

    def _gamma(self, t_s: float, pos: np.ndarray, x_hat: np.ndarray) -> float:
        if not self.kcf.initialised:
            return 0.0
        mode = self.p["gamma_mode"]
        if mode == "always":
            return 1.0
        if mode == "sensed":
            return 1.0 if t_s - self._t_sensed <= self.p["sensed_hold_s"] else 0.0
        return 1.0 if np.linalg.norm(pos - x_hat[:3]) <= self.p["R_max_m"] else 0.0

    def _prelude(self, obs: Observation) -> tuple[float, float, np.ndarray | None]:
        """Per-tick bookkeeping before the filter: (t, dt, the leader sample to fuse or None)."""
        t = float(obs.t_s)
        dt = self.p["dt_s"] if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        return t, dt, self._new_sample(obs.sensors.get("leader"), t)

    def _new_sample(self, z: Any, t: float) -> np.ndarray | None:
        """The leader sample z to fuse at t (then kept as last_z), or None: absent, malformed, or the
        sample fused last (the same sample is offered again on most ticks, sensors are held ~0.25 s)."""
        if z is None:
            return None
        z = np.asarray(z, dtype=float)
        lz = self.last_z
        if z is lz or (z.shape == (9,) and lz is not None and z.tolist() == lz.tolist()):
            # == np.array_equal here, checked first: last_z is finite, so z is too
            return None
        if z.shape != (9,) or not np.isfinite(z).all():
            return None
        self._t_sensed = t
        self.last_z = z
        return z

    def _attitude(self, u: np.ndarray) -> Setpoint:
        v = self.vehicle
        quat, thrust_01, u_lim = attitude_fast(
            u, self.p["yaw_rad"], v.mass_kg, v.max_thrust_N, v.g_mps2,
            math.radians(self.p["max_tilt_deg"]), self.p["min_thrust_01"] * v.max_thrust_N,
        )
        self.last_u = u_lim
        return Setpoint(quat_wxyz=quat, thrust_01=thrust_01, body_rates_radps=None, accel_cmd_ned_mps2=u_lim.copy())

    def update(self, obs: Observation, neighbours: list[Neighbour]) -> Setpoint:
        t, dt, z = self._prelude(obs)

        max_age = self.p["neighbour_max_age_s"]
        nbs = [nb for nb in neighbours if nb.drone_id != self.drone_id]
        ests = np.zeros((0, 9))
        ages = np.zeros(0)
        qj = np.zeros((0, 3))
        pj = np.zeros((0, 3))
        obstacle = None
        if nbs:
            age = t - np.array([float(nb.t_s) for nb in nbs])
            fresh = np.isfinite(age) & (age <= max_age) & (age >= -1e-6)
            age = np.maximum(age, 0.0)
            blocks = [np.asarray(nb.block, dtype=float).ravel() for nb in nbs]
            # landed / crashed neighbours: out of the KCF consensus, obstacles for the flocking law
            flying = np.array([nb.status == 0 for nb in nbs])
            has_blk = np.array([b.size >= 9 for b in blocks]) & fresh & flying
            if has_blk.any():
                ests = np.array([b[:9] for b, h in zip(blocks, has_blk, strict=True) if h])
                ages = age[has_blk]
            try:
                qa = np.array([nb.pos_ned_m for nb in nbs], dtype=float).reshape(len(nbs), 3)
                pa = np.array([nb.vel_ned_mps for nb in nbs], dtype=float).reshape(len(nbs), 3)
                ok = fresh & np.isfinite(qa).all(axis=1) & np.isfinite(pa).all(axis=1)
            except ValueError:  # a wrong-sized state: fall back to per-neighbour checks
                qa, pa, ok = self._states_slow(nbs, fresh)
            qj = qa[ok] + pa[ok] * age[ok, None]  # extrapolate by age: q_j + p_j age
            pj = pa[ok]
            if not flying.all():
                obstacle = ~flying[ok]

        x_hat = self.kcf.step_arrays(dt, z, ests, ages)
        pos = np.asarray(obs.pos_ned_m, dtype=float)
        vel = np.asarray(obs.vel_ned_mps, dtype=float)
        self.gamma = self._gamma(t, pos, x_hat)
        u = flocking_accel_one(pos, vel, qj, pj, x_hat[:3], x_hat[3:6], x_hat[6:9], self.gamma, self.flock,
                               obstacle)
        if self.sep.active and len(qj):
            u = u + separation_accel(pos, vel, np.zeros(len(qj), dtype=np.int64), qj, pj, self.sep)[0]
        return self._attitude(u)

    @classmethod
    def update_batch(cls, ctrls: Sequence[Controller], obs: Sequence[Observation],
                     neighbours: Sequence[list[Neighbour]]) -> Sequence[Setpoint | TrajectorySetpoint]:
        """``[c.update(o, nb) ...]`` computed for the whole group at once, bit-identical to that loop.

        The neighbour lists are read into flat arrays once (each distinct payload array converted
        once: receivers of one batch share the decoded messages), the KCFs step as one stacked
        filter (`step_arrays_batch`), the flocking law runs on (B, K) padded arrays
        (`flocking_accel_batch`). Groups whose parameters differ, and subclasses that override
        `update`, fall back to the loop.
        """
        nb = len(ctrls)
        if not (nb == len(obs) == len(neighbours)):
            raise ValueError(f"update_batch: {nb} controllers, {len(obs)} observations, {len(neighbours)} lists")
        group = cast("Sequence[KcfFlockingController]", ctrls)  # all of class cls once the test below passed
        if (nb < 2 or cls.update is not KcfFlockingController.update
                or any(type(c) is not cls or c.p != group[0].p for c in group)):
            return super().update_batch(ctrls, obs, neighbours)
        c0 = group[0]
        na = neighbours.arrays(cls.block_size) if hasattr(neighbours, "arrays") else None
        if (na.status != 0).any() if na is not None else any(n.status != 0 for lst in neighbours for n in lst):
            return super().update_batch(ctrls, obs, neighbours)  # a landed / crashed neighbour: the scalar law
        p = c0.p
        max_age = p["neighbour_max_age_s"]
        zs: list[np.ndarray | None] = []
        if cls._prelude is KcfFlockingController._prelude:
            # `_prelude` per controller, inlined (the same steps; every p["dt_s"] is p's, checked above)
            tl: list[float] = []
            dtl: list[float] = []
            dt0 = p["dt_s"]
            for c, o in zip(group, obs, strict=True):
                tb = float(o.t_s)
                last = c._t_last
                dtl.append(dt0 if last is None else max(0.0, tb - last))
                c._t_last = tb
                tl.append(tb)
                zs.append(c._new_sample(o.sensors.get("leader"), tb))
            t, dt = np.array(tl), np.array(dtl)
        else:
            t = np.empty(nb)
            dt = np.empty(nb)
            for b, (c, o) in enumerate(zip(group, obs, strict=True)):
                t[b], dt[b], z = c._prelude(o)
                zs.append(z)
        me = np.fromiter(map(_DRONE_ID, group), dtype=np.int64, count=nb)
        if na is not None:  # NeighbourLists (HostReceiver.neighbour_lists): rows already numeric
            owner, ids, ts, rows, oks = na.owner, na.sender, na.t_s, na.vals, na.ok
            keep = ids != me[owner]
            if not keep.all():
                owner, ts, rows, oks = owner[keep], ts[keep], rows[keep], oks[keep]
            q_ok, p_ok, has_blk = oks[:, 0], oks[:, 1], oks[:, 2]
        else:
            cnt, ids, ts, slots = c0._rows.gather(ctrls, neighbours)
            owner = np.repeat(np.arange(nb), cnt)
            keep = ids != me[owner]
            if not keep.all():
                owner, ts, slots = owner[keep], ts[keep], slots[keep]
            rows, q_ok, p_ok, has_blk = c0._rows.values(slots, finite=True)
        age = t[owner] - ts
        fresh = np.isfinite(age) & (age <= max_age) & (age >= -1e-6)
        age = np.maximum(age, 0.0)
        qa, pa, blk = rows[:, :3], rows[:, 3:6], rows[:, 6:]
        # the rows every filter's own check keeps (finite estimate, as values(finite=True) flags it;
        # fresh age, the clamped age is then in [0, max_age_s]), so step_arrays_batch uses them as
        # packed (prepacked) when the filters' max age is the controller's
        sel = has_blk & fresh
        ok = fresh & q_ok & p_ok  # the flocking law's rows
        if np.array_equal(sel, ok):
            # the usual tick: both take the same rows, packed once ([pos, vel, block] rows side by side)
            (pq, pj, ests), ages, k_est = c0._packed(na if keep.all() else None, owner, sel, rows, age, nb)
            k_fl = k_est
            qj = pq + pj * ages[:, :, None]  # extrapolate by age: q_j + p_j age (padding stays 0)
        else:
            (ests, ages), k_est = pack_rows_many(owner, sel, (blk, age), nb)
            with np.errstate(invalid="ignore"):  # rows with NaN are not selected
                # extrapolate by age: q_j + p_j age
                (qj, pj), k_fl = pack_rows_many(owner, ok, (qa + pa * age[:, None], pa), nb)
        kcfs = [c.kcf for c in group]
        x_hat = step_arrays_batch(kcfs, dt, zs, ests, ages, k_est, prepacked=kcfs[0].max_age_s == max_age,
                                  z_checked=True)
        pos = np.array([o.pos_ned_m for o in obs], dtype=float).reshape(nb, 3)
        vel = np.array([o.vel_ned_mps for o in obs], dtype=float).reshape(nb, 3)
        init = np.array([c.kcf.initialised for c in group])
        mode = p["gamma_mode"]
        if mode == "always":
            gamma = init.astype(float)
        elif mode == "sensed":
            gamma = np.array([1.0 if c.kcf.initialised and t[b] - c._t_sensed <= p["sensed_hold_s"] else 0.0
                              for b, c in enumerate(group)])
        else:
            d = pos - x_hat[:, :3]
            dist = np.sqrt(np.matmul(d[:, None, :], d[:, :, None])[:, 0, 0])
            gamma = np.where(init & (dist <= p["R_max_m"]), 1.0, 0.0)
        u = flocking_accel_batch(pos, vel, qj, pj, k_fl, x_hat[:, :3], x_hat[:, 3:6], x_hat[:, 6:9], gamma, c0.flock)
        if c0.sep.active and ok.any():
            with np.errstate(invalid="ignore"):
                q_ok_rows = qa[ok] + pa[ok] * age[ok, None]
            sep = separation_accel(pos, vel, owner[ok], q_ok_rows, pa[ok], c0.sep)
            has = np.bincount(owner[ok], minlength=nb) > 0  # the scalar path adds only with neighbours
            u = np.where(has[:, None], u + sep, u)
        mass, tmax, g = c0._vehicle_arrays(ctrls)
        q, thr, ulim = attitude_fast_batch(u, p["yaw_rad"], mass, tmax, g, math.radians(p["max_tilt_deg"]),
                                           p["min_thrust_01"] * tmax)
        out: list[Setpoint | TrajectorySetpoint] = []
        for b, (c, gb, tb) in enumerate(zip(group, gamma.tolist(), thr.tolist(), strict=True)):
            c.gamma = gb
            c.last_u = ulim[b]
            out.append(Setpoint(quat_wxyz=q[b], thrust_01=tb, body_rates_radps=None, accel_cmd_ned_mps2=ulim[b].copy()))
        return out

    def _vehicle_arrays(self, ctrls: Sequence[Controller]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mass, max thrust, g) of the group's vehicles as arrays, kept while they are the same
        (frozen) VehicleInfo objects."""
        veh = [c.vehicle for c in ctrls]
        hit = self._veh_cache
        if hit is not None and len(hit[0]) == len(veh) and all(map(_IS, hit[0], veh)):
            return hit[1]
        arrs = (np.array([v.mass_kg for v in veh]), np.array([v.max_thrust_N for v in veh]),
                np.array([v.g_mps2 for v in veh]))
        self._veh_cache = (veh, arrs)
        return arrs

    def _packed(self, na: Any, owner: np.ndarray, sel: np.ndarray, rows: np.ndarray, age: np.ndarray, nb: int
                ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray, np.ndarray]:
        """`pack_rows_many(owner, sel, (rows[:, :3], rows[:, 3:6], rows[:, 6:], age), nb)` for
        update_batch: read-only padded (nb, K, 3) positions, (nb, K, 3) velocities, (nb, K, W - 6)
        blocks (each contiguous), ages (nb, K), counts (nb,). The rows' packing is kept and handed
        out again while the receiver hands out the same arrays `na` (a NeighbourArrays, or None: not
        kept) and the same rows are selected; the ages are packed every tick."""
        pk = self._pack
        if pk is not None and na is not None and pk[0] is na and np.array_equal(pk[1], sel):
            dest, cnt, k, pads = pk[2:]
        else:
            every = None if sel.all() else sel
            dest, cnt, k = pack_index(owner, sel, nb)
            pads = tuple(scatter_rows(dest, part, every, nb, k) for part in (rows[:, :3], rows[:, 3:6], rows[:, 6:]))
            for a in pads:
                a.flags.writeable = False
            self._pack = (na, sel, dest, cnt, k, pads) if na is not None else None
        ages = np.zeros(nb * k)
        if dest.size:
            ages[dest] = age[sel]
        return pads, ages.reshape(nb, k), cnt

    @staticmethod
    def _states_slow(nbs: list[Neighbour], fresh: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        qa = np.full((len(nbs), 3), np.nan)
        pa = np.full((len(nbs), 3), np.nan)
        for k, nb in enumerate(nbs):
            q_k = np.asarray(nb.pos_ned_m, dtype=float).ravel()
            p_k = np.asarray(nb.vel_ned_mps, dtype=float).ravel()
            if q_k.shape == (3,) and p_k.shape == (3,):
                qa[k], pa[k] = q_k, p_k
        ok = fresh & np.isfinite(qa).all(axis=1) & np.isfinite(pa).all(axis=1)
        return qa, pa, ok

    def block(self) -> np.ndarray:
        return self.kcf.x

    @classmethod
    def metrics_batch(cls, group: Sequence[Controller]) -> list[dict[str, float]]:
        """``[c.metrics() for c in ctrls]`` with the array work done once for the group (same floats:
        the same diagonal sum, and each norm as np.linalg.norm computes it, sqrt(v.dot(v)))."""
        if any(type(c).metrics is not KcfFlockingController.metrics for c in group):
            return [c.metrics() for c in group]
        ctrls = cast("Sequence[KcfFlockingController]", group)
        nan9 = np.full(9, np.nan)
        kcfs = [c.kcf for c in ctrls]
        init = [f.initialised for f in kcfs]
        x = np.array([f.kf.x.ravel() if i else nan9 for f, i in zip(kcfs, init, strict=True)], dtype=float)
        P = np.array([f.kf.P for f in kcfs], dtype=float).reshape(len(kcfs), 9, 9)
        tr = ((P[:, 0, 0] + P[:, 1, 1]) + P[:, 2, 2]).tolist()  # np.trace(P[:3, :3])
        sq = np.sqrt
        us = [np.asarray(c.last_u, dtype=float).ravel() for c in ctrls]
        if all(u.shape == (3,) for u in us):
            # each row's u.dot(u) as the 1 x 3 by 3 x 1 product (the same dot; flocking_accel_batch's norm)
            U = np.array(us)
            u_norm = sq(np.matmul(U[:, None, :], U[:, :, None])[:, 0, 0]).tolist()
        else:
            u_norm = [float(sq(u.dot(u))) for u in us]
        err = [b for b, c in enumerate(ctrls) if c.last_z is not None and init[b]]
        e_pos: dict[int, float] = {}
        e_vel: dict[int, float] = {}
        if err:
            Z = np.array([cast(np.ndarray, ctrls[b].last_z)[:6] for b in err], dtype=float)
            D = x[err, :6] - Z
            dp, dv = np.ascontiguousarray(D[:, :3]), np.ascontiguousarray(D[:, 3:])
            e_pos = dict(zip(err, sq(np.matmul(dp[:, None, :], dp[:, :, None])[:, 0, 0]).tolist(), strict=True))
            e_vel = dict(zip(err, sq(np.matmul(dv[:, None, :], dv[:, :, None])[:, 0, 0]).tolist(), strict=True))
        xl = x.tolist()
        out = []
        for b, c in enumerate(ctrls):
            xb = xl[b]
            m = {
                "kcf_initialised": float(init[b]),
                "kcf_n_neighbours": float(kcfs[b].last_n_neighbours),
                "kcf_trace_P_pos": tr[b],
                "gamma": c.gamma,
                "u_norm_mps2": u_norm[b],
                "kcf_q_hat_n_m": xb[0], "kcf_p_hat_n_mps": xb[3],
                "kcf_q_hat_e_m": xb[1], "kcf_p_hat_e_mps": xb[4],
                "kcf_q_hat_d_m": xb[2], "kcf_p_hat_d_mps": xb[5],
            }
            if b in e_pos:
                m["kcf_err_pos_m"] = e_pos[b]
                m["kcf_err_vel_mps"] = e_vel[b]
            out.append(m)
        return out

    def metrics(self) -> dict[str, float]:
        """KCF figures a drone can know: its estimate, innovation vs its own measurement, P."""
        x = self.kcf.x
        out = {
            "kcf_initialised": float(self.kcf.initialised),
            "kcf_n_neighbours": float(self.kcf.last_n_neighbours),
            "kcf_trace_P_pos": float(np.trace(self.kcf.P[:3, :3])),
            "gamma": self.gamma,
            "u_norm_mps2": float(np.linalg.norm(self.last_u)),
        }
        for k, axis in enumerate(("n", "e", "d")):
            out[f"kcf_q_hat_{axis}_m"] = float(x[k])
            out[f"kcf_p_hat_{axis}_mps"] = float(x[3 + k])
        if self.last_z is not None and self.kcf.initialised:
            out["kcf_err_pos_m"] = float(np.linalg.norm(x[:3] - self.last_z[:3]))
            out["kcf_err_vel_mps"] = float(np.linalg.norm(x[3:6] - self.last_z[3:6]))
        return out
