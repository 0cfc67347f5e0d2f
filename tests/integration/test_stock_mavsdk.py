"""A stock MAVSDK client (the `mavsdk` wheel's native binding, synchronous API) flies one real `sitl run`
the way its examples fly PX4 SITL: Mission + Geofence plugins from the ground (upload, download, arm,
start_mission, mission_progress to the end), then Offboard (set_velocity_ned + start, set_position_ned,
stop) and Action (goto_location, land). One simulator for the module, twice real time; the tests run in
order and each leaves the drone where the next one starts.

Default parameters: MAVSDK's Offboard.start() switches mode right after the first setpoint, which
PX4 accepts (it only needs a recent setpoint) and so do we (COM_OF_STRM_T = 0, docs/mavlink.md
"Stock clients").
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from types import SimpleNamespace

import pytest

from tests.integration.conftest import Procs, child_env, port_block, start_sitl

mavsdk = pytest.importorskip("mavsdk", minversion="4.1")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.geofence import Circle, FenceType, Geofence, GeofenceData, Point  # noqa: E402
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan  # noqa: E402
from mavsdk.plugins.offboard import Offboard, PositionNedYaw, VelocityNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

pytestmark = pytest.mark.integration

M_PER_DEG_LAT = 6378137.0 * math.pi / 180.0  # our flat earth (simulator/mavlink Origin)
ALT_M = 5.0


@pytest.fixture(scope="module")
def drone(tmp_path_factory):
    base = port_block(67)
    procs = Procs(tmp_path_factory.mktemp("mavsdk"), child_env(900))
    sdk = None
    try:
        start_sitl(procs, base, 1, "--no-truth", "--speed", "2")
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        sdk.add_any_connection(f"udpout://127.0.0.1:{base}")  # our endpoint answers whoever sends it a frame
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot"
        d = SimpleNamespace(action=Action(system), offboard=Offboard(system), mission=Mission(system),
                            geofence=Geofence(system), telemetry=Telemetry(system))
        wait(lambda: d.telemetry.health().is_armable, 10, "health is_armable")
        home = d.telemetry.home()
        d.home = (home.latitude_deg, home.longitude_deg, home.absolute_altitude_m)
        yield d
    finally:
        if sdk is not None:
            sdk.destroy()
        procs.stop_all()


def wait(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"{what} not within {timeout_s} s")


def ned(d) -> tuple[float, float, float]:
    p = d.telemetry.position_velocity_ned().position
    return p.north_m, p.east_m, p.down_m


def latlon(d, north_m: float, east_m: float) -> tuple[float, float]:
    lat, lon, _ = d.home
    return lat + north_m / M_PER_DEG_LAT, lon + east_m / (M_PER_DEG_LAT * math.cos(math.radians(lat)))


def test_geofence_and_mission_from_the_ground(drone):
    d = drone
    lat, lon, _ = d.home
    fence = GeofenceData(circles=[Circle(Point(lat, lon), 200.0, FenceType.INCLUSION)])
    d.geofence.upload_geofence(fence)
    back = d.geofence.download_geofence()
    assert len(back.circles) == 1 and back.circles[0].radius == pytest.approx(200.0)
    legs = [(10.0, 0.0), (10.0, 10.0), (0.0, 10.0)]
    items = [MissionItem(*latlon(d, n, e), ALT_M, float("nan"), True, float("nan"), float("nan"),
                         MissionItem.CameraAction.NONE, float("nan"), float("nan"), 1.0, float("nan"), float("nan"),
                         MissionItem.VehicleAction.NONE) for n, e in legs]
    d.mission.upload_mission(MissionPlan(items))
    got = d.mission.download_mission().mission_items
    assert [(round(i.latitude_deg, 6), round(i.longitude_deg, 6), i.relative_altitude_m) for i in got] == \
        [(round(i.latitude_deg, 6), round(i.longitude_deg, 6), ALT_M) for i in items]
    d.mission.set_return_to_launch_after_mission(False)
    d.action.arm()
    d.mission.start_mission()  # on the ground, armed: AUTO.MISSION climbs first, as PX4
    seen = []
    deadline = time.monotonic() + 25
    while not d.mission.is_mission_finished():
        assert time.monotonic() < deadline, f"mission not finished, progress {seen}"
        pr = d.mission.mission_progress()
        if not seen or seen[-1] != (pr.current, pr.total):
            seen.append((pr.current, pr.total))
        time.sleep(0.05)
    assert [c for c, _ in seen if c < 3] == [0, 1, 2] and {t for _, t in seen} == {3}
    n, e, z = ned(d)
    assert math.hypot(n - 0.0, e - 10.0) < 2.0 and abs(-z - ALT_M) < 0.7  # at the last waypoint
    assert d.telemetry.flight_mode() == FlightMode.MISSION  # PX4: hover at the end, still in MISSION


def test_offboard_velocity_then_position(drone):
    d = drone
    n0, e0, z0 = ned(d)
    d.offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
    d.offboard.start()  # right after the first setpoint, as MAVSDK's examples do against PX4
    wait(lambda: d.telemetry.flight_mode() == FlightMode.OFFBOARD, 2, "OFFBOARD")
    time.sleep(2.0)  # 4 s of sim time at 2 m/s
    v = d.telemetry.position_velocity_ned().velocity
    n1, e1, z1 = ned(d)
    assert abs(v.north_m_s - 2.0) < 0.3 and abs(v.east_m_s) < 0.3 and abs(v.down_m_s) < 0.3
    assert n1 - n0 > 5.0 and abs(e1 - e0) < 1.0 and abs(z1 - z0) < 0.7
    target = (n1 + 2.0, e1 - 5.0, -6.0)
    d.offboard.set_position_ned(PositionNedYaw(*target, 0.0))
    wait(lambda: math.dist(ned(d), target) < 0.5, 10, f"position {target}")
    d.offboard.stop()
    wait(lambda: d.telemetry.flight_mode() == FlightMode.HOLD, 2, "HOLD after offboard.stop")


def test_goto_location_and_land(drone):
    d = drone
    _, _, home_amsl = d.home
    lat, lon = latlon(d, 5.0, 0.0)
    d.action.goto_location(lat, lon, home_amsl + 4.0, 0.0)
    wait(lambda: math.dist(ned(d), (5.0, 0.0, -4.0)) < 0.7, 10, "goto_location point")
    d.action.land()
    wait(lambda: not d.telemetry.armed(), 15, "landed and auto-disarmed")
    n, e, z = ned(d)
    assert math.hypot(n - 5.0, e) < 1.0 and abs(z) < 0.3
