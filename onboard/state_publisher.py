"""The agent's state on Zenoh, for dashboards and logs.

Key `modquad/agent/<id>/state`, one JSON object per sample at the agent's report rate (4 Hz):
{"id", "t" (unix s), "seq", "phase" (kind name or null), "status" (AgentStatus name),
 "passive", "dock": null or {"state", "attempts", "lateral_m", "vertical_m", "distance_m",
 "yaw_deg", "reason"}, "setpoints": {"sent", "max_gap_s"}} (the setpoints the agent handed to MAVSDK, which streams
the latest at 20 Hz itself: how many, and the longest gap between two hand-overs; the agent
re-asserts every 0.25 s, so a gap near PX4's 1 s offboard-loss timeout means a stalled agent).
"""

from __future__ import annotations

import contextlib
import json
import time
from typing import Any

from onboard.interfaces.enums import state_key


def state_dict(agent: Any) -> dict[str, Any]:
    phases = agent.phases
    phase = phases[agent.seq].kind.name if phases and agent.seq < len(phases) else None
    dock = None
    ds = agent.dock_status
    if ds is not None:
        err = ds.error
        dock = {
            "state": ds.state.name,
            "attempts": ds.attempts,
            "lateral_m": None if err is None else err.cross,
            "vertical_m": None if err is None else err.vertical,
            "distance_m": None if err is None else err.along,
            "yaw_deg": None if err is None else err.yaw * 57.29577951308232,
            "reason": ds.reason,
        }
    return {
        "id": agent.id,
        "t": time.time(),
        "seq": agent.seq,
        "phase": phase,
        "status": agent.status.name,
        "passive": agent.passive,
        "dock": dock,
        "setpoints": {
            "sent": agent.autopilot.setpoints_sent,
            "max_gap_s": round(agent.autopilot.max_setpoint_gap_s, 4),
        },
    }


class StatePublisher:
    def __init__(self, session: Any, module_id: int) -> None:
        self._pub = session.declare_publisher(state_key(module_id))

    def publish(self, agent: Any) -> None:
        self._pub.put(json.dumps(state_dict(agent), separators=(",", ":")).encode())

    def close(self) -> None:
        with contextlib.suppress(Exception):  # the session may already be closed
            self._pub.undeclare()
