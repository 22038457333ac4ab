"""The parameter protocol server (list, read, set) over the vehicle's `ParamStore`.

The parameters themselves (names, types, ranges, bytewise INT32 encoding) are
sitl_mock/params.py; this is only their MAVLink service.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

if TYPE_CHECKING:
    from sitl_mock.autopilot.telemetry import LinkState
    from sitl_mock.autopilot.vehicle import Autopilot

Message = mavlink.MAVLink_message


class ParamServer:
    """Answers PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET like PX4."""

    def __init__(self, vehicle: Autopilot) -> None:
        self.vehicle = vehicle

    def _value_message(self, name: str) -> Message:
        params = self.vehicle.params
        return mavlink.MAVLink_param_value_message(
            name.encode(), params.wire_value(name), params.kind(name), len(params), params.index_of(name)
        )  # fmt: skip

    def on_request_list(self, state: LinkState, message: Message, now: float) -> None:
        for name in self.vehicle.params.names():
            state.link.send(self._value_message(name))

    def on_request_read(self, state: LinkState, message: Message, now: float) -> None:
        params = self.vehicle.params
        name = params.name_at(message.param_index) if message.param_index >= 0 else None
        if name is None:
            name = _param_name(message.param_id)
        if name in params.names():
            state.link.send(self._value_message(name))

    def on_set(self, state: LinkState, message: Message, now: float) -> None:
        vehicle = self.vehicle
        name = _param_name(message.param_id)
        if name not in vehicle.params.names():
            return  # PX4 ignores unknown names (the client's read times out)
        refusal = vehicle.params.set_from_wire(name, message.param_value, message.param_type)
        if refusal:
            vehicle.notify(f"Param rejected: {refusal}", mavlink.MAV_SEVERITY_WARNING)
        # PX4 echoes the (possibly unchanged) value on all links.
        for link_state in vehicle.links:
            link_state.link.send(self._value_message(name))


def _param_name(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]
