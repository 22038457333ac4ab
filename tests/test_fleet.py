"""The fleet model: discovery, decoding and link health, on a controllable clock and for real."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from gcs import cli
from gcs.events import read_events
from gcs.fleet import Fleet, FleetEvent, FleetSession
from gcs.link import LinkHub
from onboard.interfaces.enums import px4_mode_name
from onboard.interfaces.phases import AgentStatus, DockState, ModeWord, PhaseKind
from tests.support.sitl import running_sitl

ROOT = Path(__file__).resolve().parents[1]
PEER = ("127.0.0.1", 40000)
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
DISARMED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class Vehicle:
    """Feeds one simulated system's messages into a Fleet, with its own sequence numbers."""

    def __init__(self, fleet: Fleet, sysid: int, link: int = 0, compid: int = 1) -> None:
        self.fleet, self.sysid, self.link, self.compid = fleet, sysid, link, compid
        self.seq = 0

    def send(self, msg: mavlink.MAVLink_message, seq: int | None = None) -> None:
        self.seq = self.seq if seq is None else seq
        self.fleet.on_message(self.link, PEER, self.sysid, self.compid, self.seq, msg)
        self.seq = (self.seq + 1) % 256

    def heartbeat(self, base_mode: int = DISARMED, custom_mode: int = 3 << 16, **kw) -> None:
        kw.setdefault("autopilot", mavlink.MAV_AUTOPILOT_PX4)
        kw.setdefault("type", mavlink.MAV_TYPE_QUADROTOR)
        self.send(
            mavlink.MAVLink_heartbeat_message(
                kw["type"], kw["autopilot"], base_mode, custom_mode, 4, 3
            )
        )


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def events() -> list[FleetEvent]:
    return []


@pytest.fixture
def fleet(clock: FakeClock, events: list[FleetEvent]) -> Fleet:
    return Fleet(clock=clock, on_event=events.append)


def test_vehicles_are_discovered_by_heartbeat_only(fleet: Fleet, events) -> None:
    v = Vehicle(fleet, 7)
    v.send(mavlink.MAVLink_attitude_message(0, 0.1, 0.2, 0.3, 0, 0, 0))
    assert len(fleet) == 0 and fleet.undiscovered_messages == 1
    v.heartbeat()
    assert [x.key for x in fleet] == [(0, 7)]
    assert [e.kind for e in events] == ["discovered"]
    # Another ground station's heartbeat is not a vehicle.
    Vehicle(fleet, 255, compid=190).heartbeat(type=mavlink.MAV_TYPE_GCS)
    assert len(fleet) == 1


def test_same_system_id_on_two_links_is_two_vehicles(fleet: Fleet) -> None:
    Vehicle(fleet, 1, link=0).heartbeat()
    Vehicle(fleet, 1, link=3).heartbeat()
    assert [v.key for v in fleet] == [(0, 1), (3, 1)]
    assert fleet.get(3, 1) is not fleet.get(0, 1)
    assert fleet.get(2, 1) is None and fleet.get(9, 1) is None


@pytest.mark.parametrize(
    ("custom_mode", "name"),
    [
        (1 << 16, "MANUAL"),
        (3 << 16, "POSCTL"),
        (6 << 16, "OFFBOARD"),
        (4 << 16 | 3 << 24, "AUTO.LOITER"),
        (4 << 16 | 4 << 24, "AUTO.MISSION"),
        (4 << 16 | 2 << 24, "AUTO.TAKEOFF"),
        (4 << 16 | 6 << 24, "AUTO.LAND"),
        (4 << 16 | 5 << 24, "AUTO.RTL"),
        (99 << 16, "PX4(99.0)"),
    ],
)
def test_px4_custom_modes_decode_main_and_sub_mode(custom_mode: int, name: str) -> None:
    assert px4_mode_name(custom_mode) == name


def test_mode_armed_and_autopilot_component(fleet: Fleet) -> None:
    v = Vehicle(fleet, 2)
    v.heartbeat(DISARMED, 4 << 16 | 3 << 24)
    vehicle = fleet.get(0, 2)
    assert vehicle is not None
    assert (vehicle.mode, vehicle.armed, vehicle.component_id) == ("AUTO.LOITER", False, 1)
    v.heartbeat(ARMED, 6 << 16)
    assert (vehicle.mode, vehicle.armed) == ("OFFBOARD", True)
    # A non-PX4 autopilot's custom mode is shown raw rather than guessed.
    other = Vehicle(fleet, 3)
    other.heartbeat(ARMED, 5, autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert fleet.get(0, 3).mode == "custom(0x00000005)"


def test_battery_gps_and_position(fleet: Fleet) -> None:
    v = Vehicle(fleet, 4)
    v.heartbeat()
    v.send(mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 15_800, 300, 76, 0, 0, 0, 0, 0, 0))
    vehicle = fleet.get(0, 4)
    assert vehicle.battery_voltage == pytest.approx(15.8) and vehicle.battery_remaining == 76
    cells = [4000, 4000, 4000, 3900] + [0xFFFF] * 6
    v.send(mavlink.MAVLink_battery_status_message(0, 0, 0, 2500, cells, 100, 0, 0, 70))
    assert vehicle.battery_voltage == pytest.approx(15.9) and vehicle.battery_remaining == 70
    v.send(
        mavlink.MAVLink_gps_raw_int_message(
            0, 3, 399_526_100, -751_652_000, 12_000, 100, 100, 0, 0, 12
        )
    )
    v.send(
        mavlink.MAVLink_global_position_int_message(
            0, 399_526_100, -751_652_000, 14_500, 2_500, 0, 0, 0, 0
        )
    )
    v.send(mavlink.MAVLink_local_position_ned_message(0, 1.0, 2.0, -2.5, 0, 0, 0))
    v.send(mavlink.MAVLink_extended_sys_state_message(0, mavlink.MAV_LANDED_STATE_IN_AIR))
    assert (vehicle.gps_fix_type, vehicle.satellites) == (3, 12)
    assert vehicle.lat == pytest.approx(39.95261) and vehicle.lon == pytest.approx(-75.1652)
    assert vehicle.relative_alt == pytest.approx(2.5) and vehicle.alt_msl == pytest.approx(14.5)
    assert vehicle.local_ned == (1.0, 2.0, -2.5)
    assert vehicle.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR


def test_loss_from_sequence_numbers_handles_wrap_and_duplicates(fleet: Fleet) -> None:
    v = Vehicle(fleet, 5)
    v.heartbeat()  # seq 0
    attitude = mavlink.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0)
    v.send(attitude, seq=1)
    v.send(attitude, seq=4)  # 2 and 3 lost
    v.send(attitude, seq=4)  # duplicate: not loss
    vehicle = fleet.get(0, 5)
    assert (vehicle.autopilot_link.lost, vehicle.autopilot_link.received) == (2, 4)
    for seq in (105, 200, 255):  # 100, 94 and 54 lost
        v.send(attitude, seq=seq)
    v.send(attitude, seq=0)  # wrap: no loss
    assert vehicle.autopilot_link.lost == 2 + 100 + 94 + 54
    assert vehicle.loss_ratio == pytest.approx(250 / (250 + 8))
    v.send(attitude, seq=250)  # far behind: a late or reordered packet, not 250 losses
    assert vehicle.autopilot_link.lost == 250


def test_each_component_numbers_its_own_packets(fleet: Fleet) -> None:
    autopilot, camera = Vehicle(fleet, 10), Vehicle(fleet, 10, compid=100)
    autopilot.heartbeat()
    attitude = mavlink.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0)
    for _ in range(5):  # interleaved, each with its own sequence: no loss
        autopilot.send(attitude)
        camera.send(attitude, seq=camera.seq + 40)  # the camera's counter is elsewhere
    vehicle = fleet.get(0, 10)
    assert vehicle.autopilot_link.lost == 0 and vehicle.autopilot_link.received == 6
    assert vehicle.component_links[100].received == 5
    assert vehicle.component_links[100].lost == 4 * 40


def test_a_silent_vehicle_is_lost_after_3_s_and_regained(fleet: Fleet, clock, events) -> None:
    v = Vehicle(fleet, 6)
    v.heartbeat()
    vehicle = fleet.get(0, 6)
    clock.now += 2.9
    assert fleet.tick() == [] and not vehicle.lost
    clock.now += 0.2
    assert fleet.tick() == [vehicle] and vehicle.lost
    assert fleet.tick() == []  # reported once
    v.heartbeat()
    assert not vehicle.lost
    assert [e.kind for e in events] == ["discovered", "lost", "regained"]


def test_message_rate_over_one_second_windows(fleet: Fleet, clock) -> None:
    v = Vehicle(fleet, 8)
    v.heartbeat()
    fleet.tick()
    for _ in range(30):
        clock.now += 1 / 30
        v.send(mavlink.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0))
    fleet.tick()
    assert fleet.get(0, 8).message_rate == pytest.approx(30.0, rel=0.05)


def test_agent_is_component_191_with_its_phase(fleet: Fleet, events) -> None:
    autopilot = Vehicle(fleet, 9)
    agent = Vehicle(fleet, 9, compid=191)
    autopilot.heartbeat()
    word = ModeWord(seq=2, kind=PhaseKind.DOCK, status=AgentStatus.RUNNING, dock=DockState.ALIGN)
    agent.heartbeat(
        0,
        word.encode(),
        type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot=mavlink.MAV_AUTOPILOT_INVALID,
    )
    vehicle = fleet.get(0, 9)
    assert vehicle.agent is not None and vehicle.agent.phase == "RUNNING #2 DOCK/ALIGN"
    assert vehicle.agent.mode_word == word
    assert vehicle.mode == "POSCTL" and len(fleet) == 1  # the agent did not replace the autopilot
    done = ModeWord(seq=5, kind=PhaseKind.LAND, status=AgentStatus.DONE, dock=DockState.IDLE)
    agent.heartbeat(0, done.encode(), autopilot=mavlink.MAV_AUTOPILOT_INVALID)
    assert vehicle.agent.phase == "DONE #5 LAND"
    assert [e.kind for e in events] == ["discovered", "agent_discovered", "phase", "phase"]
    assert [e.detail for e in events if e.kind == "phase"][-1] == "DONE #5 LAND"


def test_the_agents_latch_reports_give_each_face_its_partner(fleet: Fleet) -> None:
    autopilot, agent = Vehicle(fleet, 4), Vehicle(fleet, 4, compid=191)
    autopilot.heartbeat()
    agent.heartbeat(0, 0, type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
    vehicle = fleet.get(0, 4)
    assert vehicle.agent is not None and vehicle.agent.latches_at is None

    def report(**faces: int) -> None:
        for name, value in faces.items():
            agent.send(mavlink.MAVLink_named_value_int_message(0, name.encode(), value))

    report(LATCH_F=0, LATCH_L=7, LATCH_B=0, LATCH_R=2)
    assert vehicle.agent.latches == {"left": 7, "right": 2}
    assert vehicle.agent.latches_at is not None
    report(LATCH_L=0, DOCK_ST=3)  # a face opens; other named values are not latches
    assert vehicle.agent.latches == {"right": 2}
    autopilot.send(mavlink.MAVLink_named_value_int_message(0, b"LATCH_F", 9))
    assert vehicle.agent.latches == {"right": 2}  # only the agent's latch sensor counts


def test_statustext_from_autopilot_and_agent_becomes_an_event(fleet: Fleet, events) -> None:
    autopilot, agent = Vehicle(fleet, 11), Vehicle(fleet, 11, compid=191)
    autopilot.heartbeat()
    autopilot.send(mavlink.MAVLink_statustext_message(4, b"Failsafe activated", 0, 0))
    agent.send(mavlink.MAVLink_statustext_message(3, b"DOCK failed after 3 attempts", 0, 0))
    texts = [e.detail for e in events if e.kind == "statustext"]
    assert texts == [
        "component 1 [WARNING] Failsafe activated",
        "agent [ERROR] DOCK failed after 3 attempts",
    ]
    assert fleet.get(0, 11).last_text == (3, "DOCK failed after 3 attempts")


def test_a_long_statustext_in_chunks_is_put_back_together(fleet: Fleet, events) -> None:
    """MAVLink 2 splits a text over 50 characters into chunks (same id, chunk_seq 0, 1, ...);
    the failure reason an operator reads is the whole text, not its last chunk."""
    autopilot, agent = Vehicle(fleet, 12), Vehicle(fleet, 12, compid=191)
    autopilot.heartbeat()
    text = b"phase 7 DOCK failed: docking onto 4: tag lost; gave up after 8 tries"
    for seq, start in enumerate(range(0, len(text), 50)):
        agent.send(mavlink.MAVLink_statustext_message(3, text[start : start + 50], 9, seq))
    assert fleet.get(0, 12).last_text == (3, text.decode())
    assert [e.detail for e in events if e.kind == "statustext"] == [
        f"agent [ERROR] {text.decode()}"
    ]


# -------------------------------------------------------------------------- real time


def test_real_time_silent_vehicle_is_marked_lost() -> None:
    with LinkHub.open(["udpin:127.0.0.1:0"]) as hub, FleetSession(hub) as session:
        mav = mavlink.MAVLink(None, srcSystem=21, srcComponent=1)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            msg = mav.heartbeat_encode(2, 12, 0, 3 << 16, 4)
            sock.sendto(msg.pack(mav), hub.links[0].address)
            assert session.wait_for(lambda f: f.get(0, 21) is not None, 5.0)
            started = time.monotonic()
            assert session.wait_for(lambda f: f.get(0, 21).lost, 8.0)
            assert time.monotonic() - started >= 2.5  # not before its 3 s of silence
        finally:
            sock.close()


def test_a_real_agent_link_is_discovered_as_component_191_with_its_phase() -> None:
    from onboard.gcs_link import GcsLink

    word = ModeWord(seq=1, kind=PhaseKind.STAGE, status=AgentStatus.RUNNING, dock=DockState.IDLE)
    with LinkHub.open(["udpin:127.0.0.1:0"]) as hub, FleetSession(hub) as session:
        host, port = hub.links[0].address
        agent = GcsLink(f"udpout:{host}:{port}", 17, handler=None)  # type: ignore[arg-type]
        try:
            agent.send_heartbeat(word, mavlink.MAV_STATE_ACTIVE)
            assert session.wait_for(
                lambda f: f.get(0, 17) is not None and f.get(0, 17).agent is not None, 5.0
            )
        finally:
            agent.close()
        vehicle = session.fleet.get(0, 17)
        assert vehicle.agent.phase == "RUNNING #1 STAGE" and vehicle.agent.mode_word == word
        assert vehicle.mode == "-"  # no autopilot heard: the agent alone is not a flight mode


# -------------------------------------------------------------------------- the CLI


def test_fleet_command_shows_the_generated_vehicles(tmp_path: Path) -> None:
    tlog, events = tmp_path / "fleet.tlog", tmp_path / "events.jsonl"
    links = ["--link", "udpin:127.0.0.1:0", "--link", "udpin:127.0.0.1:0"]
    logs = ["--tlog", str(tlog), "--events", str(events)]
    gcs = subprocess.Popen(
        [sys.executable, "-m", "gcs.cli", "fleet", "--duration", "5", *links, *logs],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    generator = None
    try:
        assert gcs.stderr is not None
        listening = gcs.stderr.readline()
        assert listening.startswith("listening on "), listening
        targets = [url.removeprefix("udpin:").rstrip(",") for url in listening.split()[2:]]
        cmd = [sys.executable, "-m", "benchmarks.ground_station", "generate", "--systems", "3"]
        for target in targets:
            cmd += ["--target", target]
        generator = subprocess.Popen(
            [*cmd, "--duration", "6", "--agents"], cwd=ROOT, stdout=subprocess.DEVNULL
        )
        out, err = gcs.communicate(timeout=60)
    finally:
        for proc in (gcs, generator):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    assert gcs.returncode == 0, err
    assert "6 vehicles (0 lost, 6 with agents) on 2 link(s)" in out
    discovered = [e for e in read_events(events).events if e["kind"] == "discovered"]
    assert sorted((e["link"], e["sysid"]) for e in discovered) == [
        (link, sysid) for link in (0, 1) for sysid in (1, 2, 3)
    ]
    log = mavutil.mavlink_connection(str(tlog))
    heartbeats = {(m.get_srcSystem(), m.get_srcComponent()) for m in iter(log.recv_msg, None)
                  if m.get_type() == "HEARTBEAT"}  # fmt: skip
    log.close()
    assert {(1, 1), (1, 191), (255, 190)} <= heartbeats  # vehicles, agents and our own
    rows = [line for line in out.splitlines() if "POSCTL" in line]
    assert len(rows) == 6
    assert all("ARMED" in r and "3D 14sat" in r and "WAITING #0 HOLD" in r for r in rows)


def test_fleet_command_shows_the_simulators_vehicles() -> None:
    with running_sitl(3, offboard=False) as sitl:
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "gcs.cli",
                "fleet",
                "--link",
                f"udpin:127.0.0.1:{sitl.gcs_port}",
                "--duration",
                "2.5",
            ],
            capture_output=True,
            text=True,
            timeout=30,
        )
    assert done.returncode == 0, done.stderr
    assert "3 vehicles (0 lost" in done.stdout
    rows = [line.split("│") for line in done.stdout.splitlines() if "3D" in line]
    assert sorted(int(r[2]) for r in rows) == [1, 2, 3]
    assert all(r[3].strip() not in ("", "-") for r in rows)  # a decoded PX4 mode


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--link", "tcp:127.0.0.1:5760"], "bad link URL 'tcp:127.0.0.1:5760'"),
        (["--link", "udpin:127.0.0.1:70000"], "port must be a number"),
        (["--duration", "-1"], "--duration must be a positive"),
        (["--duration", "soon"], "invalid float value"),
    ],
)
def test_fleet_command_bad_input_is_one_line_and_exit_2(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        code = cli.main(["fleet", *args])
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1


def test_fleet_command_bad_link_as_a_real_process() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "gcs.cli", "fleet", "--link", "udpin:localhost:14550"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr == (
        "modquad-gcs: error: bad link URL 'udpin:localhost:14550': host must be an IPv4 address\n"
    )
