"""Types shared between the autopilot and whatever drives it (the MAVLink adapter, the batch runner).

Frames: world NED, body FRD, quaternions wxyz body->world (see docs/architecture.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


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
    extra: dict[str, tuple[float, ...]]  # controller telemetry, e.g. {"eso_disturbance": (x, y, z)}
