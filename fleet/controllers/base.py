"""The pure-controller interface: observation and neighbour table in, setpoint out.

No sockets, no clocks, no globals: the same object runs inside a companion process (MAVLink +
Zenoh) and inside the in-process batch runner. Time comes in as `Observation.t_s`; a law whose
update() cost is a paper figure sets `records_compute_time` and its caller (step_group, below)
times each call into `compute`; what every drone of a swarm computes identically (a leader's plan)
may be kept in `shared`, a dict the caller creates once per swarm it builds and hands to each
instance (nothing is cached at module level). Frames: world NED, body FRD, quaternions wxyz
body->world. Times are simulation seconds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar, final

import numpy as np

G_MPS2 = 9.81


@dataclass(frozen=True)
class VehicleInfo:
    """What a companion learns about its airframe (through the parameter protocol)."""

    mass_kg: float
    max_thrust_N: float  # thrust at thrust_01 = 1 (the autopilot maps thrust_01 linearly)
    g_mps2: float = G_MPS2


@dataclass
class Observation:
    """What the drone's own sensors and telemetry say at sim time t_s (all noisy, never truth)."""

    t_s: float
    drone_id: int
    pos_ned_m: np.ndarray  # (3,)
    vel_ned_mps: np.ndarray  # (3,)
    quat_wxyz: np.ndarray  # (4,)
    omega_body_radps: np.ndarray  # (3,)
    armed: bool = True
    mode: str = "OFFBOARD"
    # world sensors by kind, each absent when nothing was sensed this tick:
    #   "leader":    (9,)  z_i = [q, p, u] of the virtual leader, NED (FOLLOW_TARGET)
    #   "next_ring": (8,)  [cx, cy, cz, qw, qx, qy, qz, radius_m] ring centre NED and orientation
    #                      (ring normal = the ring frame's +x axis rotated to NED) (LANDING_TARGET)
    #   "obstacles": (k,3) closest points of sensed obstacles, NED (OBSTACLE_DISTANCE_3D)
    sensors: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class Neighbour:
    """A neighbour's last delivered bus message (after radio emulation)."""

    drone_id: int
    t_s: float  # sim time at which the neighbour sent it
    pos_ned_m: np.ndarray  # (3,)
    vel_ned_mps: np.ndarray  # (3,)
    block: np.ndarray  # controller-specific float vector (KCF estimate, next ring, slot, ...)
    status: int = 0  # the sender's own state: 0 flying, 1 landed, 2 crashed (swarm_wire/codec.py STATUS_*)

    @property
    def flying(self) -> bool:
        """False for a landed or crashed neighbour: out of consensus terms, still an obstacle."""
        return self.status == 0


def vec_row(a: Any, width: int, exact: bool) -> tuple[np.ndarray, bool]:
    """(the first `width` floats of a Neighbour field, usable); exact: a must hold exactly width values."""
    if type(a) is np.ndarray and a.dtype == np.float64 and a.shape == (width,):
        return a, True
    v = np.asarray(a, dtype=float).ravel()
    if v.size == width or (not exact and v.size > width):
        return v[:width], True
    return np.full(width, np.nan), False


def flying_only(neighbours: Sequence[Neighbour]) -> list[Neighbour]:
    """The neighbours that take part in consensus terms (landed and crashed ones do not)."""
    return [nb for nb in neighbours if nb.status == 0]


@dataclass
class Setpoint:
    """What goes into SET_ATTITUDE_TARGET, plus the acceleration command for logs."""

    quat_wxyz: np.ndarray  # (4,) attitude setpoint
    thrust_01: float  # normalised collective thrust
    body_rates_radps: np.ndarray | None = None  # (3,) feed-forward/rate setpoint, None to ignore
    accel_cmd_ned_mps2: np.ndarray | None = None  # the virtual acceleration u_i, if the law has one


_T = TypeVar("_T")


class _LazyItems(Sequence[_T]):
    """A sequence whose item i is made by `_make(i)` on first access, then the same object every
    time; `untouched` stays True until an item is handed out (so a consumer may read the arrays the
    items would be made from instead)."""

    __slots__ = ("_items", "untouched")

    def __init__(self, n: int) -> None:
        self._items: list[_T | None] = [None] * n
        self.untouched = True

    def _make(self, i: int) -> _T:
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, i: Any) -> Any:
        self.untouched = False
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self._items)))]
        item = self._items[i]
        if item is None:
            item = self._make(range(len(self._items))[i])
        return item

    def __iter__(self) -> Iterator[_T]:
        self.untouched = False
        items = self._items
        for i in range(len(items)):
            item = items[i]
            yield self._make(i) if item is None else item


class ObservationBatch(_LazyItems[Observation]):
    """Every drone's `Observation` of one tick, kept as arrays and built one by one when read.

    Item i is ``Observation(t_s, i, pos[i], vel[i], quat[i], omega[i], armed[i], mode[i],
    sensors(i))`` (row views of the arrays, as a list built from them would hold), made on first
    access and then the same object every time. A batch law may instead read the arrays directly
    (`pos`, `vel`, ...) while `untouched` (no item handed out yet, so nothing can have rebound an
    item's fields); it then computes from the very floats the items would hold.
    `armed` is a bool array, `offboard` a bool array (mode "OFFBOARD", else "OTHER"), `sensors` a
    per-drone list of dicts or a callable i -> dict (called once per item, when it is made).
    """

    __slots__ = ("t_s", "pos", "vel", "quat", "omega", "armed", "offboard", "_sensors", "_flags")

    def __init__(self, t_s: float, pos: np.ndarray, vel: np.ndarray, quat: np.ndarray, omega: np.ndarray,
                 armed: np.ndarray, offboard: np.ndarray, sensors: Any) -> None:
        self.t_s = t_s
        self.pos, self.vel, self.quat, self.omega = pos, vel, quat, omega
        self.armed, self.offboard = armed, offboard
        self._sensors = sensors
        self._flags: tuple[list[bool], list[str]] | None = None
        super().__init__(len(pos))

    def _make(self, i: int) -> Observation:
        if self._flags is None:
            self._flags = (self.armed.tolist(), np.where(self.offboard, "OFFBOARD", "OTHER").tolist())
        s = self._sensors
        o = Observation(self.t_s, i, self.pos[i], self.vel[i], self.quat[i], self.omega[i], self._flags[0][i],
                        self._flags[1][i], s(i) if callable(s) else s[i])
        self._items[i] = o
        return o


class SetpointBatch(_LazyItems[Setpoint]):
    """A group's attitude setpoints as arrays; item b is ``Setpoint(quat[b], float(thrust[b]), None,
    accel[b])`` (row views), made on first access and then the same object every time. A consumer
    may read the arrays instead while `untouched` (no item handed out, so none can have been changed):
    `CommandTable.accept` does."""

    __slots__ = ("quat", "thrust", "accel")

    def __init__(self, quat: np.ndarray, thrust: np.ndarray, accel: np.ndarray | None) -> None:
        self.quat, self.thrust, self.accel = quat, thrust, accel
        super().__init__(len(thrust))

    def _make(self, b: int) -> Setpoint:
        sp = Setpoint(self.quat[b], float(self.thrust[b]), None, None if self.accel is None else self.accel[b])
        self._items[b] = sp
        return sp


@final  # wire_setpoint dispatches on type(sp) is TrajectorySetpoint
@dataclass
class TrajectorySetpoint:
    """What goes into SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED): world-NED position,
    velocity and acceleration, NaN in a component = not controlled (PX4's trajectory_setpoint), and
    a yaw or yaw rate (both NaN: the heading is kept). A controller returns this instead of a
    `Setpoint` to let the autopilot's own position/velocity cascade fly (e.g. `waypoints`)."""

    pos_ned_m: np.ndarray  # (3,)
    vel_ned_mps: np.ndarray  # (3,)
    acc_ned_mps2: np.ndarray  # (3,)
    yaw_rad: float = math.nan
    yaw_rate_radps: float = math.nan
    accel_cmd_ned_mps2: np.ndarray | None = None  # for logs, as Setpoint's (none for a velocity law)

    @staticmethod
    def velocity(vel_ned_mps: np.ndarray, yaw_rad: float = math.nan) -> TrajectorySetpoint:
        """A velocity-only setpoint."""
        nan3 = np.full(3, np.nan)
        return TrajectorySetpoint(nan3, np.asarray(vel_ned_mps, dtype=float), nan3.copy(), float(yaw_rad))


@dataclass
class ComputeTimes:
    """Per-update() wall and thread-CPU times (ns), filled by the caller (step_group)."""

    wall_ns: list[int] = field(default_factory=list)
    cpu_ns: list[int] = field(default_factory=list)

    def clear(self) -> None:
        self.wall_ns.clear()
        self.cpu_ns.clear()


class Controller:
    """Base class. Subclasses set `name` and implement `update`; `block()` is what they publish."""

    name: ClassVar[str] = ""
    block_size: ClassVar[int] = 0
    # False for a law that never reads its neighbour list (e.g. hover with its separation layer
    # off; an instance may override the class's value): the batch runner then need not emulate the
    # radio for it (bus_mode "auto"); the companion still publishes.
    uses_neighbours: bool = True
    # True: the caller times every update() into self.compute (racing's compute-time histogram,
    # formation's replanning stall); the scalar update() is then always the one called
    records_compute_time: ClassVar[bool] = False

    def __init__(self, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo,
                 shared: dict[str, Any] | None = None) -> None:
        self.drone_id = drone_id
        self.n_drones = n_drones
        self.params = params
        self.vehicle = vehicle
        self.shared: dict[str, Any] = {} if shared is None else shared
        self.compute = ComputeTimes()

    def update(self, obs: Observation, neighbours: list[Neighbour]) -> Setpoint | TrajectorySetpoint:
        """One control tick: an attitude `Setpoint`, or a `TrajectorySetpoint` for the autopilot's cascade."""
        raise NotImplementedError

    @classmethod
    def update_batch(cls, ctrls: Sequence[Controller], obs: Sequence[Observation],
                     neighbours: Sequence[list[Neighbour]]) -> Sequence[Setpoint | TrajectorySetpoint]:
        """One tick of many instances of this class at once: ``[c.update(o, nb) ...]`` in order.

        Call it as ``type(c).update_batch(group, ...)`` on a group of controllers of one class
        (e.g. the drones one companion host or the batch runner steps together). Each instance
        keeps its own state; a subclass may override this to compute the group's steps
        vectorised, with results equal to this loop (the scalar ``update`` is the reference).
        The three sequences have one entry per controller, in the same order.
        """
        if not (len(ctrls) == len(obs) == len(neighbours)):
            raise ValueError(f"update_batch: {len(ctrls)} controllers, {len(obs)} observations, "
                             f"{len(neighbours)} neighbour lists")
        return [c.update(o, nb) for c, o, nb in zip(ctrls, obs, neighbours, strict=True)]

    def block(self) -> np.ndarray:
        """Controller-specific state to publish on the bus (float64, length block_size)."""
        return np.zeros(self.block_size)

    def metrics(self) -> dict[str, float]:
        """Per-drone figures for logs and reports (e.g. the KCF error against its own estimate)."""
        return {}

    @classmethod
    def metrics_batch(cls, ctrls: Sequence[Controller]) -> list[dict[str, float]]:
        """``[c.metrics() for c in ctrls]`` for a group of this class; a class may do the array work
        once for the group (kcf does), with the same floats."""
        return [c.metrics() for c in ctrls]


def step_group(cls: type[Controller], ctrls: Sequence[Controller], obs: Sequence[Observation],
               neighbours: Sequence[list[Neighbour]]) -> Sequence[Setpoint | TrajectorySetpoint]:
    """One control tick of a group of controllers of one class (the companion host's, the batch
    runner's and the point-mass loop's call): `cls.update_batch`, or for a class that
    `records_compute_time`, each scalar update() timed (wall and thread CPU) into its `compute`;
    the clocks are read here, never in a controller. Unequal sequences raise ValueError (zip strict)."""
    if not cls.records_compute_time:
        return cls.update_batch(ctrls, obs, neighbours)
    out: list[Setpoint | TrajectorySetpoint] = []
    for c, o, nb in zip(ctrls, obs, neighbours, strict=True):
        w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        out.append(c.update(o, nb))
        c.compute.wall_ns.append(time.perf_counter_ns() - w0)
        c.compute.cpu_ns.append(time.thread_time_ns() - c0)
    return out


REGISTRY: dict[str, type[Controller]] = {}


def register(cls: type[Controller]) -> type[Controller]:
    if not cls.name or cls.name in REGISTRY:
        raise ValueError(f"controller name {cls.name!r} empty or taken")
    REGISTRY[cls.name] = cls
    return cls


def make(name: str, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo,
         shared: dict[str, Any] | None = None) -> Controller:
    """A registered controller; `shared`: one dict per swarm the caller builds (see Controller.shared)."""
    try:
        cls = REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; known: {', '.join(sorted(REGISTRY))}") from None
    return cls(drone_id, n_drones, params, vehicle, shared)

