"""The mock PX4 autopilot of each simulated vehicle, one module per MAVLink microservice.

`Autopilot` (vehicle.py) is the facade sitl_mock/sim.py drives; its module docstring lists the
services. Wire constants shared with the rest of the stack are defined in wire.py only.
"""

from sitl_mock.autopilot.telemetry import GCS_LINK_RATES, OFFBOARD_LINK_RATES
from sitl_mock.autopilot.vehicle import Autopilot
from sitl_mock.autopilot.wire import TAKE_COMMAND, UNDOCK_COMMAND

__all__ = ["GCS_LINK_RATES", "OFFBOARD_LINK_RATES", "TAKE_COMMAND", "UNDOCK_COMMAND", "Autopilot"]
