"""Types shared between the autopilot and whatever drives it (the MAVLink adapter, the batch runner).

Frames: world NED, body FRD, quaternions wxyz body->world (see docs/architecture.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any


class MavResult(IntEnum):
    """MAV_RESULT values."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class LandedState(IntEnum):
    """MAV_LANDED_STATE values."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True)
class CommandResult:
    result: MavResult
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.result == MavResult.ACCEPTED


ACCEPTED = CommandResult(MavResult.ACCEPTED)


def denied(reason: str) -> CommandResult:
    return CommandResult(MavResult.DENIED, reason)


def failed(reason: str) -> CommandResult:
    return CommandResult(MavResult.FAILED, reason)


def temporarily_rejected(reason: str) -> CommandResult:
    return CommandResult(MavResult.TEMPORARILY_REJECTED, reason)


# SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK)
IGNORE_ROLL_RATE = 1
IGNORE_PITCH_RATE = 2
IGNORE_YAW_RATE = 4
THRUST_BODY_SET = 32
IGNORE_THRUST = 64
IGNORE_ATTITUDE = 128


@dataclass
class VehicleSnapshot:
    """One drone's state as the autopilot knows it, for the telemetry adapter.

    Positions/velocities are ground truth (NED); the adapter's sensor model adds noise before
    anything leaves the simulator. Times are simulation seconds.
    """

    index: int
    t_s: float
    armed: bool
    mode: int  # FlightMode value
    custom_mode: int  # PX4 encoding for HEARTBEAT
    landed_state: LandedState
    crashed: bool
    pos_ned_m: tuple[float, float, float]
    vel_ned_mps: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    omega_body_radps: tuple[float, float, float]
    specific_force_body_mps2: tuple[float, float, float]
    home_ned_m: tuple[float, float, float]
    thrust_01: float
    battery_voltage_v: float
    battery_current_a: float
    battery_remaining_pct: float
    battery_consumed_mah: float
    setpoint_age_s: float  # age of the last valid offboard setpoint (inf if none)
    prearm_ok: bool
    extra: dict[str, tuple[float, ...]]  # controller telemetry, e.g. {"eso_disturbance_Nm": (x, y, z)}


@dataclass
class SnapshotRows:
    """The telemetry fields of `VehicleSnapshot` for several drones at once, as columns.

    `rows` are drone indices; the (k, 3)/(k, 4) arrays are float64 ground truth, the lists are
    Python scalars (one per row), so payload builders index them without numpy overhead. Built by
    `Autopilot.snapshot_rows` in one vectorised pass (the per-drone `snapshot(i)` stays the
    reference; tests/unit/test_autopilot.py keeps the two equal).
    """

    rows: list[int]
    armed: list[bool]
    mode: list[int]
    custom_mode: list[int]
    landed_state: list[int]
    crashed: list[bool]
    pos_ned_m: Any
    vel_ned_mps: Any
    quat_wxyz: Any
    omega_body_radps: Any
    specific_force_body_mps2: Any
    home_ned_m: Any
    thrust_01: list[float]
    battery_voltage_v: list[float]
    battery_current_a: list[float]
    battery_remaining_pct: list[float]
    battery_consumed_mah: list[float]
    prearm_ok: list[bool]
    # zero-argument callable -> Autopilot.target_rows(rows) (setpoint echoes; computed only when one is due)
    targets: Any = None
    # zero-argument callable -> Autopilot.fence_status_rows(rows) (SYS_STATUS geofence bits; only when one is due)
    fence: Any = None

    @classmethod
    def from_snapshots(cls, snaps: Sequence[VehicleSnapshot]) -> SnapshotRows:
        """Columns from per-drone snapshots (any object with `snapshot(i)` can feed telemetry)."""
        import numpy as np

        def arr(name: str, width: int) -> Any:
            return np.array([getattr(s, name) for s in snaps], dtype=float).reshape(-1, width)

        return cls(
            rows=[s.index for s in snaps], armed=[bool(s.armed) for s in snaps], mode=[int(s.mode) for s in snaps],
            custom_mode=[int(s.custom_mode) for s in snaps], landed_state=[int(s.landed_state) for s in snaps],
            crashed=[bool(s.crashed) for s in snaps], pos_ned_m=arr("pos_ned_m", 3), vel_ned_mps=arr("vel_ned_mps", 3),
            quat_wxyz=arr("quat_wxyz", 4), omega_body_radps=arr("omega_body_radps", 3),
            specific_force_body_mps2=arr("specific_force_body_mps2", 3), home_ned_m=arr("home_ned_m", 3),
            thrust_01=[s.thrust_01 for s in snaps], battery_voltage_v=[s.battery_voltage_v for s in snaps],
            battery_current_a=[s.battery_current_a for s in snaps],
            battery_remaining_pct=[s.battery_remaining_pct for s in snaps],
            battery_consumed_mah=[s.battery_consumed_mah for s in snaps], prearm_ok=[bool(s.prearm_ok) for s in snaps],
        )
