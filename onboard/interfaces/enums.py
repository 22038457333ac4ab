"""Every wire constant of the stack, once: MAVLink component ids, the custom vehicle and agent
commands, PX4's flight-mode numbers, the Zenoh key names and the agent's slide speed.

The phase protocol's own encoding (phase kinds, face codes, the HEARTBEAT mode word, the
NAMED_VALUE names) is in onboard/interfaces/phases.py; the face order in
onboard/interfaces/faces.py. docs/PROTOCOL.md ("Where each constant is defined") lists them.
"""

from __future__ import annotations

from enum import IntEnum

from pymavlink.dialects.v20 import common as mavlink

# ---------------------------------------------------------------- MAVLink addresses

AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1: each vehicle's autopilot
AGENT_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191: the onboard agent
GCS_SYSTEM_ID = 255
GCS_COMPONENT = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190, what QGC and MAVProxy use

# ---------------------------------------------------------------- custom commands (COMMAND_LONG)

# To the vehicle: open the latch on one face, param1 = Face.quarter (0 front, 1 left, 2 back,
# 3 right); param2 = UNDOCK_PARTIAL: open our latch only (the part splits when its last opens).
UNDOCK_COMMAND = mavlink.MAV_CMD_USER_1  # 31010
UNDOCK_PARTIAL = 1.0
PHASE_COMMAND = mavlink.MAV_CMD_USER_2  # 31011: a mission item's command, param1 = phase kind
ABORT_COMMAND = mavlink.MAV_CMD_USER_3  # 31012: to the agent: hold, then land
TAKE_COMMAND = mavlink.MAV_CMD_USER_4  # 31013: to the vehicle: become our structure's master
# To the agent: the dockers this DOCK phase waits for have latched; close in past its hold gap.
# param1 = that DOCK's seq, so a late clear cannot release another phase; repeats are harmless.
CLEAR_COMMAND = mavlink.MAV_CMD_USER_5  # 31014

# ---------------------------------------------------------------- PX4 flight modes

PX4_MAIN_MODE_SHIFT = 16  # HEARTBEAT custom_mode: main mode in bits 16-23 (px4_custom_mode.h)
PX4_SUB_MODE_SHIFT = 24  # sub mode in bits 24-31


class Px4MainMode(IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8
    SIMPLE = 9
    TERMINATION = 10


class Px4AutoSubMode(IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    FOLLOW_TARGET = 8
    PRECLAND = 9
    VTOL_TAKEOFF = 10


PX4_MAIN_MODES: dict[int, str] = {mode.value: mode.name for mode in Px4MainMode}
PX4_AUTO_SUB_MODES: dict[int, str] = {mode.value: mode.name for mode in Px4AutoSubMode}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """A HEARTBEAT's custom_mode for PX4 main mode `main` and sub mode `sub`."""
    return (main << PX4_MAIN_MODE_SHIFT) | (sub << PX4_SUB_MODE_SHIFT)


def px4_modes(custom_mode: int) -> tuple[int, int]:
    """(main mode, sub mode) of a PX4 HEARTBEAT's custom_mode."""
    return (custom_mode >> PX4_MAIN_MODE_SHIFT) & 0xFF, (custom_mode >> PX4_SUB_MODE_SHIFT) & 0xFF


def px4_mode_name(custom_mode: int) -> str:
    """PX4 flight mode of a HEARTBEAT's custom_mode, e.g. ``POSCTL`` or ``AUTO.LOITER``."""
    main, sub = px4_modes(custom_mode)
    name = PX4_MAIN_MODES.get(main)
    if name is None:
        return f"PX4({main}.{sub})"
    if main == Px4MainMode.AUTO:
        return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, str(sub))}"
    return name


# ---------------------------------------------------------------- Zenoh keys

SIM_KEY_PREFIX = "modquad/sim"
WORLD_KEY = f"{SIM_KEY_PREFIX}/world"  # WorldSnapshot JSON (sitl_mock/bodies.py), <= 60 Hz
WORLD_EVENTS_KEY = f"{SIM_KEY_PREFIX}/events"  # one JSON world event per sample (dock, ...)
CALIBRATION_KEY = f"{SIM_KEY_PREFIX}/calibration"  # camera + tag calibration JSON (queryable)
# The simulated latch sensor of module <id>: {"id", "t", "faces": {face: module or null},
# "master", "structure"} (sitl_mock/world_publisher.py sends it, sitl_mock/sensors.py reads it).
LATCH_KEY_FORMAT = SIM_KEY_PREFIX + "/latch/{id}"
# A simulated camera in use reports the frame its agent has acted on: {"t", "period"} or
# {"release": true} (sitl_mock/pacing.py; the simulator's clock waits for the slowest).
PACE_KEY_FORMAT = SIM_KEY_PREFIX + "/pace/{id}"
PACE_KEY_ALL = SIM_KEY_PREFIX + "/pace/*"
AGENT_STATE_KEY_FORMAT = "modquad/agent/{id}/state"  # onboard/state_publisher.py
FAILSAFE_KEY_FORMAT = "modquad/agent/{id}/failsafe"  # onboard/failsafe.py
# A docking agent's camera frame (JPEG) with its detection (onboard/camera_publisher.py)
CAMERA_KEY_FORMAT = "modquad/agent/{id}/camera"
FLEET_KEY = "modquad/gcs/fleet"  # gcs/state_publisher.py: the fleet's state
FLEET_EVENTS_KEY = "modquad/gcs/events"  # gcs/state_publisher.py: one fleet event per sample


def latch_key(module_id: int) -> str:
    return LATCH_KEY_FORMAT.format(id=module_id)


def pace_key(module_id: int) -> str:
    return PACE_KEY_FORMAT.format(id=module_id)


def state_key(module_id: int) -> str:
    return AGENT_STATE_KEY_FORMAT.format(id=module_id)


def failsafe_key(module_id: int) -> str:
    return FAILSAFE_KEY_FORMAT.format(id=module_id)


def camera_key(module_id: int) -> str:
    return CAMERA_KEY_FORMAT.format(id=module_id)


# ---------------------------------------------------------------- behaviour the wire relies on

# m/s: how fast a LEAD phase rises and slides its part clear; the ground station sizes LEAD's
# timeout with it (gcs/reconfiguration_missions.py).
SLIDE_SPEED_MS = 0.3
