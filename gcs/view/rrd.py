"""What a run looks like in Rerun: entity paths, colours, and the logging of every entity type.

One code path for live and replay: every `log_*` function takes arrays with a leading time axis k
(k = 1 per frame live, k = all samples in a replay) and sends each entity type as one column batch
(`send_columns`) on the "sim_time" timeline (seconds of sim time): 50 drones at 50 Hz cost one call
per entity type per frame, never one call per drone.

Frames: the world is NED (x north, y east, z down) and logged as is, with ViewCoordinates FRD on
"world" so the viewer's up is -z (altitude up on screen). Quaternions arrive wxyz body FRD -> world
NED (truth.npz, the view stream) and go to Rerun as xyzw.

Entities (docs/gcs.md "Viewing a run"):
  world/drones/bodies   Boxes3D, one per drone, oriented, coloured by class (AnnotationContext on
                        world/drones: flight mode when flying, "landed", "crashed")
  world/drones/heading  Arrows3D, body x axis        world/drones/crashed  Points3D, crashed drones
  world/drones/trails   LineStrips3D, the last TRAIL_S seconds
  world/leader          Transform3D (position, heading quaternion) of the flocking leader; body below
  world/leader_estimate Points3D, each drone's KCF estimate of the leader position
  world/rings           LineStrips3D ring outlines (static); world/rings/next the rings drones fly to next
  world/obstacles/*     Ellipsoids3D spheres, Boxes3D boxes, Cylinders3D columns (static)
  world/plan/qlearning, world/plan/spline   LineStrips3D (static)
  world/formation/slots Points3D, the slots around the virtual leader
  world/links           LineStrips3D, neighbour links that delivered in the last second
  world/collisions      Points3D where collisions happened (cumulative); events: TextLog
  plots/...             Scalars: velocity error, min distance, lambda2, formation error, ring progress
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from gcs.view import require_rerun
from gcs.view.scene import Scene

TIMELINE = "sim_time"
APP_ID = "swarm-sitl"
TRAIL_S = 5.0  # trail length (sim s)
TRAIL_EVERY_S = 0.5  # a trail frame this often
TRAIL_STEP_S = 0.2  # point spacing along a trail
BODY_HALF_SIZE_M = (0.45, 0.45, 0.08)
HEADING_M = 1.0
LANDED_ALT_M = 0.2  # armed and lower than this: landed

# class ids: FlightMode values (0..6) while flying, then these
CLASS_LANDED, CLASS_CRASHED = 10, 11
_MODE_CLASSES: tuple[tuple[int, str, tuple[int, int, int]], ...] = (
    (0, "POSCTL", (230, 230, 230)), (1, "HOLD", (70, 140, 255)), (2, "TAKEOFF", (0, 210, 210)),
    (3, "LAND", (255, 160, 0)), (4, "RTL", (255, 120, 60)), (5, "OFFBOARD", (40, 200, 80)),
    (6, "MISSION", (170, 90, 230)), (CLASS_LANDED, "landed", (130, 130, 130)),
    (CLASS_CRASHED, "crashed", (230, 30, 30)),
)

E_DRONES = "world/drones"
E_BODIES = "world/drones/bodies"
E_HEADING = "world/drones/heading"
E_CRASHED = "world/drones/crashed"
E_TRAILS = "world/drones/trails"
E_LEADER = "world/leader"
E_LEADER_EST = "world/leader_estimate"
E_RINGS = "world/rings"
E_NEXT_RING = "world/rings/next"
E_OBSTACLES = "world/obstacles"
E_QPATH = "world/plan/qlearning"
E_SPLINE = "world/plan/spline"
E_SLOTS = "world/formation/slots"
E_LINKS = "world/links"
E_COLLISIONS = "world/collisions"
E_EVENTS = "events"


def new_recording(recording_id: str | None = None) -> Any:
    """A RecordingStream of this application (no sink yet)."""
    rr = require_rerun()
    return rr.RecordingStream(APP_ID, recording_id=recording_id)


def _time(rr: Any, times: np.ndarray | Sequence[float]) -> list[Any]:
    return [rr.TimeColumn(TIMELINE, duration=np.asarray(times, dtype=float))]


def drone_classes(pos_ned_m: np.ndarray, mode: np.ndarray, armed: np.ndarray, crashed: np.ndarray) -> np.ndarray:
    """(k, n) class ids: crashed, landed (disarmed, or armed below LANDED_ALT_M), else the flight mode."""
    cls = np.asarray(mode, dtype=np.int64).copy()
    landed = ~np.asarray(armed, dtype=bool) | (-np.asarray(pos_ned_m)[..., 2] < LANDED_ALT_M)
    cls[landed] = CLASS_LANDED
    cls[np.asarray(crashed, dtype=bool)] = CLASS_CRASHED
    return cls


def eye_for(pos_ned_m: np.ndarray) -> tuple[np.ndarray, float]:
    """(look target, distance) framing positions (..., 3): their median and spread, at least 20 m away."""
    p = np.asarray(pos_ned_m, float).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if not len(p):
        return np.zeros(3), 30.0
    centre = np.median(p, axis=0)
    spread = float(np.percentile(np.linalg.norm(p - centre, axis=1), 90))
    return centre, max(20.0, 2.5 * spread)


def blueprint(scene: Scene, eye: tuple[np.ndarray, float] | None = None) -> Any:
    """3-D view beside the time series and the event log; eye = (look target, distance) from eye_for,
    seen from the south-west and above (a flock's camera follows the leader)."""
    require_rerun()
    import rerun.blueprint as rrb

    controls = None
    if eye is not None:
        target, dist = np.asarray(eye[0], float), float(eye[1])
        position = target + dist * np.array([-0.6, -0.45, -0.65])  # NED: south, west, up
        controls = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=position, look_target=target,
                                     eye_up=(0.0, 0.0, -1.0),
                                     tracking_entity=E_LEADER if scene.kind == "flock" else None)

    plots = [rrb.TimeSeriesView(origin="plots/min_distance_m", name="min distance (m)")]
    if scene.kind == "flock":
        plots += [rrb.TimeSeriesView(origin="plots/velocity_error_mps", name="velocity error to the leader (m/s)"),
                  rrb.TimeSeriesView(origin="plots/lambda2", name="lambda2")]
    elif scene.kind == "formation":
        plots += [rrb.TimeSeriesView(origin="plots/formation_error_m", name="formation error (m)")]
    elif scene.kind == "race":
        plots += [rrb.TimeSeriesView(origin="plots/rings_passed", name="ring progress")]
    else:
        plots += [rrb.TimeSeriesView(origin="plots", name="time series")]
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="world", name="swarm (NED, up = -z)", eye_controls=controls),
                       rrb.Vertical(*plots, rrb.TextLogView(origin=E_EVENTS, name="events")),
                       column_shares=[3, 2]),
        collapse_panels=True)


def log_static(rec: Any, scene: Scene) -> None:
    """World frame, drone classes and the static geometry of the scene."""
    rr = require_rerun()
    rec.log("world", rr.ViewCoordinates.FRD, static=True)
    rec.log(E_DRONES, rr.AnnotationContext([rr.ClassDescription(info=rr.AnnotationInfo(id=i, label=lb, color=c))
                                            for i, lb, c in _MODE_CLASSES]), static=True)
    rec.log(E_BODIES, rr.Boxes3D.from_fields(half_sizes=[BODY_HALF_SIZE_M], fill_mode="solid", show_labels=False),
            static=True)  # labels (drone id) and class (mode) on hover: 50 of them would cover the view
    if scene.ring_centres_ned_m is not None and len(scene.ring_centres_ned_m):
        rec.log(E_RINGS, rr.LineStrips3D(ring_outlines(scene), colors=[(150, 150, 150)], radii=[0.05],
                                         labels=[str(k + 1) for k in range(len(scene.ring_centres_ned_m))]),
                static=True)
    obs = scene.obstacles
    if obs is not None:
        if len(obs.sphere_radius):
            r = np.asarray(obs.sphere_radius, float)
            sph = rr.Ellipsoids3D(centers=obs.sphere_center, half_sizes=np.stack([r] * 3, 1), colors=[(120, 90, 60)],
                                  fill_mode="solid")
            rec.log(f"{E_OBSTACLES}/spheres", sph, static=True)
        if len(obs.box_min):
            rec.log(f"{E_OBSTACLES}/boxes", rr.Boxes3D(mins=obs.box_min, sizes=np.asarray(obs.box_max) - obs.box_min,
                                                       colors=[(120, 90, 60)], fill_mode="solid"), static=True)
        if len(obs.col_radius):
            top, bottom = np.asarray(obs.col_z_top, float), np.asarray(obs.col_z_bottom, float)
            centres = np.column_stack([obs.col_center_ne, (top + bottom) / 2])
            rec.log(f"{E_OBSTACLES}/columns", rr.Cylinders3D(centers=centres, lengths=np.abs(bottom - top),
                                                             radii=obs.col_radius, colors=[(120, 90, 60)],
                                                             fill_mode="solid"), static=True)
    if scene.qlearning_path_ned_m is not None:
        rec.log(E_QPATH, rr.LineStrips3D([scene.qlearning_path_ned_m], colors=[(20, 20, 20)], radii=[0.06]),
                static=True)
    if scene.spline_ned_m is not None:
        rec.log(E_SPLINE, rr.LineStrips3D([scene.spline_ned_m], colors=[(220, 0, 200)], radii=[0.1]), static=True)
    rec.log(E_LEADER + "/body", rr.Boxes3D(half_sizes=[(0.8, 0.5, 0.2)], colors=[(0, 0, 0)], fill_mode="solid"),
            rr.Arrows3D(vectors=[(2.5, 0.0, 0.0)], colors=[(0, 0, 0)]), static=True)


def ring_outline(centre: np.ndarray, normal: np.ndarray, radius_m: float, k: int = 32) -> np.ndarray:
    """(k+1, 3) circle of radius_m around centre in the plane normal to `normal`."""
    nv = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(nv, [0.0, 0.0, 1.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(nv, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(nv, a)
    th = np.linspace(0.0, 2 * np.pi, k + 1)
    return centre + radius_m * (np.cos(th)[:, None] * a + np.sin(th)[:, None] * b)


def ring_outlines(scene: Scene) -> list[np.ndarray]:
    c, nv, r = scene.ring_centres_ned_m, scene.ring_normals_ned, scene.ring_radii_m
    assert c is not None and nv is not None and r is not None  # callers check rings exist; all three are set
    return [ring_outline(c[i], nv[i], float(r[i])) for i in range(len(c))]


def log_drones(rec: Any, times: np.ndarray, pos: np.ndarray, quat_wxyz: np.ndarray, mode: np.ndarray,
               armed: np.ndarray, crashed: np.ndarray) -> None:
    """Bodies, headings and crash markers for k samples of n drones (one column batch each)."""
    rr = require_rerun()
    from simulator.physics.quaternion import rotate_body_to_world

    k, n = pos.shape[:2]
    flat_q = np.asarray(quat_wxyz, float).reshape(-1, 4)
    cls = drone_classes(pos, mode, armed, crashed).reshape(-1)
    flat_p = np.asarray(pos, float).reshape(-1, 3)
    labels = [str(i) for i in range(n)] * k
    rec.send_columns(E_BODIES, indexes=_time(rr, times),
                     columns=rr.Boxes3D.columns(centers=flat_p, quaternions=flat_q[:, [1, 2, 3, 0]], class_ids=cls,
                                                labels=labels).partition([n] * k))
    heading = rotate_body_to_world(flat_q, np.tile([HEADING_M, 0.0, 0.0], (k * n, 1)))
    rec.send_columns(E_HEADING, indexes=_time(rr, times),
                     columns=rr.Arrows3D.columns(origins=flat_p, vectors=heading, class_ids=cls).partition([n] * k))
    cr = np.asarray(crashed, bool)
    rec.send_columns(E_CRASHED, indexes=_time(rr, times),
                     columns=rr.Points3D.columns(positions=np.asarray(pos, float)[cr].reshape(-1, 3),
                                                 colors=np.tile([230, 30, 30], (int(cr.sum()), 1)),
                                                 radii=np.full(int(cr.sum()), 0.6)).partition(cr.sum(axis=1)))


def trail_strips(times: np.ndarray, pos: np.ndarray, t_now: float) -> list[np.ndarray]:
    """n strips: each drone's positions over the last TRAIL_S seconds before t_now, every TRAIL_STEP_S."""
    sel = (times > t_now - TRAIL_S - 1e-9) & (times <= t_now + 1e-9)
    ts = times[sel]
    if ts.size == 0:
        return [np.zeros((0, 3))] * pos.shape[1]
    keep = np.unique(np.searchsorted(ts, np.arange(ts[-1], ts[0] - 1e-9, -TRAIL_STEP_S)[::-1]).clip(0, ts.size - 1))
    p = pos[sel][keep]  # (L, n, 3)
    return [p[:, i] for i in range(pos.shape[1])]


def log_trails(rec: Any, trail_times: np.ndarray | Sequence[float], strips: Sequence[Sequence[np.ndarray]]) -> None:
    """strips[j] = n line strips at trail_times[j]."""
    rr = require_rerun()
    if not len(trail_times):
        return
    flat = [s for row in strips for s in row]
    rec.send_columns(E_TRAILS, indexes=_time(rr, np.asarray(trail_times)),
                     columns=rr.LineStrips3D.columns(strips=flat, radii=np.full(len(flat), 0.04),
                                                     colors=np.tile([90, 90, 200], (len(flat), 1)))
                     .partition([len(r) for r in strips]))


def leader_quaternion_xyzw(vel_ned_mps: np.ndarray) -> np.ndarray:
    """(k, 4) xyzw yaw-only attitude pointing along the horizontal velocity (identity when hovering)."""
    v = np.asarray(vel_ned_mps, float)
    yaw = np.arctan2(v[:, 1], v[:, 0])
    yaw = np.where(np.hypot(v[:, 0], v[:, 1]) > 1e-3, yaw, 0.0)
    return np.column_stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)])


def log_leader(rec: Any, times: np.ndarray, leader_state: np.ndarray) -> None:
    """The flocking leader: leader_state (k, 9) = [position, velocity, acceleration] NED -> Transform3D."""
    rr = require_rerun()
    ls = np.asarray(leader_state, float)
    rec.send_columns(E_LEADER, indexes=_time(rr, times),
                     columns=rr.Transform3D.columns(translation=ls[:, :3],
                                                    quaternion=leader_quaternion_xyzw(ls[:, 3:6])))


def log_leader_estimates(rec: Any, times: np.ndarray, q_hat: np.ndarray) -> None:
    """Each drone's KCF estimate of the leader position, q_hat (k, n, 3) (NaN rows: not initialised)."""
    rr = require_rerun()
    q = np.asarray(q_hat, float)
    ok = np.isfinite(q).all(axis=-1)
    rec.send_columns(E_LEADER_EST, indexes=_time(rr, times),
                     columns=rr.Points3D.columns(positions=q[ok].reshape(-1, 3),
                                                 colors=np.tile([255, 140, 0], (int(ok.sum()), 1)),
                                                 radii=np.full(int(ok.sum()), 0.25)).partition(ok.sum(axis=1)))


def log_next_rings(rec: Any, times: np.ndarray, next_ring: np.ndarray, scene: Scene) -> None:
    """Light the rings some drone flies to next; next_ring (k, n) ring indices (>= R: finished)."""
    rr = require_rerun()
    if scene.ring_centres_ned_m is None:
        return
    outlines = ring_outlines(scene)
    nr = np.asarray(next_ring).astype(int)
    rows = [sorted({int(j) for j in r if 0 <= j < len(outlines)}) for r in nr]
    flat = [outlines[j] for r in rows for j in r]
    rec.send_columns(E_NEXT_RING, indexes=_time(rr, times),
                     columns=rr.LineStrips3D.columns(strips=flat, radii=np.full(len(flat), 0.12),
                                                     colors=np.tile([255, 220, 0], (len(flat), 1)))
                     .partition([len(r) for r in rows]))


def log_slots(rec: Any, times: np.ndarray, leader_ref_ned_m: np.ndarray, offsets_ned_m: np.ndarray) -> None:
    """Formation slots: the virtual leader reference (k, 3) plus each drone's offset (n, 3)."""
    rr = require_rerun()
    ref = np.asarray(leader_ref_ned_m, float)
    ok = np.isfinite(ref).all(axis=1)
    if not ok.any():
        return
    slots = ref[ok][:, None, :] + np.asarray(offsets_ned_m, float)[None]
    n = slots.shape[1]
    rec.send_columns(E_SLOTS, indexes=_time(rr, np.asarray(times)[ok]),
                     columns=rr.Points3D.columns(positions=slots.reshape(-1, 3), radii=np.full(slots.shape[0] * n, 0.2),
                                                 colors=np.tile([0, 160, 255], (slots.shape[0] * n, 1)))
                     .partition([n] * slots.shape[0]))


def log_links(rec: Any, times: np.ndarray, pos_at: Sequence[np.ndarray], pairs: Sequence[np.ndarray]) -> None:
    """Neighbour links: pairs[j] (m_j, 2) drone ids linked at times[j]; pos_at[j] (n, 3) positions then."""
    rr = require_rerun()
    strips = [np.stack([p[a], p[b]]) for p, pr in zip(pos_at, pairs, strict=True)
              for a, b in np.asarray(pr, dtype=int).reshape(-1, 2)]
    rec.send_columns(E_LINKS, indexes=_time(rr, times),
                     columns=rr.LineStrips3D.columns(strips=strips, radii=np.full(len(strips), 0.02),
                                                     colors=np.tile([60, 200, 255, 140], (len(strips), 1)))
                     .partition([len(np.asarray(p).reshape(-1, 2)) for p in pairs]))


def log_collisions(rec: Any, events: Sequence[dict[str, Any]], times: np.ndarray, pos: np.ndarray) -> None:
    """Collision events (sim_metrics.json collision_events): a TextLog line each and a cumulative marker set."""
    rr = require_rerun()
    evs = sorted((e for e in events if isinstance(e, dict) and isinstance(e.get("t_s"), int | float)),
                 key=lambda e: e["t_s"])
    if not evs:
        return
    t = np.array([float(e["t_s"]) for e in evs])
    texts = [_event_text(e) for e in evs]
    rec.send_columns(E_EVENTS, indexes=_time(rr, t),
                     columns=rr.TextLog.columns(text=texts, level=["WARN"] * len(evs)))
    k = np.clip(np.searchsorted(times, t), 0, len(times) - 1)
    where = np.array([pos[kk, int(e.get("drone", 0)) % pos.shape[1]] for kk, e in zip(k, evs, strict=True)])
    log_collision_markers(rec, t, [where[: j + 1] for j in range(len(evs))])


def log_collision_markers(rec: Any, times: np.ndarray, cum: Sequence[np.ndarray]) -> None:
    """Collision markers: cum[j] (m_j, 3) every collision position up to times[j] (they stay shown)."""
    rr = require_rerun()
    m = sum(len(c) for c in cum)
    rec.send_columns(E_COLLISIONS, indexes=_time(rr, times),
                     columns=rr.Points3D.columns(positions=np.concatenate(cum).reshape(-1, 3), radii=np.full(m, 0.8),
                                                 colors=np.tile([255, 0, 0, 160], (m, 1)))
                     .partition([len(c) for c in cum]))


def _event_text(e: dict[str, Any]) -> str:
    sp = e.get("speed_mps")
    at = "" if sp is None else f" at {sp:.1f} m/s"
    if e.get("kind") == "drone":
        return f"t = {e['t_s']:.2f} s: drones {e.get('drone')} and {e.get('other')} collided{at}"
    return f"t = {e['t_s']:.2f} s: drone {e.get('drone')} hit {e.get('kind')} {e.get('detail') or ''}{at}".rstrip()


def log_text(rec: Any, t_s: float, text: str, level: str = "INFO") -> None:
    """One event line at sim time t_s."""
    rr = require_rerun()
    rec.send_columns(E_EVENTS, indexes=_time(rr, [t_s]), columns=rr.TextLog.columns(text=[text], level=[level]))


def log_series(rec: Any, name: str, times: np.ndarray, values: np.ndarray) -> None:
    """plots/<name>: one scalar per sample (NaN samples are left out)."""
    rr = require_rerun()
    v = np.asarray(values, float)
    ok = np.isfinite(v)
    if ok.any():
        rec.send_columns(f"plots/{name}", indexes=_time(rr, np.asarray(times)[ok]),
                         columns=rr.Scalars.columns(scalars=v[ok]))


def metric_series(times: np.ndarray, pos: np.ndarray, vel: np.ndarray, world: dict[str, np.ndarray],
                  scene: Scene) -> dict[str, np.ndarray]:
    """The plotted series by entity name under plots/ (gcs.analysis functions; missing inputs: absent)."""
    from gcs.analysis import flocking as fl
    from gcs.analysis import formation as fm
    from gcs.analysis.common import min_distance_series

    out: dict[str, np.ndarray] = {}
    if pos.shape[1] > 1:
        out["min_distance_m"] = min_distance_series(pos)
    leader = world.get("leader_state")
    if leader is not None and np.ndim(leader) == 2 and len(leader) == len(times):
        ve = fl.velocity_error(vel, leader[:, 3:6])
        out["velocity_error_mps/max"] = ve.max(axis=1)
        out["velocity_error_mps/mean"] = ve.mean(axis=1)
    if scene.kind == "flock" and pos.shape[1] > 1:
        out["lambda2"] = fl.lambda2_series(pos, scene.d_max_m)
    if scene.kind == "formation":
        run = {"pos": pos} if scene.offsets_ned_m is None else {"pos": pos, "offsets_ned_m": scene.offsets_ned_m}
        fe = fm.formation_error(run)
        out["formation_error_m/max"] = fe.max(axis=1)
        out["formation_error_m/mean"] = fe.mean(axis=1)
    rp = world.get("rings_passed")
    if rp is not None and np.ndim(rp) == 2 and len(rp) == len(times):
        out["rings_passed/mean"] = np.asarray(rp, float).mean(axis=1)
        out["rings_passed/min"] = np.asarray(rp, float).min(axis=1)
    return out
