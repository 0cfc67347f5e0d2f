"""CPU cost of MAVLink telemetry: N drones at default SR_* rates, one UDP client per drone.

Runs the endpoint in sim time at 250 Hz send_due/poll calls for DURATION sim seconds (as fast as
possible), with one pymavlink-free client socket per drone that drains its datagrams, and reports
process CPU seconds per simulated second (the real-time fraction of one core).

    python bench/bench_telemetry.py [--drones 50] [--seconds 5] [--base-port 25000] [--batch 1400]
    python bench/bench_telemetry.py --world scenarios/flock50.toml --setpoints   # the real autopilot
    ... --tlog DIR (each drone's .tlog, as `sitl run --out` writes) --profile (cProfile, top 30)

--world flies the real Simulation of a world or scenario file (drones armed and taken off, its
sensors read at 10 Hz as `sitl run` does, e.g. the leader's FOLLOW_TARGET) instead of a fake
autopilot, and times only the endpoint's poll + send_due calls (physics excluded).
"""

from __future__ import annotations

import argparse
import cProfile
import math
import pstats
import socket
import time
from collections import deque

from pymavlink.dialects.v20 import ardupilotmega as M

from simulator.autopilot import modes
from simulator.autopilot.api import ACCEPTED, LandedState, VehicleSnapshot
from simulator.autopilot.params import ParamStore
from simulator.mavlink import PARAM_DEFS, MavlinkEndpoints
from simulator.mavlink.framing import Encoder, Parser


class FakeAutopilot:
    """Returns a fresh snapshot per call, like the real autopilot."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.params = [ParamStore(PARAM_DEFS) for _ in range(n)]
        self.events: deque = deque()
        self.t_s = 0.0

    def snapshot(self, i: int) -> VehicleSnapshot:
        t = self.t_s
        return VehicleSnapshot(
            index=i, t_s=t, armed=True, mode=int(modes.FlightMode.OFFBOARD),
            custom_mode=modes.encode(modes.FlightMode.OFFBOARD), landed_state=LandedState.IN_AIR, crashed=False,
            pos_ned_m=(i * 3.0 + math.sin(t), 2.0, -10.0), vel_ned_mps=(math.cos(t), 0.0, 0.0),
            quat_wxyz=(1.0, 0.0, 0.0, 0.0), omega_body_radps=(0.0, 0.0, 0.0),
            specific_force_body_mps2=(0.0, 0.0, -9.81), home_ned_m=(i * 3.0, 0.0, 0.0), thrust_01=0.5,
            battery_voltage_v=16.0, battery_current_a=10.0, battery_remaining_pct=80.0,
            battery_consumed_mah=100.0, setpoint_age_s=0.02, prearm_ok=True, extra={},
        )

    def set_attitude_target(self, i, t_s, type_mask, q, rates, thrust):
        return ACCEPTED

    def set_param(self, i, name, value):
        return ACCEPTED


def main() -> None:
    ap_ = argparse.ArgumentParser()
    ap_.add_argument("--drones", type=int, default=50)
    ap_.add_argument("--seconds", type=float, default=5.0)
    ap_.add_argument("--base-port", type=int, default=25000)
    ap_.add_argument("--batch", type=int, default=1400, help="max datagram bytes (0 = one frame each)")
    ap_.add_argument("--rate", type=float, default=250.0, help="send_due/poll calls per sim second")
    ap_.add_argument("--setpoints", action="store_true", help="clients also send SET_ATTITUDE_TARGET at 50 Hz")
    ap_.add_argument("--world", default=None, help="world/scenario file: fly the real simulator's autopilot")
    ap_.add_argument("--tlog", default=None, help="directory: write each drone's .tlog, as `sitl run --out` does")
    ap_.add_argument("--profile", action="store_true", help="cProfile the timed part: top 30 by tottime")
    a = ap_.parse_args()
    n = a.drones
    sim = None
    if a.world:
        from simulator.sim import Simulation
        from simulator.worlds.registry import load_world, make_world, wind_config

        given = load_world(a.world)
        sim = Simulation(n, make_world(given.config, n, 0, given.source), seed=0, extra_param_defs=PARAM_DEFS,
                         wind=wind_config(given.config))
        for i in range(n):
            sim.autopilot.arm(i)
            sim.autopilot.takeoff(i, 5.0)
        ap = sim.autopilot
    else:
        ap = FakeAutopilot(n)
    ep = MavlinkEndpoints(ap, base_port=a.base_port, max_datagram_bytes=a.batch, tlog_dir=a.tlog)
    prof = cProfile.Profile() if a.profile else None
    clients = []
    encs = []
    try:
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setblocking(False)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind(("127.0.0.1", 0))
            enc = Encoder(Parser(None, 200 + (i % 50), 191))
            s.sendto(enc.pack(M.MAVLink_heartbeat_message, (0, 6, 8, 0, 0, 3)), ("127.0.0.1", a.base_port + i))
            clients.append(s)
            encs.append(enc)
        ep.poll(0.0)
        dt = 1.0 / a.rate
        steps = int(a.seconds * a.rate)
        rx_bytes = 0
        rx_dgrams = 0
        client_cpu = 0.0
        sensors: dict = {}
        c0 = time.process_time()
        w0 = time.perf_counter()
        warm = int(0.5 * a.rate)  # the first 0.5 sim s warm up (numba kernels load from the cache) and are not timed
        for k in range(-warm, steps):
            if k == 0:
                rx_bytes = rx_dgrams = 0
                client_cpu = 0.0
                frames0 = sum(ep.counters(i)["tx_frames"] for i in range(n))
                c0 = time.process_time()
                w0 = time.perf_counter()
                if prof is not None:
                    prof.enable()
            if sim is not None:  # physics and world sensors are not the endpoint's: timed and subtracted
                cc = time.process_time()
                while sim.t_s < (k + warm) * dt - 1e-9:
                    sim.step()
                if k % int(a.rate / 10) == 0:
                    sensors = sim.sensors()
                client_cpu += time.process_time() - cc
                t = sim.t_s
            else:
                t = (k + warm) * dt
                ap.t_s = t
            ep.poll(t)
            ep.send_due(t, sensors)
            # drain client sockets (its CPU time is measured and subtracted: it is not the simulator's)
            cc = time.process_time()
            for i, s in enumerate(clients):
                if a.setpoints and k % int(a.rate / 50) == 0:
                    s.sendto(encs[i].pack(M.MAVLink_set_attitude_target_message,
                                          (int(t * 1000), 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, i + 1, 1, 7)),
                             ("127.0.0.1", a.base_port + i))
                while True:
                    try:
                        data = s.recv(65535)
                    except BlockingIOError:
                        break
                    rx_bytes += len(data)
                    rx_dgrams += 1
            client_cpu += time.process_time() - cc
        cpu = time.process_time() - c0 - client_cpu
        if prof is not None:
            prof.disable()
        wall = time.perf_counter() - w0
        frames = sum(ep.counters(i)["tx_frames"] for i in range(n)) - frames0
        print(f"drones={n} sim_s={a.seconds} batch={a.batch} rate={a.rate}Hz setpoints={a.setpoints}")
        print(f"frames sent={frames} ({frames / a.seconds:.0f}/s), datagrams received={rx_dgrams}, "
              f"bytes={rx_bytes / a.seconds / 1e6:.2f} MB/s")
        print(f"endpoint CPU per sim second = {cpu / a.seconds * 100:.1f}% of one core "
              f"(client drain{' and physics' if sim else ''} excluded: {client_cpu / a.seconds * 100:.1f}%), "
              f"wall {wall:.2f}s")
        if prof is not None:
            pstats.Stats(prof).sort_stats("tottime").print_stats(30)
    finally:
        for s in clients:
            s.close()
        ep.close()


if __name__ == "__main__":
    main()
