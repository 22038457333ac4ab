"""The mock PX4 autopilot of each simulated vehicle, one module per MAVLink microservice.

`Autopilot` (vehicle.py) is the facade sitl_mock/sim.py drives; its module docstring lists the
services. Wire constants shared with the rest of the stack are in wire.py.
"""

from sitl_mock.autopilot.telemetry import GCS_LINK_RATES, OFFBOARD_LINK_RATES, LinkState
from sitl_mock.autopilot.vehicle import Autopilot
from sitl_mock.autopilot.wire import TAKE_COMMAND, UNDOCK_COMMAND, UNDOCK_FACES, Mode

__all__ = [
    "GCS_LINK_RATES",
    "OFFBOARD_LINK_RATES",
    "TAKE_COMMAND",
    "UNDOCK_COMMAND",
    "UNDOCK_FACES",
    "Autopilot",
    "LinkState",
    "Mode",
]
