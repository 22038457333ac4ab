"""The phase <-> MISSION_ITEM_INT encoding the ground station and the agents share."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import PHASE_COMMAND
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import (
    AgentStatus,
    Dock,
    DockedInto,
    DockState,
    Hold,
    Land,
    ModeWord,
    PhaseItemError,
    Ride,
    Stage,
    Takeoff,
    Undock,
    decode_item,
    encode_phase,
    enu_yaw_to_heading_deg,
    global_to_offset,
    heading_deg_to_enu_yaw,
    offset_to_global,
)

EXAMPLES = [
    Takeoff(altitude_m=1.5),
    Stage(latitude_deg=47.3977419, longitude_deg=8.5455938, altitude_m=2.0, heading_deg=270.0),
    Hold(duration_s=3.0, barrier=False),
    Dock(tag_module=7, tag_face=Face.RIGHT, max_attempts=4, timeout_s=60.0),
    Dock(tag_module=7, tag_face=Face.LEFT, hold_gap_m=0.75),  # a multi step's later docker
    DockedInto(docking_master=3, face=Face.LEFT),
    Ride(master=2, barrier=False),
    Undock(face=Face.FRONT, retreat_m=1.0),
    Land(),
]


@pytest.mark.parametrize("phase", EXAMPLES, ids=lambda p: p.kind.name)
def test_every_phase_survives_the_round_trip(phase) -> None:
    item = encode_phase(phase)
    assert item.command == PHASE_COMMAND
    assert item.param1 == float(phase.kind)
    assert item.autocontinue == (0 if phase.barrier else 1)
    assert decode_item(item) == phase


def _bad(phase, **changes) -> PhaseItemError:
    item = dataclasses.replace(encode_phase(phase), **changes)
    with pytest.raises(PhaseItemError) as info:
        decode_item(item)
    return info.value


@pytest.mark.parametrize(
    ("phase", "changes", "result", "words"),
    [
        (Land(), {"param1": 99.0}, mavlink.MAV_MISSION_INVALID_PARAM1, "unknown phase kind"),
        (Land(), {"param1": math.nan}, mavlink.MAV_MISSION_INVALID_PARAM1, "finite"),
        (
            Land(),
            {"command": mavlink.MAV_CMD_NAV_WAYPOINT},
            mavlink.MAV_MISSION_UNSUPPORTED,
            "not a phase",
        ),
        (Land(), {"mission_type": 1}, mavlink.MAV_MISSION_UNSUPPORTED, "mission type"),
        (Land(), {"frame": 6}, mavlink.MAV_MISSION_UNSUPPORTED_FRAME, "frame"),
        (Takeoff(), {"z": 500.0}, mavlink.MAV_MISSION_INVALID_PARAM7, "altitude"),
        (Dock(tag_module=2), {"param2": 0.0}, mavlink.MAV_MISSION_INVALID_PARAM2, "tag module"),
        (Dock(tag_module=2), {"param2": 2.5}, mavlink.MAV_MISSION_INVALID_PARAM2, "integer"),
        (Dock(tag_module=2), {"param3": 4.0}, mavlink.MAV_MISSION_INVALID_PARAM3, "front"),
        (Dock(tag_module=2), {"param3": 9.0}, mavlink.MAV_MISSION_INVALID_PARAM3, "face code"),
        (Dock(tag_module=2), {"x": 0}, mavlink.MAV_MISSION_INVALID_PARAM5_X, "attempts"),
        (Dock(tag_module=2), {"z": -0.5}, mavlink.MAV_MISSION_INVALID_PARAM7, "hold gap"),
        (Dock(tag_module=2), {"z": 9.0}, mavlink.MAV_MISSION_INVALID_PARAM7, "hold gap"),
        (Dock(tag_module=2), {"z": math.nan}, mavlink.MAV_MISSION_INVALID_PARAM7, "finite"),
        (Stage(), {"param2": 360.0}, mavlink.MAV_MISSION_INVALID_PARAM2, "heading"),
        (Stage(), {"x": 91 * 10**7}, mavlink.MAV_MISSION_INVALID_PARAM5_X, "latitude"),
        (Hold(), {"param4": -1.0}, mavlink.MAV_MISSION_INVALID_PARAM4, "timeout"),
        (Ride(master=1), {"y": 5}, mavlink.MAV_MISSION_INVALID_PARAM6_Y, "y = 0"),
        (Land(), {"autocontinue": 2}, mavlink.MAV_MISSION_INVALID, "autocontinue"),
    ],
)
def test_bad_items_are_refused_with_the_right_result_and_reason(
    phase, changes, result, words
) -> None:
    error = _bad(phase, **changes)
    assert error.result == result
    assert words in str(error)


def test_encoding_refuses_a_phase_it_could_not_read_back() -> None:
    with pytest.raises(PhaseItemError):
        encode_phase(Dock(tag_module=0))


@given(
    seq=st.integers(0, 254),
    kind=st.integers(0, 8),
    status=st.sampled_from(list(AgentStatus)),
    dock=st.sampled_from(list(DockState)),
)
def test_mode_word_round_trip(seq: int, kind: int, status: AgentStatus, dock: DockState) -> None:
    word = ModeWord(seq, kind, status, dock)
    assert ModeWord.decode(word.encode()) == word
    assert 0 <= word.encode() < 2**32


def test_mode_word_tells_the_barrier_which_phases_are_complete() -> None:
    waiting_at_2 = ModeWord(2, 4, AgentStatus.WAITING, DockState.IDLE)
    assert waiting_at_2.completed(1) and not waiting_at_2.completed(2)
    done_at_3 = ModeWord(3, 8, AgentStatus.DONE, DockState.IDLE)
    assert done_at_3.completed(3)
    assert not ModeWord(255, 0, AgentStatus.IDLE, DockState.IDLE).completed(0)


def test_position_helpers_invert_each_other() -> None:
    lat, lon = offset_to_global(47.397742, 8.545594, east_m=12.5, north_m=-3.25)
    east, north = global_to_offset(47.397742, 8.545594, lat, lon)
    assert east == pytest.approx(12.5, abs=1e-6) and north == pytest.approx(-3.25, abs=1e-6)
    assert enu_yaw_to_heading_deg(0.0) == pytest.approx(90.0)  # facing east
    assert enu_yaw_to_heading_deg(math.pi / 2) == pytest.approx(0.0)  # facing north
    assert heading_deg_to_enu_yaw(180.0) == pytest.approx(-math.pi / 2)
