"""Ground-truth recorder: the simulator's own record of a run (truth never leaves it otherwise).

Samples true state and the world's truth at a fixed sim-time rate and streams it to disk, so memory
stays flat however long the run (a 2 h, 20-drone run is 165 MB of samples; the recorder holds one
block of BLOCK samples):
- every BLOCK samples the block is sealed and written as RUN_DIR/truth.parts/part-<k>.npz;
- every save_every_s of wall time the unsealed samples go to part-<k>.tail.npz (a kill loses at
  most that period);
- at a clean exit save() joins the parts into RUN_DIR/truth.npz and removes truth.parts/.
Every file is written to a temporary name and renamed, so whatever kills the simulator (kill -9
included) leaves readable files; read_truth() reads truth.npz, or the parts when the simulator
never got to join them. The parts are written uncompressed, in the loop (a 600-sample block of
50 drones is 3.4 MB: 7 ms on this machine); only the final join compresses. A writer thread, tried
first, starved: a busy Python loop hands the GIL over 5 ms at a time. A write that fails (disk
full, read-only run directory) is reported once on stderr, its blocks are kept and retried at the
next period; the simulator keeps flying.
Arrays: t_s (k,), pos_ned_m (k,n,3), vel_ned_mps (k,n,3), quat_wxyz (k,n,4), armed (k,n), mode (k,n),
crashed (k,n), torque_disturbance_body_Nm (k,n,3) (the true D_i), the attitude controllers' TRUTH_KEYS
telemetry (eso_disturbance_Nm (k,n,3) when the ESO attitude controller runs), and world_<name> for each
array in World.truth() (e.g. world_leader_state (k,9)). The series and their shapes are fixed by the
first sample; a later sample that lacks one or changes its shape is recorded as NaN (0 for integer
and boolean series) and reported once on stderr.
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import time
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from simulator.sim import Simulation

Block = dict[str, np.ndarray]


class TruthRecorder:
    BLOCK = 600  # samples per part file: 60 s of sim time at the default 10 Hz

    def __init__(self, sim: Simulation, path: Path, rate_hz: float = 10.0, save_every_s: float = 5.0) -> None:
        self.sim = sim
        self.path = Path(path)
        self.parts_dir = parts_dir(self.path)
        self.period_s = 1.0 / rate_hz
        self.save_every_s = save_every_s
        self._next_t = 0.0
        self._next_save = time.monotonic() + save_every_s
        self._buf: Block = {}  # the unsealed block: BLOCK rows per series, the first _rows filled
        self._rows = 0
        self._index = 0  # the unsealed block's number
        self._sealed: list[tuple[int, Block]] = []  # sealed blocks not yet on disk
        self._bad_series: set[str] = set()
        self._cleared = False  # a previous run's truth.npz and parts in the same directory removed
        self.write_errors = 0

    def _record(self, values: dict[str, np.ndarray]) -> None:
        if not self._buf:
            self._buf = {k: np.empty((self.BLOCK, *v.shape), v.dtype) for k, v in values.items()}
        row = self._rows
        for k, buf in self._buf.items():
            v = values.get(k)
            if v is not None and v.shape == buf.shape[1:]:
                buf[row] = v
                continue
            buf[row] = np.nan if buf.dtype.kind == "f" else 0
            self._warn_series(k, "missing" if v is None else f"shape {v.shape} instead of {buf.shape[1:]}")
        for k in values.keys() - self._buf.keys():
            self._warn_series(k, "not in the first sample")
        self._rows += 1
        if self._rows == self.BLOCK:
            self._sealed.append((self._index, self._buf))
            self._buf = {k: np.empty_like(b) for k, b in self._buf.items()}
            self._rows, self._index = 0, self._index + 1
            self._next_save = 0.0  # write the sealed block now

    def _warn_series(self, name: str, why: str) -> None:
        if name not in self._bad_series:
            self._bad_series.add(name)
            print(f"sitl: warning: truth series {name!r} at t={self.sim.t_s:.2f} s: {why} (a known series records "
                  "NaN, or 0 if integer, for such samples; a new one is not recorded)", file=sys.stderr, flush=True)

    def samples(self, name: str) -> np.ndarray:
        """The samples of one series still in memory (sealed blocks not yet written, then the unsealed
        rows), stacked (k, ...); what is on disk is read with read_truth."""
        if not self._buf:
            return np.empty(0)
        return np.concatenate([b[name] for _, b in self._sealed] + [self._buf[name][:self._rows]])

    def sample(self) -> None:
        """Call after each physics step; records when the sim-time period has elapsed."""
        sim = self.sim
        if sim.t_s + 1e-9 < self._next_t:
            return
        self._next_t = sim.t_s + self.period_s
        ph, ap = sim.physics, sim.autopilot
        values = {"t_s": np.asarray(sim.t_s, dtype=np.float64), "pos_ned_m": ph.pos_ned_m,
                  "vel_ned_mps": ph.vel_ned_mps, "quat_wxyz": ph.quat_wxyz, "armed": ap.armed, "mode": ap.mode,
                  "crashed": ph.crashed, "torque_disturbance_body_Nm": ph.torque_disturbance_body_Nm}
        for ctrl in ap.att_ctrls.values():  # AttitudeController.TRUTH_KEYS, e.g. the ESO's disturbance estimate
            if ctrl.TRUTH_KEYS:
                tel = ctrl.telemetry()
                values.update({k: np.asarray(tel[k]) for k in ctrl.TRUTH_KEYS})
        values.update({f"world_{k}": np.asarray(v, dtype=float) for k, v in sim.world.truth().items()})
        self._record(values)
        if time.monotonic() >= self._next_save:
            self._next_save = time.monotonic() + self.save_every_s
            try:
                self.flush()
            except OSError as exc:
                self.write_errors += 1
                if self.write_errors == 1:
                    print(f"sitl: error: cannot write {self.parts_dir}: {exc}; still flying, keeping the samples "
                          f"and retrying every {self.save_every_s:g} s", file=sys.stderr, flush=True)

    def flush(self) -> None:
        """Write the sealed blocks (each dropped from memory once on disk), then the unsealed rows as the
        block's tail; raises OSError. Uncompressed, so it costs the loop about 2 ms per MB."""
        if not self._buf:
            return
        if not self._cleared:
            shutil.rmtree(self.parts_dir, ignore_errors=True)
            self.path.unlink(missing_ok=True)
            self._cleared = True
        self.parts_dir.mkdir(exist_ok=True)
        while self._sealed:
            index, block = self._sealed[0]
            write_npz(self.parts_dir / f"part-{index:06d}.npz", block)
            self._sealed.pop(0)
            (self.parts_dir / f"part-{index:06d}.tail.npz").unlink(missing_ok=True)
        if self._rows:
            write_npz(self.parts_dir / f"part-{self._index:06d}.tail.npz",
                      {k: b[:self._rows] for k, b in self._buf.items()})

    def save(self) -> None:
        """At exit: write everything, join the parts into a compressed truth.npz and remove them;
        raises OSError (the parts stay readable by read_truth)."""
        self.flush()
        if not (self._cleared and self.parts_dir.is_dir()):
            return
        parts = [np.load(p, allow_pickle=False) for p in _part_files(self.parts_dir)]
        if not parts:
            return
        try:  # one series in memory at a time, not the whole record twice
            write_npz(self.path, ((k, np.concatenate([z[k] for z in parts])) for k in parts[0].files), compress=True)
        finally:
            for z in parts:
                z.close()
        shutil.rmtree(self.parts_dir, ignore_errors=True)


def parts_dir(truth_path: Path) -> Path:
    """Where the recorder streams the blocks of truth_path (RUN_DIR/truth.parts for RUN_DIR/truth.npz)."""
    return truth_path.with_name(truth_path.name.removesuffix(".npz") + ".parts")


def write_npz(path: Path, arrays: Block | Iterable[tuple[str, np.ndarray]], compress: bool = False) -> None:
    """An .npz written to a temporary name and renamed, so a reader never sees half a file; arrays
    may be a generator of (name, array), written one at a time."""
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED,
                         compresslevel=1 if compress else None) as zf:
        for k, v in arrays.items() if isinstance(arrays, dict) else arrays:
            with zf.open(k + ".npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asarray(v), allow_pickle=False)
    os.replace(tmp, path)


_PART = re.compile(r"part-(\d+)(\.tail)?\.npz")


def _part_files(directory: Path) -> list[Path]:
    """The streamed blocks in order: each block's full part, else its tail (a killed run)."""
    files: dict[int, Path] = {}
    for p in directory.iterdir():
        m = _PART.fullmatch(p.name)
        if m and (int(m[1]) not in files or not m[2]):
            files[int(m[1])] = p
    return [p for _, p in sorted(files.items())]


def read_parts(directory: Path) -> Block:
    """The streamed blocks joined in order (what a killed simulator left)."""
    chunks: dict[str, list[np.ndarray]] = {}
    for p in _part_files(directory):
        with np.load(p, allow_pickle=False) as z:
            for k in z.files:
                chunks.setdefault(k, []).append(z[k])
    return {k: np.concatenate(v) for k, v in chunks.items()}


def read_truth(run_dir: Path) -> Block | None:
    """RUN_DIR's truth record: truth.npz, else the parts a killed simulator left; None if neither."""
    path = Path(run_dir) / "truth.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    parts = parts_dir(path)
    if parts.is_dir() and any(parts.glob("part-*.npz")):
        return read_parts(parts)
    return None
