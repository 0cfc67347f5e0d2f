"""The MAVLink adapter: one UDP endpoint per drone over the autopilot API (docs/mavlink.md).

`PARAM_DEFS` = SR_* stream rates + SENS_* sensor noise; merge them into each drone's ParamStore.
"""

from simulator.mavlink.endpoint import ALLOW_UNSIGNED, COUNTER_KEYS, MavlinkEndpoints
from simulator.mavlink.mission_protocol import PARAM_DEFS as MISSION_PARAM_DEFS
from simulator.mavlink.telemetry import SR_PARAM_DEFS, STREAMS
from simulator.sensors.noise import SENS_PARAM_DEFS

PARAM_DEFS = [*SR_PARAM_DEFS, *SENS_PARAM_DEFS, *MISSION_PARAM_DEFS]

__all__ = [
    "ALLOW_UNSIGNED", "COUNTER_KEYS", "MavlinkEndpoints", "PARAM_DEFS", "SENS_PARAM_DEFS", "SR_PARAM_DEFS",
    "STREAMS",
]
