"""TruthRecorder: the record streams to disk block by block (memory stays flat), a killed simulator's
parts read back in order, a clear error (and no crash, no lost sample) when the run directory cannot
be written, and a final save that joins every sample into truth.npz."""

from __future__ import annotations

import numpy as np
import pytest

from simulator.recorder import TruthRecorder, read_truth
from simulator.sim import Simulation


def _fly(rec: TruthRecorder, sim: Simulation, steps: int, ref: list[np.ndarray] | None = None) -> None:
    for _ in range(steps):
        sim.step()
        rec.sample()
        if ref is not None:
            ref.append(sim.physics.pos_ned_m.copy())


def _recorder(tmp_path, n: int = 2, block: int = 4, save_every_s: float = 1e9) -> tuple[TruthRecorder, Simulation]:
    sim = Simulation(n)
    rec = TruthRecorder(sim, tmp_path / "truth.npz", rate_hz=500.0, save_every_s=save_every_s)  # a sample per step
    rec.BLOCK = block
    return rec, sim


def test_sealed_blocks_go_to_disk_and_leave_memory(tmp_path):
    rec, sim = _recorder(tmp_path)
    ref: list[np.ndarray] = []
    _fly(rec, sim, 10, ref)
    parts = sorted(p.name for p in (tmp_path / "truth.parts").iterdir())
    assert parts == ["part-000000.npz", "part-000001.npz"]  # 10 samples: two blocks of 4 sealed, 2 unsealed
    assert rec._sealed == [] and len(rec.samples("t_s")) == 2  # memory holds only the unsealed rows
    assert not (tmp_path / "truth.npz").exists()
    rec.save()
    assert not (tmp_path / "truth.parts").exists()
    with np.load(tmp_path / "truth.npz") as z:
        np.testing.assert_array_equal(z["pos_ned_m"], np.stack(ref))
        assert z["t_s"].shape == (10,) and np.all(np.diff(z["t_s"]) > 0)
        assert z["mode"].shape == (10, 2) and z["armed"].dtype == bool


def test_a_killed_run_reads_back_from_its_parts_and_tail(tmp_path):
    """No save() (kill -9): read_truth joins the sealed parts and the last tail, each sample once."""
    rec, sim = _recorder(tmp_path, save_every_s=0.0)  # the tail is rewritten at every sample
    ref: list[np.ndarray] = []
    _fly(rec, sim, 11, ref)
    names = sorted(p.name for p in (tmp_path / "truth.parts").iterdir())
    assert names == ["part-000000.npz", "part-000001.npz", "part-000002.tail.npz"]
    truth = read_truth(tmp_path)
    assert truth is not None
    np.testing.assert_array_equal(truth["pos_ned_m"], np.stack(ref))
    assert len(truth["t_s"]) == 11


def test_a_tail_left_beside_its_sealed_part_is_not_read_twice(tmp_path):
    """A kill between writing part k and removing tail k: the part wins."""
    rec, sim = _recorder(tmp_path, save_every_s=0.0)
    _fly(rec, sim, 3)
    tail = tmp_path / "truth.parts" / "part-000000.tail.npz"
    stale = tail.read_bytes()
    _fly(rec, sim, 1)  # seals block 0
    tail.write_bytes(stale)
    truth = read_truth(tmp_path)
    assert truth is not None and len(truth["t_s"]) == 4


def test_a_previous_runs_files_are_replaced(tmp_path):
    np.savez(tmp_path / "truth.npz", t_s=np.arange(100.0))
    rec, sim = _recorder(tmp_path, save_every_s=0.0)
    _fly(rec, sim, 2)
    truth = read_truth(tmp_path)
    assert truth is not None and len(truth["t_s"]) == 2


def test_a_series_that_changes_shape_is_recorded_as_nan_and_reported_once(tmp_path, capsys):
    rec, sim = _recorder(tmp_path)
    size = [3]
    sim.world.truth = lambda: {"blob": np.ones(size[0])}  # type: ignore[method-assign]
    _fly(rec, sim, 2)
    size[0] = 5
    _fly(rec, sim, 3)
    rec.save()
    with np.load(tmp_path / "truth.npz") as z:
        assert z["world_blob"].shape == (5, 3)
        assert np.all(z["world_blob"][:2] == 1.0) and np.all(np.isnan(z["world_blob"][2:]))
    assert capsys.readouterr().err.count("world_blob") == 1


def test_unwritable_run_dir_is_reported_once_and_nothing_is_lost(tmp_path, capsys):
    run_dir = tmp_path / "gone"  # never created: every write fails with an OSError, as on a full disk
    rec, sim = _recorder(run_dir, n=1, save_every_s=0.0)
    _fly(rec, sim, 15)
    assert rec.write_errors >= 2
    assert capsys.readouterr().err.count("cannot write") == 1
    with pytest.raises(OSError):
        rec.save()
    assert len(rec.samples("t_s")) == 15  # every sealed block and the unsealed rows are still held
    run_dir.mkdir()  # the disk has room again: the held blocks are written, nothing missing
    rec.save()
    with np.load(run_dir / "truth.npz") as z:
        assert len(z["t_s"]) == 15 and np.all(np.diff(z["t_s"]) > 0)
