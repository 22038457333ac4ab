"""The agent's Zenoh state: what a dashboard reads about phase, docking and the setpoint stream."""

from __future__ import annotations

import json
from types import SimpleNamespace

from onboard.docking import DockStatus
from onboard.docking_control import BodyVelocity, LineError
from onboard.interfaces.phases import AgentStatus, DockState
from onboard.state_publisher import state_dict


def test_state_reports_docking_errors_and_the_setpoint_stream_gap() -> None:
    agent = SimpleNamespace(
        id=4,
        seq=2,
        phases=[],
        status=AgentStatus.RUNNING,
        passive=False,
        dock_status=DockStatus(
            DockState.APPROACH, 1, LineError(0.5, 0.003, -0.001, 0.01), BodyVelocity(0.2)
        ),
        autopilot=SimpleNamespace(setpoints_sent=1234, max_setpoint_gap_s=0.0712),
    )
    state = json.loads(json.dumps(state_dict(agent)))  # what goes on the wire
    assert state["dock"]["state"] == "APPROACH"
    assert state["dock"]["lateral_m"] == 0.003 and state["dock"]["distance_m"] == 0.5
    assert state["setpoints"] == {"sent": 1234, "max_gap_s": 0.0712}
