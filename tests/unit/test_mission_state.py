"""Mission state answers (fleet/mission.py host_mission_key) and the host's drone-range log text."""

from __future__ import annotations

import json

import pytest

from fleet.mission import MissionCommand, MissionError, decode_mission_state, encode_mission_state, host_mission_key
from swarm_wire.ids import id_ranges


def test_round_trip_active_and_idle():
    cmd = MissionCommand("abc", "start", mission="consensus", start_t_s=12.5)
    host, active, got = decode_mission_state(encode_mission_state(2, True, cmd))
    assert (host, active, got) == (2, True, cmd)
    assert decode_mission_state(encode_mission_state(0, False, None)) == (0, False, None)
    assert decode_mission_state(encode_mission_state(0, False, cmd))[1:] == (False, cmd)  # stopped: not rejoined
    assert host_mission_key("f", 3) == "swarm/f/host/3/mission"


@pytest.mark.parametrize("payload", [
    b"", b"\xff", b"[]", b'{"v": 2}', b'{"v": 1, "host": "0", "active": true}',
    b'{"v": 1, "host": 0, "active": true, "command": null}',
    b'{"v": 1, "host": 0, "active": 1, "command": null}',
    b'{"v": 1, "host": 0, "active": true, "command": []}',
    json.dumps({"v": 1, "host": 0, "active": True, "command": {"v": 1, "id": "x", "action": "stop"}}).encode(),
    json.dumps({"v": 1, "host": 0, "active": True,
                "command": {"v": 1, "id": "x", "action": "start", "start_t_s": -1}}).encode(),
])
def test_hostile_states_are_mission_errors(payload):
    with pytest.raises(MissionError):
        decode_mission_state(payload)


def test_id_ranges():
    assert id_ranges([3]) == "drone 3"
    assert id_ranges([4, 0, 1, 2, 3]) == "drones 0-4"
    assert id_ranges([0, 1, 2, 5, 7, 8]) == "drones 0-2,5,7-8"
