"""Ground-truth recorder: the simulator's own record of a run (truth never leaves it otherwise).

Samples true state and the world's truth at a fixed sim-time rate and writes RUN_DIR/truth.npz
atomically (temp file + rename), periodically and at exit, so a crash loses at most one period.
The periodic writes run in a background thread: compressing a long 50-drone record takes about a
second, which in the loop stalled real-time runs (setpoint age spikes) and lockstep ticks alike.
A write that fails (disk full, read-only run directory) is reported once on stderr and retried at
the next period; the simulator keeps flying.
Arrays: t_s (k,), pos_ned_m (k,n,3), vel_ned_mps (k,n,3), quat_wxyz (k,n,4), armed (k,n), mode (k,n),
crashed (k,n), torque_disturbance_body_Nm (k,n,3) (the true D_i), the attitude controllers' TRUTH_KEYS
telemetry (eso_disturbance_Nm (k,n,3) when the ESO attitude controller runs), and world_<name> for each
array in World.truth() (e.g. world_leader_state (k,9)).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from simulator.sim import Simulation


class TruthRecorder:
    def __init__(self, sim: Simulation, path: Path, rate_hz: float = 10.0, save_every_s: float = 5.0) -> None:
        self.sim = sim
        self.path = Path(path)
        self.period_s = 1.0 / rate_hz
        self.save_every_s = save_every_s
        self._next_t = 0.0
        self._next_save = time.monotonic() + save_every_s
        self.series: dict[str, list[np.ndarray]] = {}  # the samples not yet stacked into a block
        self._blocks: dict[str, list[np.ndarray]] = {}  # BLOCK samples each, stacked (no per-sample overhead)
        self._ragged: set[str] = set()  # world truth whose samples differ in shape: kept per sample
        self.write_errors = 0
        self._writer: threading.Thread | None = None

    BLOCK = 256

    def _add(self, name: str, value: np.ndarray | np.generic) -> None:
        pending = self.series.setdefault(name, [])
        pending.append(np.array(value, copy=True))
        if len(pending) >= self.BLOCK and name not in self._ragged:
            try:
                block = np.stack(pending)
            except ValueError:
                self._ragged.add(name)
                return
            self._blocks.setdefault(name, []).append(block)
            pending.clear()

    def samples(self, name: str) -> np.ndarray:
        """Every sample of one series so far, stacked (k, ...)."""
        return self._stack(self._blocks.get(name, []), self.series.get(name, []))

    @staticmethod
    def _stack(blocks: list[np.ndarray], pending: list[np.ndarray]) -> np.ndarray:
        try:
            return np.concatenate(blocks + [np.stack(pending)]) if pending else np.concatenate(blocks)
        except ValueError:  # ragged world truth (e.g. sets of sensed obstacles): keep as object array
            return np.array([row for b in blocks for row in b] + pending, dtype=object)

    def sample(self) -> None:
        """Call after each physics step; records when the sim-time period has elapsed."""
        sim = self.sim
        if sim.t_s + 1e-9 < self._next_t:
            return
        self._next_t = sim.t_s + self.period_s
        ph, ap = sim.physics, sim.autopilot
        self._add("t_s", np.float64(sim.t_s))
        self._add("pos_ned_m", ph.pos_ned_m)
        self._add("vel_ned_mps", ph.vel_ned_mps)
        self._add("quat_wxyz", ph.quat_wxyz)
        self._add("armed", ap.armed)
        self._add("mode", ap.mode)
        self._add("crashed", ph.crashed)
        self._add("torque_disturbance_body_Nm", ph.torque_disturbance_body_Nm)
        for ctrl in ap.att_ctrls.values():  # AttitudeController.TRUTH_KEYS, e.g. the ESO's disturbance estimate
            if ctrl.TRUTH_KEYS:
                tel = ctrl.telemetry()
                for k in ctrl.TRUTH_KEYS:
                    self._add(k, tel[k])
        for k, v in sim.world.truth().items():
            self._add(f"world_{k}", np.asarray(v, dtype=float))
        if time.monotonic() >= self._next_save:
            self._next_save = time.monotonic() + self.save_every_s
            self.save_in_background()

    def _snapshot(self) -> dict[str, tuple[list[np.ndarray], list[np.ndarray]]]:
        # (blocks, pending samples) per series; the arrays themselves are never modified
        return {k: (list(self._blocks.get(k, [])), list(v)) for k, v in self.series.items()}

    def save_in_background(self) -> None:
        """Write what is recorded so far in a thread; skipped while the previous write still runs."""
        if self._writer is not None and self._writer.is_alive():
            return
        self._writer = threading.Thread(target=self._write_reporting, args=(self._snapshot(),), daemon=True,
                                        name="truth-writer")
        self._writer.start()

    def save(self) -> None:
        """Write everything now (at exit), after any background write; raises OSError on failure."""
        if self._writer is not None:
            self._writer.join()
        self._write(self._snapshot())

    def _write_reporting(self, series: dict[str, tuple[list[np.ndarray], list[np.ndarray]]]) -> None:
        try:
            self._write(series)
        except OSError as exc:
            self.write_errors += 1
            if self.write_errors == 1:
                print(f"sitl: error: cannot write {self.path}: {exc}; still flying, retrying every "
                      f"{self.save_every_s:g} s", file=sys.stderr, flush=True)

    def _write(self, series: dict[str, tuple[list[np.ndarray], list[np.ndarray]]]) -> None:
        if not series:
            return
        arrays = {k: self._stack(blocks, pending) for k, (blocks, pending) in series.items()}
        tmp = self.path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]  # stub's allow_pickle
        os.replace(tmp, self.path)
