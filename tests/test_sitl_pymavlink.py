"""pymavlink as a ground station on the GCS port of a 4-vehicle `modquad-sitl`.

Like QGC with PX4 multi-vehicle SITL: one UDP port hears every vehicle; each is addressed by its
system id. Covers heartbeats, parameters, a mission upload with a lost item, PX4 mode changes,
arm/takeoff of every vehicle, and the offboard-loss failsafe.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import WORLD_KEY
from onboard.interfaces.zenoh_session import open_session
from sitl_mock.bodies import WorldSnapshot
from sitl_mock.gps import geodetic_to_enu
from sitl_mock.params import float_bytes_to_int, int_to_float_bytes
from sitl_mock.sim import Options, Simulator
from sitl_mock.world import World
from tests.support.ground_station import GroundStation, px4_mode
from tests.support.ports import free_tcp_port, free_udp_port
from tests.support.sitl import Sitl, running_sitl

VEHICLES = (1, 2, 3, 4)
NAN = math.nan
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
OFFBOARD, HOLD, MISSION = (6, 0), (4, 3), (4, 4)
ORIGIN = (47.397742, 8.545594, 488.0)


@pytest.fixture(scope="module")
def sitl() -> Iterator[Sitl]:
    with running_sitl(len(VEHICLES), "--seed", "5") as sim:
        yield sim
        assert sim.alive(), sim.stderr_text()
        assert "Traceback" not in sim.stderr_text(), sim.stderr_text()


@pytest.fixture(scope="module")
def gcs(sitl: Sitl) -> Iterator[GroundStation]:
    with GroundStation(sitl.gcs_port) as station:
        station.discover(VEHICLES, timeout=5)
        yield station


def wait_mode(gcs: GroundStation, sysid: int, mode: tuple[int, int], timeout: float = 3.0) -> None:
    gcs.wait(
        lambda m: (
            m.get_srcSystem() == sysid and m.get_type() == "HEARTBEAT" and px4_mode(m) == mode
        ),
        timeout,
        f"mode {mode} on {sysid}",
    )


def relative_altitude(gcs: GroundStation, sysid: int) -> float:
    return gcs.wait_type(sysid, "GLOBAL_POSITION_INT").relative_alt / 1000.0


def take_off(gcs: GroundStation, sysid: int) -> None:
    assert gcs.command(sysid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    assert gcs.command(sysid, mavlink.MAV_CMD_NAV_TAKEOFF, *([NAN] * 7)).result == ACCEPTED


def wait_altitude_above(gcs: GroundStation, sysid: int, metres: float, timeout: float) -> None:
    gcs.wait(
        lambda m: (
            m.get_srcSystem() == sysid
            and m.get_type() == "GLOBAL_POSITION_INT"
            and m.relative_alt > metres * 1000
        ),
        timeout,
        f"vehicle {sysid} above {metres} m",
    )


def test_heartbeats_from_every_vehicle_px4_quadrotor(gcs: GroundStation) -> None:
    for sysid in VEHICLES:
        beat = gcs.wait_type(sysid, "HEARTBEAT", timeout=3)
        assert beat.get_srcComponent() == 1
        assert beat.type == mavlink.MAV_TYPE_QUADROTOR
        assert beat.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert beat.base_mode & CUSTOM
        assert not beat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert px4_mode(beat) == HOLD


def test_parameters_read_set_per_vehicle(gcs: GroundStation) -> None:
    gcs.send(3, mavlink.MAVLink_param_request_list_message(3, 1))
    names: set[str] = set()

    def collect(m: mavlink.MAVLink_message) -> bool:
        if m.get_srcSystem() == 3 and m.get_type() == "PARAM_VALUE":
            names.add(m.param_id)
            return len(names) == m.param_count
        return False

    gcs.wait(collect, 3, "the full parameter list")
    assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_DLL_ACT"} <= names

    gcs.send(3, mavlink.MAVLink_param_set_message(3, 1, b"COM_OF_LOSS_T", 2.5, mavlink.MAV_PARAM_TYPE_REAL32))  # fmt: skip
    echo = gcs.wait_type(3, "PARAM_VALUE", param_id="COM_OF_LOSS_T")
    assert echo.param_value == pytest.approx(2.5)
    # Another vehicle keeps its own value.
    gcs.send(4, mavlink.MAVLink_param_request_read_message(4, 1, b"COM_OF_LOSS_T", -1))
    assert gcs.wait_type(4, "PARAM_VALUE", param_id="COM_OF_LOSS_T").param_value == 1.0
    # INT32 parameters travel bytewise (PX4); the system id parameter matches the vehicle.
    gcs.send(4, mavlink.MAVLink_param_request_read_message(4, 1, b"MAV_SYS_ID", -1))
    sys_id = gcs.wait_type(4, "PARAM_VALUE", param_id="MAV_SYS_ID")
    assert sys_id.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert float_bytes_to_int(sys_id.param_value) == 4
    # Out of range: refused, the echo carries the unchanged value.
    gcs.send(3, mavlink.MAVLink_param_set_message(3, 1, b"COM_OF_LOSS_T", -4.0, mavlink.MAV_PARAM_TYPE_REAL32))  # fmt: skip
    assert gcs.wait_type(3, "PARAM_VALUE", param_id="COM_OF_LOSS_T").param_value == 2.5
    gcs.send(3, mavlink.MAVLink_param_set_message(3, 1, b"COM_OF_LOSS_T", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))  # fmt: skip
    assert gcs.wait_type(3, "PARAM_VALUE", param_id="COM_OF_LOSS_T").param_value == 1.0


def mission_item(sysid: int, seq: int, north_m: float) -> mavlink.MAVLink_message:
    lat = int((47.397742 + north_m / 111_132.0) * 1e7)
    return mavlink.MAVLink_mission_item_int_message(
        sysid, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT,
        0, 1, 0.0, 1.0, 0.0, NAN, lat, 85455940, 3.0 + seq, 0,
    )  # fmt: skip


def test_mission_upload_rerequests_a_lost_item_then_downloads(gcs: GroundStation) -> None:
    sysid, count = 2, 3
    items = [mission_item(sysid, seq, 2.0 * seq) for seq in range(count)]
    gcs.send(sysid, mavlink.MAVLink_mission_count_message(sysid, 1, count, 0))
    dropped = False
    request_times: dict[int, list[float]] = {}
    while True:
        m = gcs.wait(
            lambda m: (
                m.get_srcSystem() == sysid
                and m.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK")
            ),
            timeout=2,
            what="mission request or ack",
        )
        if m.get_type() == "MISSION_ACK":
            break
        request_times.setdefault(m.seq, []).append(time.monotonic())
        if m.seq == 1 and not dropped:
            dropped = True  # pretend this item got lost on the way to the vehicle
            continue
        gcs.send(sysid, items[m.seq])
    assert m.type == mavlink.MAV_MISSION_ACCEPTED
    rerequest = request_times[1][1] - request_times[1][0]
    assert 0.15 < rerequest < 0.6  # PX4 re-requests after 250 ms
    # The final ACK is repeated (MAVSDK never re-sends the last item).
    assert gcs.wait_type(sysid, "MISSION_ACK", timeout=0.5).type == mavlink.MAV_MISSION_ACCEPTED

    gcs.send(sysid, mavlink.MAVLink_mission_request_list_message(sysid, 1, 0))
    assert gcs.wait_type(sysid, "MISSION_COUNT").count == count
    for seq, sent in enumerate(items):
        gcs.send(sysid, mavlink.MAVLink_mission_request_int_message(sysid, 1, seq, 0))
        got = gcs.wait_type(sysid, "MISSION_ITEM_INT", seq=seq)
        for name in ("frame", "command", "autocontinue", "param1", "param2", "x", "y", "z"):
            assert getattr(got, name) == getattr(sent, name), name
        assert math.isnan(got.param4)
    gcs.send(sysid, mavlink.MAVLink_mission_ack_message(sysid, 1, 0, 0))
    current = gcs.wait_type(sysid, "MISSION_CURRENT", timeout=3)
    assert (current.seq, current.total) == (0, count)


def test_mode_changes_with_do_set_mode(gcs: GroundStation) -> None:
    sysid = 1
    set_mode = mavlink.MAV_CMD_DO_SET_MODE
    assert gcs.command(sysid, set_mode, CUSTOM, *OFFBOARD).result == DENIED  # no setpoints yet
    assert gcs.command(sysid, set_mode, CUSTOM, 9, 0).result == DENIED  # no such PX4 mode
    assert gcs.command(sysid, set_mode, CUSTOM, *MISSION).result == DENIED  # no mission
    assert gcs.command(sysid, set_mode, CUSTOM, 3, 0).result == ACCEPTED  # POSCTL
    wait_mode(gcs, sysid, (3, 0))
    setpoint = mavlink.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x09C7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    gcs.send(sysid, setpoint)
    assert gcs.command(sysid, set_mode, CUSTOM, *OFFBOARD).result == ACCEPTED
    wait_mode(gcs, sysid, OFFBOARD)
    assert gcs.command(sysid, set_mode, CUSTOM, *HOLD).result == ACCEPTED
    wait_mode(gcs, sysid, HOLD)


def test_arm_and_takeoff_every_vehicle_then_land(gcs: GroundStation) -> None:
    for sysid in VEHICLES:
        take_off(gcs, sysid)
    for sysid in VEHICLES:
        wait_altitude_above(gcs, sysid, 2.0, timeout=15)
        state = gcs.wait_type(sysid, "EXTENDED_SYS_STATE")
        assert state.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF)  # fmt: skip
        beat = gcs.wait_type(sysid, "HEARTBEAT")
        assert beat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    for sysid in VEHICLES:
        assert gcs.command(sysid, mavlink.MAV_CMD_NAV_LAND, *([NAN] * 7)).result == ACCEPTED
    for sysid in VEHICLES:
        gcs.wait(
            lambda m, s=sysid: (
                m.get_srcSystem() == s
                and m.get_type() == "HEARTBEAT"
                and not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            ),
            timeout=20,
            what=f"vehicle {sysid} landed and auto-disarmed",
        )


def stream_setpoints(gcs: GroundStation, sysid: int, seconds: float) -> None:
    """Send a hover velocity setpoint at 20 Hz for `seconds`, reading telemetry meanwhile."""
    setpoint = mavlink.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x09C7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        gcs.send(sysid, setpoint)
        gcs.pump(0.05)


def test_offboard_loss_switches_to_hold_after_com_of_loss_t(gcs: GroundStation) -> None:
    sysid = 3
    take_off(gcs, sysid)
    wait_altitude_above(gcs, sysid, 2.0, timeout=15)
    stream_setpoints(gcs, sysid, 0.5)
    set_mode = mavlink.MAV_CMD_DO_SET_MODE
    gcs.send(sysid, mavlink.MAVLink_command_long_message(sysid, 1, set_mode, 0, CUSTOM | 128, 6, 0, 0, 0, 0, 0))  # fmt: skip
    stream_setpoints(gcs, sysid, 1.5)
    assert px4_mode(gcs.latest[(sysid, "HEARTBEAT")]) == OFFBOARD  # still offboard while fed
    stopped = time.monotonic()
    text = gcs.wait(
        lambda m: (
            m.get_srcSystem() == sysid and m.get_type() == "STATUSTEXT" and "offboard" in m.text
        ),
        timeout=3,
        what="offboard-loss STATUSTEXT",
    )
    elapsed = time.monotonic() - stopped
    assert 0.9 < elapsed < 1.6  # COM_OF_LOSS_T = 1 s
    assert text.severity <= mavlink.MAV_SEVERITY_WARNING
    wait_mode(gcs, sysid, HOLD, timeout=2)
    assert relative_altitude(gcs, sysid) > 1.5  # holding in the air, not dropping
    assert gcs.command(sysid, mavlink.MAV_CMD_NAV_LAND, *([NAN] * 7)).result == ACCEPTED


def latest_snapshot(subscriber: Any, timeout: float) -> WorldSnapshot | None:
    """The newest snapshot queued on a Zenoh subscriber (waiting for one if none yet)."""
    deadline = time.monotonic() + timeout
    latest = None
    while time.monotonic() < deadline:
        sample = subscriber.try_recv()
        if sample is not None:
            latest = sample
        elif latest is not None:
            return WorldSnapshot.from_bytes(latest.payload.to_bytes())
        else:
            time.sleep(0.02)
    return None


def test_reported_position_is_the_gps_estimate_not_the_zenoh_truth() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with running_sitl(1, "--zenoh", endpoint, "--gps-noise", "1.0") as sim:
        session = open_session(connect=[endpoint])
        try:
            subscriber = session.declare_subscriber(WORLD_KEY)
            with GroundStation(sim.gcs_port) as station:
                station.discover([1])
                station.pump(1.5)  # past the first real-time-factor window
                reported = station.wait_type(1, "GLOBAL_POSITION_INT")
                snapshot = latest_snapshot(subscriber, timeout=5)
                assert snapshot is not None, "no world snapshot on Zenoh"
        finally:
            session.close()
    assert 0.5 < snapshot.extra["rtf"] < 1.5
    truth = snapshot.pose(1)
    x, y, _ = geodetic_to_enu(reported.lat / 1e7, reported.lon / 1e7, 0.0, ORIGIN)
    gps_error = math.hypot(x - truth.x, y - truth.y)
    assert 0.01 < gps_error < 6.0  # metre-level GPS: never the truth, never far off


def test_undock_command_releases_the_magnets() -> None:
    """MAV_CMD_USER_1 p1 = face: the World releases that face's latch (in-process simulator)."""
    world = World(2, layout=[(0.0, 0.0, 0.0), (0.5, 0.0, 0.0)], gps_noise_m=0.0, wind=False)
    for _ in range(5):
        world.step(0.005)  # face to face: the magnets snap
    assert world.structure_of(1) == [1, 2]
    with GroundStation(free_udp_port()) as station:
        port = station.sock.getsockname()[1]
        options = Options(vehicles=2, offboard_port_base=0, gcs_port=port)
        simulator = Simulator(options, world=world)
        thread = threading.Thread(target=simulator.run, kwargs={"ready": False})
        thread.start()
        try:
            station.discover([1, 2])
            undock = mavlink.MAV_CMD_USER_1
            assert station.command(1, undock, 1).result == DENIED  # nothing on the left face
            assert station.command(1, undock, 4).result == DENIED  # no such face
            assert station.command(1, undock, 0).result == ACCEPTED  # front face, onto 2's back
            station.wait(
                lambda m: (
                    m.get_srcSystem() == 2 and m.get_type() == "STATUSTEXT" and "undock" in m.text
                ),
                timeout=2,
                what="undock event on vehicle 2",
            )
        finally:
            simulator.request_stop()
            thread.join(5)
            simulator.close()
    assert world.structure_of(1) == [1]
    assert world.structure_of(2) == [2]


def count_messages(gcs: GroundStation, sysid: int, msg_type: str, seconds: float) -> int:
    seen = 0

    def accept(m: mavlink.MAVLink_message) -> bool:
        nonlocal seen
        if m.get_srcSystem() == sysid and m.get_type() == msg_type:
            seen += 1
        return False

    with contextlib.suppress(TimeoutError):
        gcs.wait(accept, seconds)
    return seen


def test_set_message_interval_changes_the_rate_on_this_link(gcs: GroundStation) -> None:
    sysid, local = 4, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    assert gcs.command(sysid, interval, local, 50_000).result == ACCEPTED  # 20 Hz
    gcs.pump(0.2)
    assert 14 <= count_messages(gcs, sysid, "LOCAL_POSITION_NED", 1.0) <= 26
    assert gcs.command(sysid, interval, local, -1).result == ACCEPTED  # off
    gcs.pump(0.2)
    assert count_messages(gcs, sysid, "LOCAL_POSITION_NED", 1.0) == 0
    assert gcs.command(sysid, interval, local, 0).result == ACCEPTED  # default: 2 Hz here
    gcs.pump(0.6)
    assert 1 <= count_messages(gcs, sysid, "LOCAL_POSITION_NED", 1.5) <= 5
    ack = gcs.command(sysid, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, local)
    assert ack.result == ACCEPTED
    assert gcs.wait_type(sysid, "MESSAGE_INTERVAL").interval_us == 500_000


def test_timesync_and_ping_are_answered(gcs: GroundStation) -> None:
    gcs.send(2, mavlink.MAVLink_timesync_message(0, 123_456_789))
    reply = gcs.wait_type(2, "TIMESYNC", ts1=123_456_789)
    assert reply.tc1 > 0  # the vehicle's clock (ns of sim time)
    gcs.send(2, mavlink.MAVLink_ping_message(42, 7, 0, 0))
    pong = gcs.wait_type(2, "PING", seq=7)
    assert (pong.time_usec, pong.target_system, pong.target_component) == (42, 255, 190)


def test_speed_runs_sim_time_faster_than_wall_time() -> None:
    with running_sitl(1, "--speed", "3", "--no-wind") as sim, GroundStation(sim.gcs_port) as station:  # fmt: skip
        first = station.wait_type(1, "ATTITUDE", timeout=5)
        wall0 = time.monotonic()
        station.pump(2.0)
        last = station.wait_type(1, "ATTITUDE", timeout=2)
        wall = time.monotonic() - wall0
    factor = (last.time_boot_ms - first.time_boot_ms) / 1000.0 / wall
    assert 1.5 < factor < 3.5  # 3 when the CPU allows; the machine is shared


def set_int_param(gcs: GroundStation, sysid: int, name: str, value: int) -> None:
    wire = int_to_float_bytes(value)
    gcs.send(sysid, mavlink.MAVLink_param_set_message(sysid, 1, name.encode(), wire, mavlink.MAV_PARAM_TYPE_INT32))  # fmt: skip
    echo = gcs.wait_type(sysid, "PARAM_VALUE", param_id=name)
    assert float_bytes_to_int(echo.param_value) == value


def test_gcs_heartbeat_loss_runs_the_data_link_failsafe(gcs: GroundStation) -> None:
    sysid = 1
    set_int_param(gcs, sysid, "NAV_DLL_ACT", 3)  # land
    set_int_param(gcs, sysid, "COM_DL_LOSS_T", 5)
    try:
        gcs.heartbeat()  # PX4 counts a ground station from its first heartbeat
        take_off(gcs, sysid)
        deadline = time.monotonic() + 15
        while relative_altitude(gcs, sysid) < 2.0:
            assert time.monotonic() < deadline, "no takeoff"
            gcs.heartbeat()
            gcs.pump(0.3)
        gcs.heartbeat()
        last_beat = time.monotonic()
        text = gcs.wait(
            lambda m: (
                m.get_srcSystem() == sysid and "no connection to ground" in getattr(m, "text", "")
            ),
            timeout=8,
            what="data-link-loss STATUSTEXT",
        )
        assert 4.5 < time.monotonic() - last_beat < 6.5  # COM_DL_LOSS_T = 5 s
        assert text.severity <= mavlink.MAV_SEVERITY_WARNING
        wait_mode(gcs, sysid, (4, 6))  # AUTO.LAND
    finally:
        set_int_param(gcs, sysid, "NAV_DLL_ACT", 0)
