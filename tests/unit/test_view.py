"""gcs view (issue 15): the view stream codec, link and class logic, and run.rrd read back with Rerun's own reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs.view.live import delivered_pairs, kind_of_world
from gcs.view.rrd import CLASS_CRASHED, CLASS_LANDED, drone_classes, trail_strips
from simulator.view_stream import ViewFrame, decode_view, encode_view


def _frame(n: int = 3) -> ViewFrame:
    rng = np.random.default_rng(1)
    return ViewFrame(12.34, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)),
                     np.array([5, 1, 3][:n], dtype=np.uint8), np.array([1, 1, 0][:n], bool),
                     np.array([0, 1, 0][:n], bool),
                     {"leader_state": np.arange(9.0), "next_ring": np.array([0.0, 2.0, 1.0][:n])})


def test_view_codec_round_trip() -> None:
    f = _frame()
    g, why = decode_view(encode_view(f))
    assert why is None and g is not None
    assert g.t_s == f.t_s
    np.testing.assert_allclose(g.pos_ned_m, f.pos_ned_m, rtol=1e-6)  # float32 on the wire
    np.testing.assert_array_equal(g.mode, f.mode)
    np.testing.assert_array_equal(g.crashed, f.crashed)
    np.testing.assert_array_equal(g.armed, f.armed)
    assert set(g.world) == {"leader_state", "next_ring"}
    np.testing.assert_array_equal(g.world["leader_state"], np.arange(9.0))


def test_view_codec_rejects_garbage() -> None:
    buf = encode_view(_frame())
    assert decode_view(b"")[1] == "truncated"
    assert decode_view(b"X" + buf[1:])[1] == "bad_magic"
    assert decode_view(buf[:1] + b"\x09" + buf[2:])[1] == "bad_version"
    assert decode_view(buf[:40])[1] == "truncated"
    assert decode_view(buf + b"\0")[1] in ("bad_length", "bad_world")
    bad = _frame()
    bad.pos_ned_m[0, 0] = np.nan
    assert decode_view(encode_view(bad))[1] == "non_finite"
    for cut in range(len(buf)):  # never raises on any prefix
        assert decode_view(buf[:cut])[0] is None


def test_classes_links_kind_and_trails() -> None:
    pos = np.array([[[0, 0, -10.0], [0, 0, -0.05], [0, 0, -10.0], [0, 0, -10.0]]])
    cls = drone_classes(pos, np.array([[5, 5, 1, 5]]), np.array([[1, 1, 1, 0]], bool), np.array([[0, 0, 1, 0]], bool))
    assert cls.tolist() == [[5, CLASS_LANDED, CLASS_CRASHED, CLASS_LANDED]]
    prev = np.zeros((3, 3), int)
    cur = prev.copy()
    cur[0, 2] = 4  # drone 0's messages reached drone 2
    assert delivered_pairs(prev, cur).tolist() == [[0, 2]]
    assert delivered_pairs(None, cur).shape == (0, 2)
    assert kind_of_world({"leader_state": 0}) == "flock" and kind_of_world({"next_ring": 0}) == "race"
    t = np.arange(0.0, 10.0, 0.1)
    p = np.zeros((t.size, 2, 3))
    p[:, :, 0] = t[:, None]
    strips = trail_strips(t, p, 8.0)
    assert len(strips) == 2 and strips[0][-1, 0] == pytest.approx(8.0) and strips[0][0, 0] >= 3.0 - 1e-9


def _run_dir(d: Path, n: int = 4) -> Path:
    """A small SITL-layout run (truth.npz with attitude, modes and a crash; a collision; companions' KCF)."""
    t = np.round(np.arange(0.0, 12.0, 0.1), 3)
    k = t.size
    leader = np.zeros((k, 9))
    leader[:, 3] = 2.0
    leader[:, 0] = 2.0 * t
    leader[:, 2] = -10.0
    offs = np.array([[0.0, 0, 0], [5, 0, 0], [0, 5, 0], [5, 5, 0]])[:n]
    pos = leader[:, None, :3] + offs[None]
    vel = np.broadcast_to(leader[:, None, 3:6], pos.shape).copy()
    mode = np.full((k, n), 5, np.uint8)
    crashed = np.zeros((k, n), bool)
    crashed[t >= 9.0, 3] = True
    np.savez(d / "truth.npz", t_s=t, pos_ned_m=pos, vel_ned_mps=vel, quat_wxyz=np.tile([1.0, 0, 0, 0], (k, n, 1)),
             mode=mode, armed=np.ones((k, n), bool), crashed=crashed, world_leader_state=leader)
    ev = [{"t_s": 9.0, "kind": "drone", "drone": 3, "other": 2, "detail": "", "speed_mps": 2.5}]
    (d / "sim_metrics.json").write_text(json.dumps({"collisions": 1, "crashed": 1, "collision_events": ev,
                                                    "world": {}}))
    (d / "run.json").write_text(json.dumps({"scenario": "flock8", "mission_start_t_s": 2.0}))
    comp = d / "companions"
    comp.mkdir()
    for i in range(n):
        with (comp / f"drone_{i}.jsonl").open("w") as fh:
            for j, tt in enumerate(t):
                q = leader[j, :3] + 0.5
                m = {"kcf_initialised": 1.0, "kcf_q_hat_n_m": q[0], "kcf_q_hat_e_m": q[1], "kcf_q_hat_d_m": q[2]}
                fh.write(json.dumps({"t_s": float(tt), "mission": bool(tt >= 2.0), "metrics": m}) + "\n")
    return d


def test_run_rrd_read_back(tmp_path: Path) -> None:
    """run.rrd of a recorded run, read with Rerun's own reader: entities, and sim time = the truth's range."""
    rr = pytest.importorskip("rerun", reason="rerun-sdk not installed (pip install -e .[view])")
    from gcs.view.replay import write_rrd

    d = _run_dir(tmp_path)
    path = write_rrd(d)
    assert path == d / "run.rrd"
    reader = rr.chunk.RrdReader(path)
    assert [s.application_id for s in reader.recordings()] == ["swarm-sitl"]
    rows: dict[str, int] = {}  # rows on the sim_time timeline (static rows: 0)
    t_lo, t_hi = {}, {}
    for chunk in reader.stream():
        rows.setdefault(chunk.entity_path, 0)
        if "sim_time" in chunk.timeline_names:
            rows[chunk.entity_path] += chunk.num_rows
            col = chunk.to_record_batch().column("sim_time").to_pylist()
            secs = [c.total_seconds() for c in col]
            t_lo[chunk.entity_path] = min(secs + [t_lo.get(chunk.entity_path, np.inf)])
            t_hi[chunk.entity_path] = max(secs + [t_hi.get(chunk.entity_path, -np.inf)])
    for e in ("/world", "/world/drones/bodies", "/world/drones/heading", "/world/drones/trails", "/world/leader",
              "/world/leader_estimate", "/world/collisions", "/events", "/plots/min_distance_m",
              "/plots/velocity_error_mps/max", "/plots/lambda2"):
        assert e in rows, (e, sorted(rows))
    assert rows["/world/drones/bodies"] == 120  # one row (4 instances) per truth sample
    assert t_lo["/world/drones/bodies"] == pytest.approx(0.0) and t_hi["/world/drones/bodies"] == pytest.approx(11.9)
    assert t_lo["/world/collisions"] == pytest.approx(9.0)
    assert t_lo["/world/leader_estimate"] == pytest.approx(2.0)  # the mission window of the companions' records
    # the report writes the same file beside its figures
    from gcs.report import write_report

    (d / "run.rrd").unlink()
    m = write_report(d)
    assert m.get("view_file") == "run.rrd" and (d / "run.rrd").stat().st_size > 10_000


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="no CFS autogroups on this kernel")
def test_viewer_runs_at_background_priority_without_touching_a_shared_session() -> None:
    import os
    import subprocess
    import sys

    from gcs.view.live import background_priority

    sleep = [sys.executable, "-c", "import time; time.sleep(30)"]
    leader, member = subprocess.Popen(sleep, start_new_session=True), subprocess.Popen(sleep)
    try:
        mine = Path("/proc/self/autogroup").read_text()
        background_priority(leader.pid)
        background_priority(member.pid)
        assert os.getpriority(os.PRIO_PROCESS, leader.pid) == 19 == os.getpriority(os.PRIO_PROCESS, member.pid)
        assert Path(f"/proc/{leader.pid}/autogroup").read_text().split()[-1] == "19"
        assert Path("/proc/self/autogroup").read_text() == mine  # the shared session keeps its share
    finally:
        for p in (leader, member):
            p.kill()
            p.wait()


def test_scene_from_the_document_on_stdin_equals_the_file_s(monkeypatch: pytest.MonkeyPatch) -> None:
    """`gcs demo --view` starts `gcs view --scenario -` with its resolved scenario on stdin: the same rings."""
    import io

    from fleet.scenario import find_scenario, load_scenario
    from gcs.view.scene import load_scene_scenario, scene_from_scenario

    path = find_scenario("race3")
    from_file = scene_from_scenario(*load_scene_scenario(str(path))[:1], 3)
    monkeypatch.setattr("sys.stdin", io.StringIO(json.dumps(load_scenario(path).document())))
    sc, notes = load_scene_scenario("-")
    from_stdin = scene_from_scenario(sc, 3, notes=notes)
    assert from_stdin.kind == "race" and from_stdin.notes == () and from_stdin.ring_centres_ned_m is not None
    np.testing.assert_array_equal(from_stdin.ring_centres_ned_m, from_file.ring_centres_ned_m)
    monkeypatch.setattr("sys.stdin", io.StringIO("not json"))
    sc, notes = load_scene_scenario("-")
    assert sc is None and "not a JSON document" in notes[0]
