"""TruthRecorder: periodic writes off the loop thread, a clear error (and no crash) when the run
directory cannot be written, and a final save that holds every sample."""

from __future__ import annotations

import numpy as np
import pytest

from simulator.recorder import TruthRecorder
from simulator.sim import Simulation


def _fly(rec: TruthRecorder, sim: Simulation, steps: int) -> None:
    for _ in range(steps):
        sim.step()
        rec.sample()


def test_background_writes_then_final_save_holds_every_sample(tmp_path):
    sim = Simulation(2)
    rec = TruthRecorder(sim, tmp_path / "truth.npz", rate_hz=50.0, save_every_s=0.0)  # write at every sample
    _fly(rec, sim, 50)
    assert rec._writer is not None  # periodic writes went to the background thread
    rec.save()
    with np.load(tmp_path / "truth.npz") as z:
        assert z["pos_ned_m"].shape[1:] == (2, 3)
        assert len(z["t_s"]) == len(rec.samples("t_s")) >= 5
        np.testing.assert_array_equal(z["t_s"], rec.samples("t_s"))


def test_blocks_hold_the_same_samples_as_one_stack(tmp_path):
    """Samples are stacked BLOCK at a time (no per-sample array overhead in a long run); the file
    and samples() hold every one of them in order."""
    sim = Simulation(2)
    rec = TruthRecorder(sim, tmp_path / "truth.npz", rate_hz=500.0, save_every_s=1e9)
    rec.BLOCK = 4
    ref = []
    for _ in range(11):
        sim.step()
        rec.sample()
        ref.append(sim.physics.pos_ned_m.copy())
    assert len(rec._blocks["pos_ned_m"]) == 2 and len(rec.series["pos_ned_m"]) == 3
    np.testing.assert_array_equal(rec.samples("pos_ned_m"), np.stack(ref))
    rec.save()
    with np.load(tmp_path / "truth.npz") as z:
        np.testing.assert_array_equal(z["pos_ned_m"], np.stack(ref))


def test_unwritable_run_dir_is_reported_once_and_the_loop_keeps_going(tmp_path, capsys):
    run_dir = tmp_path / "gone"  # never created: every write fails with an OSError, as on a full disk
    sim = Simulation(1)
    rec = TruthRecorder(sim, run_dir / "truth.npz", rate_hz=50.0, save_every_s=0.0)
    for _ in range(5):
        _fly(rec, sim, 10)
        if rec._writer is not None:
            rec._writer.join()
    assert rec.write_errors >= 2
    assert capsys.readouterr().err.count("cannot write") == 1
    with pytest.raises(OSError):
        rec.save()
    assert len(rec.samples("t_s")) >= 5  # what was recorded is still held
