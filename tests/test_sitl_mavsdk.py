"""MAVSDK 4.1 (asyncio layer) flies `modquad-sitl` as if it were PX4 SITL.

One simulator and one MAVSDK connection per module (udpin on the vehicle's offboard port, as an
onboard agent does); the tests run in file order and the flight test comes last.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission import MissionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.action import ActionError
from mavsdk.plugins.mission import MissionItem, MissionPlan
from mavsdk.plugins.offboard import VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode

from tests.support.sitl import Sitl, running_sitl

T = TypeVar("T")
CALL_TIMEOUT_S = 10.0
ORIGIN = (47.397742, 8.545594)


@dataclass
class Drone:
    loop: asyncio.AbstractEventLoop
    telemetry: TelemetryAsync
    action: ActionAsync
    mission: MissionAsync
    offboard: OffboardAsync
    param: ParamAsync

    def run(self, awaitable: Awaitable[T], timeout: float = CALL_TIMEOUT_S) -> T:
        """Run one MAVSDK call to completion, never longer than `timeout`."""
        return self.loop.run_until_complete(asyncio.wait_for(awaitable, timeout))

    def wait_until(
        self, probe: Callable[[], Awaitable[Any]], accept: Callable[[Any], bool], timeout: float
    ) -> Any:
        """Poll `probe` until `accept(value)`; fail with the last value after `timeout`."""
        deadline = time.monotonic() + timeout
        value = None
        while time.monotonic() < deadline:
            value = self.run(probe())
            if accept(value):
                return value
            self.run(asyncio.sleep(0.1))
        pytest.fail(f"condition not met within {timeout} s; last value {value!r}")


@pytest.fixture(scope="module")
def sitl() -> Iterator[Sitl]:
    with running_sitl(1, "--seed", "3") as sim:
        yield sim


@pytest.fixture(scope="module")
def drone(sitl: Sitl) -> Iterator[Drone]:
    loop = asyncio.new_event_loop()
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    mavsdk = Mavsdk(config)
    try:
        url = f"udpin://127.0.0.1:{sitl.offboard_port(1)}"
        loop.run_until_complete(asyncio.wait_for(mavsdk.add_any_connection(url), 5))
        system = loop.run_until_complete(mavsdk.first_autopilot(timeout_s=10.0))
        assert system is not None, "no autopilot heartbeat within 10 s"
        yield Drone(
            loop,
            TelemetryAsync(system),
            ActionAsync(system),
            MissionAsync(system),
            OffboardAsync(system),
            ParamAsync(system),
        )
    finally:
        mavsdk.destroy()
        loop.close()


def test_health_reports_global_position_home_and_armable(drone: Drone) -> None:
    health = drone.wait_until(
        drone.telemetry.health,
        lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable,
        timeout=10,
    )
    assert health.is_local_position_ok


def test_telemetry_position_battery_in_air_and_flight_mode(drone: Drone) -> None:
    # MAVSDK reports NaN until the first GLOBAL_POSITION_INT of a new connection.
    position = drone.wait_until(
        drone.telemetry.position, lambda p: not math.isnan(p.latitude_deg), timeout=10
    )
    # Metre-level GPS around PX4's default home (1 deg lat ~ 111 km).
    assert abs(position.latitude_deg - ORIGIN[0]) < 1e-4
    assert abs(position.longitude_deg - ORIGIN[1]) < 1e-4
    assert abs(position.absolute_altitude_m - 488.0) < 5.0
    battery = drone.wait_until(
        drone.telemetry.battery, lambda b: not math.isnan(b.remaining_percent), timeout=10
    )
    assert 50.0 <= battery.remaining_percent <= 100.0
    assert battery.voltage_v > 14.0
    assert drone.run(drone.telemetry.in_air()) is False
    assert drone.run(drone.telemetry.armed()) is False
    drone.wait_until(drone.telemetry.flight_mode, lambda mode: mode == FlightMode.HOLD, timeout=10)
    home = drone.wait_until(
        drone.telemetry.home, lambda h: not math.isnan(h.latitude_deg), timeout=10
    )
    assert abs(home.latitude_deg - ORIGIN[0]) < 1e-4


def test_takeoff_altitude_is_a_px4_parameter(drone: Drone) -> None:
    drone.run(drone.action.set_takeoff_altitude(3.5))
    assert drone.run(drone.action.get_takeoff_altitude()) == pytest.approx(3.5)
    assert drone.run(drone.param.get_param_float("MIS_TAKEOFF_ALT")) == pytest.approx(3.5)
    # An INT32 parameter travels bytewise, as with PX4.
    assert drone.run(drone.param.get_param_int("MAV_SYS_ID")) == 1
    drone.run(drone.action.set_takeoff_altitude(3.0))


def _item(north_m: float, east_m: float, altitude_m: float, speed: float) -> MissionItem:
    lat = ORIGIN[0] + north_m / 111_132.0
    lon = ORIGIN[1] + east_m / (111_320.0 * math.cos(math.radians(ORIGIN[0])))
    nan = float("nan")
    return MissionItem(
        lat,
        lon,
        altitude_m,
        speed,
        True,
        nan,
        nan,
        MissionItem.CameraAction.NONE,
        nan,
        nan,
        1.0,
        nan,
        nan,
        MissionItem.VehicleAction.NONE,
    )


def test_mission_upload_then_download_returns_the_same_items(drone: Drone) -> None:
    items = [_item(5, 0, 4, 1.5), _item(5, 5, 5, 1.0), _item(0, 5, 4, 2.0)]
    drone.run(drone.mission.upload_mission(MissionPlan(items)))
    downloaded = drone.run(drone.mission.download_mission()).mission_items
    assert len(downloaded) == len(items)
    for sent, got in zip(items, downloaded, strict=True):
        assert got.latitude_deg == pytest.approx(sent.latitude_deg, abs=1e-7)
        assert got.longitude_deg == pytest.approx(sent.longitude_deg, abs=1e-7)
        assert got.relative_altitude_m == pytest.approx(sent.relative_altitude_m)
        assert got.speed_m_s == pytest.approx(sent.speed_m_s)
        assert got.acceptance_radius_m == pytest.approx(1.0)
    drone.run(drone.mission.clear_mission())
    assert drone.run(drone.mission.download_mission()).mission_items == []


def ground_distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    north = (lat2 - lat1) * 111_132.0
    east = (lon2 - lon1) * 111_320.0 * math.cos(math.radians(lat1))
    return math.hypot(north, east)


def test_mission_flight_visits_waypoints_and_returns_home(drone: Drone) -> None:
    drone.run(drone.param.set_param_float("RTL_RETURN_ALT", 3.0))
    drone.run(drone.mission.set_return_to_launch_after_mission(True))
    items = [_item(3, 0, 3, 2.0), _item(3, 3, 3, 2.0)]
    drone.run(drone.mission.upload_mission(MissionPlan(items)))
    drone.run(drone.action.arm())
    drone.run(drone.mission.start_mission())
    drone.wait_until(drone.telemetry.flight_mode, lambda m: m == FlightMode.MISSION, timeout=3)
    closest = [math.inf] * len(items)
    highest = 0.0
    deadline = time.monotonic() + 40
    while not drone.run(drone.mission.is_mission_finished()):
        assert time.monotonic() < deadline, f"mission not finished; closest {closest}"
        p = drone.run(drone.telemetry.position())
        highest = max(highest, p.relative_altitude_m)
        for i, item in enumerate(items):
            d = ground_distance_m(p.latitude_deg, p.longitude_deg, item.latitude_deg, item.longitude_deg)  # fmt: skip
            closest[i] = min(closest[i], d)
        drone.run(asyncio.sleep(0.05))
    assert all(d < 1.0 + 0.3 for d in closest), closest  # acceptance radius 1 m (+ sampling)
    assert 2.5 < highest < 4.0  # the mission altitude, 3 m
    drone.wait_until(drone.telemetry.armed, lambda armed: not armed, timeout=15)
    home = drone.run(drone.telemetry.home())
    here = drone.run(drone.telemetry.position())
    assert ground_distance_m(home.latitude_deg, home.longitude_deg, here.latitude_deg, here.longitude_deg) < 1.0  # fmt: skip
    drone.run(drone.mission.set_return_to_launch_after_mission(False))
    drone.run(drone.mission.clear_mission())


def test_goto_location_then_return_to_launch(drone: Drone) -> None:
    drone.run(drone.action.set_return_to_launch_altitude(3.0))
    drone.run(drone.action.arm())
    drone.run(drone.action.takeoff())
    start = drone.wait_until(drone.telemetry.position, lambda p: p.relative_altitude_m > 2.5, 15)
    target_lat = start.latitude_deg + 3.0 / 111_132.0
    drone.run(drone.action.goto_location(target_lat, start.longitude_deg, start.absolute_altitude_m, 90.0))  # fmt: skip
    drone.wait_until(
        drone.telemetry.position,
        lambda p: (
            ground_distance_m(p.latitude_deg, p.longitude_deg, target_lat, start.longitude_deg)
            < 0.5
        ),
        timeout=15,
    )
    heading = drone.wait_until(drone.telemetry.heading, lambda h: abs(h.heading_deg - 90) < 5, 10)
    assert abs(heading.heading_deg - 90.0) < 5.0  # facing east, as asked
    drone.run(drone.action.return_to_launch())
    drone.wait_until(drone.telemetry.armed, lambda armed: not armed, timeout=30)
    home = drone.run(drone.telemetry.home())
    here = drone.run(drone.telemetry.position())
    assert ground_distance_m(home.latitude_deg, home.longitude_deg, here.latitude_deg, here.longitude_deg) < 1.0  # fmt: skip


def test_arm_takeoff_offboard_velocity_land_disarm(drone: Drone) -> None:
    telemetry = drone.telemetry
    drone.run(drone.action.arm())
    assert drone.wait_until(telemetry.armed, bool, timeout=3)
    drone.run(drone.action.takeoff())
    drone.wait_until(telemetry.in_air, bool, timeout=5)
    position = drone.wait_until(
        telemetry.position, lambda p: p.relative_altitude_m > 2.5, timeout=15
    )
    assert position.relative_altitude_m < 4.0
    assert drone.wait_until(telemetry.flight_mode, lambda m: m == FlightMode.HOLD, timeout=5)

    # Offboard: stream setpoints first, as PX4 requires, then fly north at 1 m/s for 3 s.
    drone.run(drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
    drone.run(asyncio.sleep(0.5))
    drone.run(drone.offboard.start())
    drone.wait_until(telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, timeout=3)
    start = drone.run(telemetry.position_velocity_ned()).position
    drone.run(drone.offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0)))
    drone.run(asyncio.sleep(3.0))
    end = drone.run(telemetry.position_velocity_ned()).position
    assert end.north_m - start.north_m > 2.0  # 3 m minus the acceleration phase
    assert abs(end.east_m - start.east_m) < 0.7
    drone.run(drone.offboard.stop())

    drone.run(drone.action.land())
    drone.wait_until(telemetry.flight_mode, lambda m: m == FlightMode.LAND, timeout=3)
    drone.wait_until(telemetry.in_air, lambda air: not air, timeout=15)
    with contextlib.suppress(ActionError):  # PX4 may have auto-disarmed (COM_DISARM_LAND 2 s)
        drone.run(drone.action.disarm())
    assert drone.wait_until(telemetry.armed, lambda armed: not armed, timeout=5) is False


def test_disarm_in_air_is_denied(drone: Drone) -> None:
    """Disarm while flying is DENIED, like PX4 without force."""
    drone.run(drone.action.arm())
    drone.run(drone.action.takeoff())
    drone.wait_until(drone.telemetry.in_air, bool, timeout=5)
    with pytest.raises(ActionError) as denied:
        drone.run(drone.action.disarm())
    assert denied.value.result.name == "COMMAND_DENIED"
    drone.run(drone.action.land())
    drone.wait_until(drone.telemetry.in_air, lambda air: not air, timeout=20)
