"""Attitude controllers; importing this package registers all of them (ATT_CTRL ids)."""

from simulator.autopilot.attitude import belbic, eso, pid  # noqa: F401  (ATT_CTRL 1, 2, 0)
from simulator.autopilot.attitude.base import REGISTRY, AttitudeController, make

__all__ = ["REGISTRY", "AttitudeController", "make"]
