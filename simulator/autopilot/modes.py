"""Flight modes with PX4's custom-mode encoding, so stock GCS tools name them.

HEARTBEAT.custom_mode = main_mode << 16 | sub_mode << 24 (PX4 px4_custom_mode.h).
"""

from __future__ import annotations

from enum import IntEnum


class MainMode(IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSub(IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class FlightMode(IntEnum):
    """The modes this autopilot flies. Values are internal; use encode()/decode() on the wire."""

    POSCTL = 0  # position hold (PX4 "Position")
    HOLD = 1  # AUTO.LOITER (PX4 "Hold")
    TAKEOFF = 2
    LAND = 3
    RTL = 4
    OFFBOARD = 5
    MISSION = 6  # AUTO.MISSION: flies the uploaded mission (simulator/autopilot/mission.py)


_ENCODING: dict[FlightMode, tuple[int, int]] = {
    FlightMode.POSCTL: (MainMode.POSCTL, 0),
    FlightMode.HOLD: (MainMode.AUTO, AutoSub.LOITER),
    FlightMode.TAKEOFF: (MainMode.AUTO, AutoSub.TAKEOFF),
    FlightMode.LAND: (MainMode.AUTO, AutoSub.LAND),
    FlightMode.RTL: (MainMode.AUTO, AutoSub.RTL),
    FlightMode.OFFBOARD: (MainMode.OFFBOARD, 0),
    FlightMode.MISSION: (MainMode.AUTO, AutoSub.MISSION),
}

MODE_NAMES: dict[str, FlightMode] = {
    "POSCTL": FlightMode.POSCTL,
    "POSITION": FlightMode.POSCTL,
    "HOLD": FlightMode.HOLD,
    "LOITER": FlightMode.HOLD,
    "TAKEOFF": FlightMode.TAKEOFF,
    "LAND": FlightMode.LAND,
    "RTL": FlightMode.RTL,
    "OFFBOARD": FlightMode.OFFBOARD,
    "MISSION": FlightMode.MISSION,
}


def encode(mode: FlightMode) -> int:
    """PX4 custom_mode word for HEARTBEAT."""
    main, sub = _ENCODING[mode]
    return (int(main) << 16) | (int(sub) << 24)


def main_sub(mode: FlightMode) -> tuple[int, int]:
    return _ENCODING[mode]


def decode(main: int, sub: int) -> FlightMode | None:
    """Mode for a (main, sub) pair from DO_SET_MODE/SET_MODE; None when we do not fly it.

    AUTO with sub 0 or READY means HOLD, as PX4 treats it.
    """
    main, sub = int(main), int(sub)
    if main == MainMode.AUTO and sub in (0, AutoSub.READY):
        sub = AutoSub.LOITER
    if main != MainMode.AUTO:
        sub = 0
    for mode, pair in _ENCODING.items():
        if pair == (main, sub):
            return mode
    return None


def decode_custom_mode(custom_mode: int) -> FlightMode | None:
    return decode((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


def name(mode: FlightMode) -> str:
    return mode.name
