"""The mock autopilot's loss failsafes (offboard setpoints, GCS heartbeats) run on both clocks.

In-process: one `Autopilot` over a `World` whose time the test advances by hand, a fake wall
clock and a fake link. A stream counts as lost only when it has been silent for the timeout on
the simulated AND the wall clock (sitl_mock/autopilot/silence.py says why).
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import AUTOPILOT_COMPONENT
from sitl_mock.autopilot import Autopilot
from sitl_mock.autopilot.wire import Mode
from sitl_mock.world import World

STEP_S = 0.01  # one physics step and one control update, on both clocks
CLIENT = (255, 190)  # a ground station's system and component ids


class FakeLink:
    """What the autopilot sends, kept for the test to read."""

    def __init__(self) -> None:
        self.sent: list[mavlink.MAVLink_message] = []
        self.peer_heard = True

    def send(self, message: mavlink.MAVLink_message) -> None:
        self.sent.append(message)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass

    def said(self) -> str:
        """Every STATUSTEXT, chunks joined (long texts come in 50-byte chunks)."""
        return "".join(m.text for m in self.sent if m.get_type() == "STATUSTEXT")


class Bench:
    """An autopilot, its world, a fake wall clock, and a client talking over a fake link."""

    def __init__(self) -> None:
        self.world = World(1, gps_noise_m=0.0, wind=False)
        self.wall = 1000.0  # any origin: only differences count
        self.link = FakeLink()
        self.vehicle = Autopilot(1, 1, self.world, self.link, None, now=self.wall)  # type: ignore[arg-type]
        self.heartbeats = False
        self.setpoints = False
        self.run(0.1)  # a first GPS fix: home is set

    def send(self, message: mavlink.MAVLink_message) -> None:
        message._header = mavlink.MAVLink_header(message.id, srcSystem=CLIENT[0], srcComponent=CLIENT[1])  # fmt: skip
        self.vehicle.handle(self.vehicle.links[0], [message], self.wall)

    def command(self, command: int, *params: float) -> int:
        p = (list(params) + [0.0] * 7)[:7]
        self.send(mavlink.MAVLink_command_long_message(1, AUTOPILOT_COMPONENT, command, 0, *p))
        acks = [m for m in self.link.sent if m.get_type() == "COMMAND_ACK"]
        return acks[-1].result

    def set_param(self, name: str, value: float) -> None:
        self.send(mavlink.MAVLink_param_set_message(1, AUTOPILOT_COMPONENT, name.encode(), value, 0))  # fmt: skip

    def hold_here_setpoint(self) -> None:
        est = self.vehicle.estimate()
        n, e, d = self.vehicle.to_local_ned(est.x, est.y, est.z)
        ignore_velocity_and_more = 0b110111111000
        self.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, AUTOPILOT_COMPONENT, mavlink.MAV_FRAME_LOCAL_NED,
                ignore_velocity_and_more, n, e, d, 0, 0, 0, 0, 0, 0, 0, 0,
            )
        )  # fmt: skip

    def run(self, seconds: float, *, wall: bool = True, sim: bool = True) -> None:
        """Let `seconds` pass on the clocks named; the client sends what it is set to send."""
        for _ in range(round(seconds / STEP_S)):
            if wall:
                self.wall += STEP_S
            if sim:
                self.world.step(STEP_S)
            if self.heartbeats:
                self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 0, 3))
            if self.setpoints:
                self.hold_here_setpoint()
            self.vehicle.update(self.wall, STEP_S)

    def fly_in_offboard(self) -> None:
        """Armed in OFFBOARD on a live setpoint stream."""
        self.set_param("COM_DISARM_PRFLT", -1)  # on the ground armed: no auto-disarm meanwhile
        self.setpoints = True
        self.run(0.1)
        mode = Mode.OFFBOARD.value
        assert self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, *mode) == mavlink.MAV_RESULT_ACCEPTED
        assert self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        self.run(0.1)
        assert self.vehicle.mode is Mode.OFFBOARD and self.vehicle.armed

    def hover_with_a_ground_station(self, dl_loss_t: int) -> None:
        """In the air in Hold, hearing a ground station's heartbeats; NAV_DLL_ACT: land."""
        self.set_param("NAV_DLL_ACT", 3)
        self.set_param("COM_DL_LOSS_T", dl_loss_t)
        self.heartbeats = True
        assert self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        takeoff = (0, 0, 0, math.nan, math.nan, math.nan, math.nan)  # to MIS_TAKEOFF_ALT
        assert self.command(mavlink.MAV_CMD_NAV_TAKEOFF, *takeoff) == mavlink.MAV_RESULT_ACCEPTED
        self.run(6.0)
        assert self.vehicle.mode is Mode.AUTO_LOITER and not self.vehicle.landed()


OFFBOARD_LOST = "Failsafe activated: offboard signal lost"
DATALINK_LOST = "Failsafe activated: no connection to ground station"


@pytest.mark.parametrize("clock", ["wall", "sim"])
def test_offboard_loss_needs_silence_on_both_clocks(clock: str) -> None:
    bench = Bench()
    bench.fly_in_offboard()
    timeout = bench.vehicle.params["COM_OF_LOSS_T"]
    bench.setpoints = False
    bench.run(3 * timeout, wall=clock == "wall", sim=clock == "sim")
    assert bench.vehicle.mode is Mode.OFFBOARD, f"silent on the {clock} clock only"
    assert OFFBOARD_LOST not in bench.link.said()
    bench.run(3 * timeout, wall=clock != "wall", sim=clock != "sim")
    assert bench.vehicle.mode is Mode.AUTO_LOITER  # COM_OBL_RC_ACT 0: Hold
    assert OFFBOARD_LOST in bench.link.said()


def test_offboard_mode_is_refused_only_after_silence_on_both_clocks() -> None:
    bench = Bench()
    bench.hold_here_setpoint()
    bench.run(5.0, wall=False)  # --speed max: the world ran ahead of the client's stream
    mode = Mode.OFFBOARD.value
    assert bench.command(mavlink.MAV_CMD_DO_SET_MODE, 1, *mode) == mavlink.MAV_RESULT_ACCEPTED
    bench.command(mavlink.MAV_CMD_DO_SET_MODE, 1, *Mode.AUTO_LOITER.value)
    bench.run(5.0, sim=False)
    assert bench.command(mavlink.MAV_CMD_DO_SET_MODE, 1, *mode) == mavlink.MAV_RESULT_DENIED


@pytest.mark.parametrize("clock", ["wall", "sim"])
def test_datalink_loss_needs_silence_on_both_clocks(clock: str) -> None:
    bench = Bench()
    bench.hover_with_a_ground_station(dl_loss_t=5)
    bench.heartbeats = False
    bench.run(8.0, wall=clock == "wall", sim=clock == "sim")
    assert bench.vehicle.mode is Mode.AUTO_LOITER, f"silent on the {clock} clock only"
    assert DATALINK_LOST not in bench.link.said()
    bench.run(8.0, wall=clock != "wall", sim=clock != "sim")
    assert bench.vehicle.mode is Mode.AUTO_LAND
    assert DATALINK_LOST in bench.link.said()
