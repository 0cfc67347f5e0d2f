"""Per-function CPU split of a Python process, by thread CPU time (a benchmark aid, not a test).

py-spy samples wall time of a runnable thread, so on a loaded 2-core machine a process waiting in
the run queue is counted where it waits. This times named methods with `time.thread_time()`
(CPU of the calling thread only) instead. Put this directory first on PYTHONPATH and set
SWARM_CPU_SPLIT to an output path prefix; every Python process started with that environment
writes PREFIX.<pid> at exit (inclusive CPU % of one core per function, calls per second, us per
call), counting from SWARM_CPU_SPLIT_AFTER_S (default 12) seconds after it started:

  PYTHONPATH=bench/cpu_split SWARM_CPU_SPLIT=/tmp/split SWARM_ZENOH_BASE_PORT=9000 \\
      python bench/bench_sim_tick.py realtime --drones 50 --seconds 20 --reps 1 --base-port 15500
  cat $(ls -S /tmp/split.* | head -1)     # the simulator's file (the largest)

Each timed call costs ~1 us more (two clock reads), so functions called thousands of times a
second read high; the process total on the first line is not affected by what is listed.
"""

import os

if os.environ.get("SWARM_CPU_SPLIT"):
    import atexit
    import builtins
    import collections
    import sys
    import time

    _TIMED = [  # (module, class or None for a module function, name)
        ("simulator.runner", "SitlRunner", "_advance"),
        ("simulator.runner", "SitlRunner", "_after_step"),
        ("simulator.runner", "SitlRunner", "_send_telemetry"),
        ("simulator.runner", "SitlRunner", "_io"),
        ("simulator.runner", "SitlRunner", "_clock_io"),
        ("simulator.sim", "Simulation", "step"),
        ("simulator.sim", "Simulation", "sensors"),
        ("simulator.sim", "Simulation", "_check_drone_collisions"),
        ("simulator.physics.rigid_body", "QuadPhysics", "step"),
        ("simulator.autopilot.autopilot", "Autopilot", "control"),
        ("simulator.autopilot.autopilot", "Autopilot", "_mode_logic"),
        ("simulator.autopilot.autopilot", "Autopilot", "snapshot_rows"),
        ("simulator.autopilot.autopilot", "Autopilot", "set_attitude_targets"),
        ("simulator.worlds.leader", "LeaderWorld", "step"),
        ("simulator.mavlink.endpoint", "MavlinkEndpoints", "send_due"),
        ("simulator.mavlink.endpoint", "MavlinkEndpoints", "_send_streams"),
        ("simulator.mavlink.endpoint", "MavlinkEndpoints", "_batch"),
        ("simulator.mavlink.endpoint", "MavlinkEndpoints", "_flush_all"),
        ("simulator.mavlink.endpoint", "MavlinkEndpoints", "poll"),
        ("simulator.mavlink.endpoint", "MavlinkEndpoints", "_on_datagram"),
        ("simulator.mavlink.endpoint", "MavlinkEndpoints", "_apply_setpoints"),
        ("simulator.mavlink.endpoint", None, "frame_many"),
        ("simulator.mavlink.framing", "PayloadPacker", "pack"),
        ("simulator.mavlink.telemetry", "StateBatch", "__init__"),
        ("simulator.mavlink.mission_protocol", "MissionService", "send_due"),
        ("simulator.mavlink.mission_protocol", "MissionService", "poll"),
        ("simulator.mavlink.tlog", "TlogWriter", "stamp"),
        ("simulator.mavlink.tlog", "TlogWriter", "write_records"),
        ("simulator.sensors.noise", "SensorModel", "measure"),
        ("simulator.recorder", "TruthRecorder", "sample"),
        ("swarm_wire.truth", "TruthPublisher", "publish"),
    ]
    _cpu: collections.Counter = collections.Counter()
    _calls: collections.Counter = collections.Counter()
    _start = [time.monotonic() + float(os.environ.get("SWARM_CPU_SPLIT_AFTER_S", "12")), 0.0, False]
    _done: set = set()

    def _wrap(f, label):
        def timed(*a, **k):
            t = time.thread_time()
            try:
                return f(*a, **k)
            finally:
                if _start[2]:
                    _cpu[label] += time.thread_time() - t
                    _calls[label] += 1
                elif time.monotonic() >= _start[0]:  # the measured window starts: a clean slate
                    _start[0], _start[1], _start[2] = time.monotonic(), time.process_time(), True
        return timed

    def _install() -> None:
        for spec in _TIMED:
            mod, cls, name = spec
            if spec in _done or mod not in sys.modules:
                continue
            owner = sys.modules[mod] if cls is None else getattr(sys.modules[mod], cls, None)
            f = getattr(owner, name, None) if owner is not None else None
            if f is None:
                continue
            setattr(owner, name, _wrap(f, f"{cls or mod.rsplit('.', 1)[-1]}.{name}"))
            _done.add(spec)

    _import = builtins.__import__

    def _importing(*a, **k):
        m = _import(*a, **k)
        if len(_done) < len(_TIMED):
            _install()
        return m

    builtins.__import__ = _importing

    @atexit.register
    def _report() -> None:
        if not _start[2]:
            return
        wall = time.monotonic() - _start[0]
        with open(f"{os.environ['SWARM_CPU_SPLIT']}.{os.getpid()}", "w") as fh:
            fh.write(f"process {' '.join(sys.argv[:3])}: {100 * (time.process_time() - _start[1]) / wall:.1f} % "
                     f"of a core over {wall:.1f} s\n")
            for k, v in sorted(_cpu.items(), key=lambda x: -x[1]):
                fh.write(f"{k:36s} {100 * v / wall:6.2f} %  {_calls[k] / wall:8.1f}/s  {1e6 * v / _calls[k]:8.1f} us\n")
