"""The supervisor <-> host channel (fleet/supervision.py) over a real pipe: READY/FAILED lines arrive
whole however the bytes are split, garbage is counted and never applied, EOF closes the reader; the
settings document is checked; the state-file readers pick the statuses up."""

from __future__ import annotations

import io
import json
import os

import pytest

from fleet.supervision import StatusReader, StatusWriter, host_failed, host_ready, read_settings, ready_in_state


def test_status_lines_over_a_pipe_split_anywhere_and_garbage_counted():
    r, w = os.pipe()
    reader, writer = StatusReader(r), StatusWriter(w)
    assert reader.poll() is False  # nothing written yet: no block, no change
    writer.ready(3)
    os.write(w, b'{"drone": 4, "fai')  # half a line: not applied yet
    assert reader.poll() is True and reader.ready == {3} and reader.failed == {}
    os.write(w, b'led": "heard no truth"}\nnot json\n{"drone": "x", "ready": true}\n{"drone": 5, "ready": 1}\n')
    assert reader.poll() is True
    assert reader.failed == {4: "heard no truth"} and reader.ready == {3}
    assert reader.bad_lines == 3  # garbage, a bad drone id, ready that is not true
    os.close(w)
    assert reader.poll() is False and reader._fd is None  # EOF: closed, later polls are no-ops
    assert reader.poll() is False


def test_writer_without_fd_or_with_a_closed_reader_never_raises():
    StatusWriter(None).ready(1)
    r, w = os.pipe()
    os.close(r)
    writer = StatusWriter(w)
    writer.failed(2, "x")  # EPIPE: the supervisor is gone
    writer.ready(2)
    os.close(w)


def test_settings_document_checked():
    good = ('{"controller": "hover", "controller_params": {}, "n_drones": 2, "seed": 0, '
            '"control_rate_hz": 50.0, "link": {}}')
    assert read_settings(io.StringIO(good))["n_drones"] == 2
    with pytest.raises(ValueError, match="lack"):
        read_settings(io.StringIO('{"controller": "hover"}'))
    with pytest.raises(ValueError, match="not a JSON object"):
        read_settings(io.StringIO("[1, 2]"))
    with pytest.raises(ValueError):
        read_settings(io.StringIO("{truncated"))


def test_state_file_readers():
    state = {"hosts": {"0": {"drones": [0, 1], "ready": [0, 1], "failed": {}},
                       "2": {"drones": [2, 3], "ready": [2], "failed": {"3": "heard no neighbour"}},
                       "4": {"drones": [4]}}}  # a host that has not reported yet
    assert ready_in_state(state) == {0, 1, 2}
    assert host_ready(state["hosts"]["2"]) == {2} and host_failed(state["hosts"]["2"]) == {3: "heard no neighbour"}
    assert host_ready(state["hosts"]["4"]) == set() and host_failed(state["hosts"]["4"]) == {}


def test_resolve_settings_flags_win_over_the_scenario_and_round_trip_as_json():
    from fleet.scenario import find_scenario, load_scenario
    from fleet.supervision import resolve_settings

    sc = load_scenario(find_scenario("flock8"))
    s = resolve_settings(sc, drones=3, seed=7, dropout=0.25, latency_ms=20.0)
    assert (s["controller"], s["n_drones"], s["seed"]) == (sc.controller.name, 3, 7)
    assert s["link"]["p_loss"] == 0.25 and s["link"]["latency_s"] == 0.02
    assert s["link"]["range_m"] == sc.fleet.range_m and s["controller_params"] == dict(sc.controller.params)
    assert read_settings(io.StringIO(json.dumps(s))) == s  # what a host gets on its stdin
    assert resolve_settings(sc, controller="hover")["controller_params"] == {}  # another controller: its defaults
    with pytest.raises(ValueError, match="unknown controller 'hovr'"):
        resolve_settings(None, controller="hovr")
    with pytest.raises(ValueError, match="give --controller"):
        resolve_settings(None)


def test_fleet_drones_are_the_hosts_drones_and_a_broken_file_gives_none():
    from fleet.launcher import fleet_drones

    state = {"hosts": {"0": {"drones": [0, 1, 2]}, "1": {"drones": [4, 3]}}}
    assert fleet_drones(state) == [0, 1, 2, 3, 4]
    assert fleet_drones({}) == [] and fleet_drones({"hosts": {"0": {"drones": ["x"]}}}) == []
    assert fleet_drones({"hosts": []}) == []
