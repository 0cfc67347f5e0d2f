"""Ring-course world for the LQR racing paper (paper 001), kind "rings".

A course is an ordered list of rings: centre (NED, m), unit normal (the direction a drone must fly
through), radius R (m, clear aperture) and frame width F (m, a flat annulus R..R+F in the ring
plane). Ring indices are 0-based everywhere (sensor, truth, DNF reasons).

Seed: the trial seed moves every ring's height by U(-height_jitter_m, +height_jitter_m) (then
clamped so the frame's lowest point stays min_clearance_m above the ground); x/y stay fixed, as
in the paper. Spawn: uniform in a box near the start, yaw = heading to ring 0 (or spawn.yaw_deg)
plus U(-yaw_jitter_deg, +yaw_jitter_deg), each drone its own spot (min separation).

Gate logic (vectorised over drones, in step()): over the segment prev -> current true position,
for the drone's next ring k with s = (x - c_k).n_k:
- s crosses from < 0 to >= 0 (the normal direction) at a point within R - body_radius_m of the
  centre: ring k passed (time interpolated along the segment); the last ring finishes the race;
- the same crossing within R - b .. R + F + b: DNF "hit ring frame" (also reported by hits());
- the same crossing farther out: DNF "missed ring k";
- crossing backwards counts for nothing (except a frame hit). Any other ring's frame crossed in
  either direction is a frame hit too; another ring's aperture is ignored.
mark_dnf(i, reason) lets the runner add DNFs (ground contact, crash, timeout it detects itself).

Sensor: {"next_ring": {i: [cx, cy, cz, qw, qx, qy, qz, radius_m, ring_index]}} for racing drones
only; the quaternion rotates the ring frame's +x axis onto the normal (roll 0).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from simulator.worlds.base import Spawn, World, WorldHits, check_wind
from swarm_wire.schema import Field, ScenarioError, validate_section

F = Field
TOP_SCHEMA: dict[str, Field] = {
    "kind": F("str", "rings"),
    "name": F("str", "rings"),
    "description": F("str", ""),
    "ground_z_m": F("float", 0.0, -1e4, 1e4),
    "radius_m": F("float", 1.0, 0.05, 100.0, doc="default ring radius"),
    "frame_m": F("float", 0.2, 0.0, 100.0, doc="default frame width"),
    "body_radius_m": F("float", 0.0, 0.0, 10.0, doc="drone radius that shrinks the aperture"),
    "height_jitter_m": F("float", 1.0, 0.0, 1e3),
    "min_clearance_m": F("float", 1.0, 0.0, 1e3),
    "next_ring_noise_m": F("float", 0.0, 0.0, 100.0, doc="std of the sensed centre (m)"),
    "start_t_s": F("float", 0.0, 0.0, doc="race clock start (sim s); start_race() overrides"),
    "time_limit_s": F("float", 180.0, 0.0, doc='racing drones get DNF "time limit" after this'),
    "takeoff_alt_m": F("float", 3.0, 0.5, 100.0, doc="runners take off to this height, then the race starts"),
}
SPAWN_SCHEMA: dict[str, Field] = {
    "centre_ned_m": F("vec3", [0.0, 0.0, 0.0]),
    "half_extent_m": F("vec3", [1.5, 1.5, 0.0], 0.0, 1e4),
    "yaw_deg": F("float", None, -360.0, 360.0, doc="None: face ring 0"),
    "yaw_jitter_deg": F("float", 10.0, 0.0, 180.0),
    "min_separation_m": F("float", 1.5, 0.0, 100.0),
}
RING_SCHEMA: dict[str, Field] = {
    "centre_ned_m": F("vec3"),
    "normal_ned": F("vec3", None, doc="exactly one of normal_ned, yaw_deg"),
    "yaw_deg": F("float", None, -360.0, 360.0),
    "radius_m": F("float", None, 0.05, 100.0, doc="None: the course's radius_m"),
    "frame_m": F("float", None, 0.0, 100.0, doc="None: the course's frame_m"),
}

PASS, FRAME, MISS = 1, 2, 3


class RingConfigError(ScenarioError):
    """Bad ring-world configuration; the message names the key."""


def validate_ring_config(config: Mapping[str, Any], where: str = "world") -> dict[str, Any]:
    """Check a ring-world config (the parsed TOML); return it with defaults filled in.

    Top-level keys: TOP_SCHEMA, plus the table ``spawn`` (SPAWN_SCHEMA) and the array of tables
    ``rings`` (RING_SCHEMA, at least one ring).
    """
    if not isinstance(config, Mapping):
        raise RingConfigError(f"{where}: expected a table")
    top = {k: v for k, v in config.items() if k not in ("spawn", "rings")}
    cfg = validate_section(top, TOP_SCHEMA, where, RingConfigError)
    if cfg["kind"] != "rings":
        raise RingConfigError(f"{where}.kind: expected 'rings', got {cfg['kind']!r}")
    cfg["spawn"] = validate_section(config.get("spawn", {}), SPAWN_SCHEMA, f"{where}.spawn", RingConfigError)
    rings = config.get("rings")
    if not isinstance(rings, list) or not rings:
        raise RingConfigError(f"{where}.rings: expected a non-empty array of tables ([[rings]])")
    out_rings = []
    for k, ring in enumerate(rings):
        rw = f"{where}.rings[{k}]"
        r = validate_section(ring, RING_SCHEMA, rw, RingConfigError)
        if (r["normal_ned"] is None) == (r["yaw_deg"] is None):
            raise RingConfigError(f"{rw}.normal_ned: give exactly one of normal_ned or yaw_deg")
        if r["normal_ned"] is not None and np.linalg.norm(r["normal_ned"]) < 1e-9:
            raise RingConfigError(f"{rw}.normal_ned: must be a non-zero vector")
        r["radius_m"] = cfg["radius_m"] if r["radius_m"] is None else r["radius_m"]
        r["frame_m"] = cfg["frame_m"] if r["frame_m"] is None else r["frame_m"]
        if r["radius_m"] <= cfg["body_radius_m"]:
            raise RingConfigError(f"{rw}.radius_m: {r['radius_m']} not larger than body_radius_m")
        out_rings.append(r)
    cfg["rings"] = out_rings
    return cfg


def load_ring_config(path: str | Path) -> dict[str, Any]:
    """Read and validate a ring-world TOML file."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise RingConfigError(f"{path}: not valid TOML: {exc}") from None
    return validate_ring_config(raw, where=path.stem)


def resolve_ring_config(config: Mapping[str, Any], where: str = "world") -> dict[str, Any]:
    """Scenario [world] table -> validated ring config. ``file`` (optional) names the course: a
    built-in world ("race") or a TOML path; the table's other keys override the file's top-level
    keys, ``spawn`` is merged key by key, ``rings`` replaces the file's rings. ``wind`` passes through."""
    cfg = dict(config)
    wind = cfg.pop("wind", None)
    src = cfg.pop("file", None)
    if src is not None:
        from simulator.worlds.registry import WorldError, load_world

        if not isinstance(src, str):
            raise RingConfigError(f"{where}.file: expected a string, got {src!r}")
        try:
            base = dict(load_world(src).config)
        except WorldError as exc:
            raise RingConfigError(f"{where}.file: {exc}") from None
        base_wind = base.pop("wind", None)
        wind = wind if wind is not None else base_wind
        spawn = {**base.get("spawn", {}), **cfg.pop("spawn", {})}
        base.update(cfg)
        base["spawn"] = spawn
        cfg = base
    out = validate_ring_config(cfg, where=where)
    if wind is not None:
        out["wind"] = wind
        check_wind(out, where)
    return out


def normal_to_quat(n: np.ndarray) -> np.ndarray:
    """Quaternion wxyz (roll 0) whose rotation maps +x onto the unit vector n: yaw, then pitch."""
    n = np.asarray(n, dtype=float) / np.linalg.norm(n)
    yaw = math.atan2(n[1], n[0])
    pitch = math.asin(max(-1.0, min(1.0, -n[2])))
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    return np.array([cy * cp, -sy * sp, cy * sp, sy * cp])


class RingWorld(World):
    """Ordered ring course with gate-crossing detection, race timing and a next-ring sensor."""

    kind: ClassVar[str] = "rings"

    def __init__(self, config: Mapping[str, Any], n: int, seed: int) -> None:
        cfg = resolve_ring_config(config)  # a scenario's [world] may name its course with `file`
        cfg.pop("wind", None)
        super().__init__(cfg, n, seed)
        self.cfg = cfg
        rings = cfg["rings"]
        self.n_rings = len(rings)
        self.ground_z_m = cfg["ground_z_m"]
        self.base_centres = np.array([r["centre_ned_m"] for r in rings])
        normals = []
        for r in rings:
            if r["normal_ned"] is not None:
                nv = np.array(r["normal_ned"])
            else:
                a = math.radians(r["yaw_deg"])
                nv = np.array([math.cos(a), math.sin(a), 0.0])
            normals.append(nv / np.linalg.norm(nv))
        self.normals = np.array(normals)
        self.radii = np.array([r["radius_m"] for r in rings])
        self.frames = np.array([r["frame_m"] for r in rings])
        self.body_r = cfg["body_radius_m"]
        self.quats = np.array([normal_to_quat(nv) for nv in self.normals])
        # seeded heights, x/y fixed
        rng = np.random.default_rng([seed, 0x121265])
        h = cfg["height_jitter_m"]
        dz = rng.uniform(-h, h, self.n_rings) if h > 0 else np.zeros(self.n_rings)
        self.centres = self.base_centres.copy()
        self.centres[:, 2] += dz
        # vertical extent of a tilted ring: (R + F) * sqrt(1 - n_z^2)
        reach = (self.radii + self.frames + self.body_r) * np.sqrt(np.clip(1 - self.normals[:, 2] ** 2, 0, 1))
        self.centres[:, 2] = np.minimum(self.centres[:, 2], self.ground_z_m - cfg["min_clearance_m"] - reach)
        self._sensor_rng = np.random.default_rng([seed, 0x5E45])
        # race state
        self.start_t_s = cfg["start_t_s"]
        self.t_s = 0.0
        self.next_ring = np.zeros(n, dtype=int)
        self.finished = np.zeros(n, dtype=bool)
        self.dnf = np.zeros(n, dtype=bool)
        self.dnf_reason: list[str] = [""] * n
        self.finish_t_s = np.full(n, np.nan)
        self.ring_t_s = np.full((n, self.n_rings), np.nan)  # absolute sim time of each passage
        self.pass_offset_m = np.full((n, self.n_rings), np.nan)  # distance from centre at passage
        self._prev_pos: np.ndarray | None = None
        self._pending_hit = np.zeros(n, dtype=bool)

    @classmethod
    def from_toml(cls, path: str | Path, n: int, seed: int) -> RingWorld:
        return cls(load_ring_config(path), n, seed)

    # -- setup

    def spawn(self, rng: np.random.Generator) -> Spawn:
        """n drones uniform in spawn.half_extent_m around spawn.centre_ned_m, min separation, yaw jitter."""
        sp = self.cfg["spawn"]
        centre = np.array(sp["centre_ned_m"])
        half = np.array(sp["half_extent_m"])
        sep = sp["min_separation_m"]
        pos = np.zeros((self.n, 3))
        for i in range(self.n):
            for _ in range(2000):
                cand = centre + rng.uniform(-half, half)
                if i == 0 or np.min(np.linalg.norm(pos[:i] - cand, axis=1)) >= sep:
                    break
            else:  # box too small for the separation: a line along the box's y side
                cand = centre + np.array([0.0, (i - (self.n - 1) / 2) * sep, 0.0])
            pos[i] = cand
        pos[:, 2] = np.minimum(pos[:, 2], self.ground_z_m)
        if sp["yaw_deg"] is None:
            d = self.centres[0] - centre
            base = math.atan2(d[1], d[0])
        else:
            base = math.radians(sp["yaw_deg"])
        jit = math.radians(sp["yaw_jitter_deg"])
        yaw = base + rng.uniform(-jit, jit, self.n)
        return Spawn(pos, yaw, np.zeros((self.n, 3)))

    def start_race(self, t_s: float) -> None:
        """Start the race clock at sim time t_s (crossings before it do not count)."""
        self.start_t_s = float(t_s)

    def on_mission_start(self, t_s: float) -> None:
        """World hook: the race starts with the mission. Progress from before (take-off) is
        cleared; DNFs from before (a crash at take-off) stand, except "time limit" (the clock
        had not started)."""
        self.start_race(t_s)
        for i in range(self.n):
            if self.dnf[i] and self.dnf_reason[i] == "time limit":
                self.dnf[i], self.dnf_reason[i] = False, ""
        ok = ~self.dnf
        self.next_ring[ok] = 0
        self.finished[ok] = False
        self.finish_t_s[ok] = np.nan
        self.ring_t_s[ok] = np.nan
        self.pass_offset_m[ok] = np.nan

    @property
    def racing(self) -> np.ndarray:
        return ~(self.finished | self.dnf)

    def mark_dnf(self, i: int, reason: str) -> None:
        """Drone i does not finish (the first reason sticks); no-op for finished/DNF drones."""
        if 0 <= i < self.n and not self.finished[i] and not self.dnf[i]:
            self.dnf[i] = True
            self.dnf_reason[i] = str(reason)

    # -- per-step logic

    def classify(self, prev_pos: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised crossing test of segments prev -> pos (n, 3) against every ring.

        Returns (event (n,) in {0, PASS, FRAME, MISS} for the drone's next ring, frac (n,) the
        segment fraction at that crossing, frame_any (n,) bool: any ring's frame crossed in any
        direction).
        """
        C, N = self.centres[None], self.normals[None]  # (1, K, 3)
        s0 = np.einsum("nkj,nkj->nk", prev_pos[:, None, :] - C, np.broadcast_to(N, (len(pos),) + N.shape[1:]))
        s1 = np.einsum("nkj,nkj->nk", pos[:, None, :] - C, np.broadcast_to(N, (len(pos),) + N.shape[1:]))
        fwd = (s0 < 0.0) & (s1 >= 0.0)
        rev = (s0 >= 0.0) & (s1 < 0.0)
        denom = np.where(fwd | rev, s0 - s1, 1.0)
        frac = np.where(fwd | rev, s0 / denom, 0.0)
        x = prev_pos[:, None, :] + frac[..., None] * (pos - prev_pos)[:, None, :]
        r = np.linalg.norm(x - C, axis=2)
        inner = self.radii[None] - self.body_r
        outer = self.radii[None] + self.frames[None] + self.body_r
        annulus = (r > inner) & (r <= outer)
        idx = np.arange(len(pos))
        k = np.clip(self.next_ring, 0, self.n_rings - 1)
        fk, rk, ak = fwd[idx, k], r[idx, k], annulus[idx, k]
        event = np.where(fk & (rk <= inner[0, k]), PASS, 0)
        event = np.where(fk & ak, FRAME, event)
        event = np.where(fk & (rk > outer[0, k]), MISS, event)
        frame_any = np.any((fwd | rev) & annulus, axis=1)
        self._last_r = r[idx, k]
        return event, frac[idx, k], frame_any

    def step(self, t_s: float, dt_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray) -> None:
        """Advance race progress over the segment from the previous call's positions to pos_ned_m."""
        pos = np.asarray(pos_ned_m, dtype=float)
        prev, self._prev_pos = self._prev_pos, pos.copy()
        t_prev, self.t_s = self.t_s, float(t_s)
        if prev is None or t_s < self.start_t_s:
            return
        # fast path: no ring plane crossed by any drone this step (the usual case) -> no event
        cn = np.einsum("kj,kj->k", self.centres, self.normals)
        d0, d1 = prev @ self.normals.T - cn, pos @ self.normals.T - cn
        if not np.any(((d0 < 0.0) != (d1 < 0.0)) | (np.abs(d0) < 1e-9) | (np.abs(d1) < 1e-9)):
            self._time_limit()
            return
        racing = self.racing.copy()
        event, frac, frame_any = self.classify(prev, pos)
        hit = racing & (frame_any | (event == FRAME))
        self._pending_hit |= hit
        for i in np.flatnonzero(hit):
            self.mark_dnf(int(i), "hit ring frame")
        for i in np.flatnonzero(racing & ~hit & (event == MISS)):
            self.mark_dnf(int(i), f"missed ring {int(self.next_ring[i])}")
        passed = racing & ~hit & (event == PASS)
        if np.any(passed):
            idx = np.flatnonzero(passed)
            k = self.next_ring[idx]
            self.ring_t_s[idx, k] = t_prev + frac[idx] * (self.t_s - t_prev)
            self.pass_offset_m[idx, k] = self._last_r[idx]
            self.next_ring[idx] += 1
            done = idx[self.next_ring[idx] >= self.n_rings]
            self.finished[done] = True
            self.finish_t_s[done] = self.ring_t_s[done, -1]
            self.next_ring[done] = self.n_rings - 1  # stays a valid index; finished flag rules
        self._time_limit()

    def _time_limit(self) -> None:
        if self.t_s - self.start_t_s > self.cfg["time_limit_s"]:
            for i in np.flatnonzero(self.racing):
                self.mark_dnf(int(i), "time limit")

    def hits(self, pos_ned_m: np.ndarray, prev_pos_ned_m: np.ndarray, radius_m: float) -> WorldHits:
        """Frame hits found by step() since the last call (arguments unused: step() did the
        geometry with body_radius_m from the world file). Each hit is reported once."""
        hit = self._pending_hit.copy()
        self._pending_hit[:] = False
        return WorldHits(hit, {int(i): "hit ring frame" for i in np.flatnonzero(hit)})

    def sensors(
        self, t_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, rng: np.random.Generator
    ) -> dict[str, dict[int, np.ndarray]]:
        """{"next_ring": {i: (9,)}} for racing drones (nothing for finished/DNF drones)."""
        out: dict[int, np.ndarray] = {}
        sigma = self.cfg["next_ring_noise_m"]
        for i in np.flatnonzero(self.racing):
            k = int(self.next_ring[i])
            c = self.centres[k] + (rng.normal(0.0, sigma, 3) if sigma > 0 else 0.0)
            out[int(i)] = np.concatenate([c, self.quats[k], [self.radii[k], float(k)]])
        return {"next_ring": out} if out else {}

    # -- results

    def elapsed_s(self) -> np.ndarray:
        """Race time of finished drones (s from the start), NaN otherwise."""
        return self.finish_t_s - self.start_t_s

    def truth(self) -> dict[str, np.ndarray]:
        rings_passed = np.where(self.finished, self.n_rings, self.next_ring)
        return {
            "ring_centres_ned_m": self.centres.copy(),
            "ring_normals_ned": self.normals.copy(),
            "next_ring": self.next_ring.copy(),
            "rings_passed": rings_passed,
            "finished": self.finished.copy(),
            "dnf": self.dnf.copy(),
            "finish_time_s": self.elapsed_s(),
            "ring_time_s": self.ring_t_s - self.start_t_s,
            "pass_offset_m": self.pass_offset_m.copy(),
        }

    def metrics(self) -> dict[str, Any]:
        """Per drone: finished, time_s (None unless finished), rings_passed, split times, dnf_reason."""
        tr = self.truth()
        drones = []
        for i in range(self.n):
            splits = tr["ring_time_s"][i]
            drones.append(
                {
                    "drone": i,
                    "finished": bool(self.finished[i]),
                    "time_s": float(tr["finish_time_s"][i]) if self.finished[i] else None,
                    "rings_passed": int(tr["rings_passed"][i]),
                    "ring_times_s": [float(v) if np.isfinite(v) else None for v in splits],
                    "max_pass_offset_m": float(np.nanmax(self.pass_offset_m[i]))
                    if np.any(np.isfinite(self.pass_offset_m[i]))
                    else None,
                    "dnf_reason": self.dnf_reason[i] if self.dnf[i] else None,
                }
            )
        times = tr["finish_time_s"][self.finished]
        return {
            "kind": self.kind,
            "n_rings": self.n_rings,
            "n_finished": int(self.finished.sum()),
            "n_dnf": int(self.dnf.sum()),
            "mean_time_s": float(times.mean()) if times.size else None,
            "ring_centres_ned_m": self.centres.tolist(),
            "drones": drones,
        }
