"""The navigator: what the vehicle flies in each mode (PX4's navigator and position control).

A mode change picks a `Task`; `update` steers the task by sending `MotionTarget`s to the World
(velocity while far, a position setpoint inside ARRIVE_RADIUS_M) and ends it (takeoff done,
landed, home reached). The mission's items drive the same tasks (`Mission`). Also here: PX4's
auto-disarm after landing or when no takeoff follows arming (sim time).
"""

from __future__ import annotations

import math
from enum import Enum
from typing import TYPE_CHECKING

from sitl_mock.autopilot.frames import Vec3
from sitl_mock.autopilot.wire import Mode
from sitl_mock.world import Estimate, MotionTarget

if TYPE_CHECKING:
    from sitl_mock.autopilot.vehicle import Autopilot

ARRIVE_RADIUS_M = 0.3  # switch from velocity steering to a position setpoint inside this
STEER_GAIN = 1.0  # 1/s: commanded speed per metre of error, before saturation


class Task(Enum):
    """What the navigator is doing inside the current mode."""

    IDLE = "idle"  # on the ground, motors at idle or off
    HOLD = "hold"
    TAKEOFF = "takeoff"
    GOTO = "goto"
    LAND = "land"
    RTL_CLIMB = "rtl_climb"
    RTL_RETURN = "rtl_return"
    OFFBOARD = "offboard"


class Navigator:
    """Mode transitions and the task flown in each mode."""

    def __init__(self, vehicle: Autopilot) -> None:
        self.vehicle = vehicle
        self.task = Task.IDLE
        self.target: Vec3 = (0.0, 0.0, 0.0)  # ENU, estimate frame
        self.yaw_target: float | None = None
        self.speed_override: float | None = None  # DO_CHANGE_SPEED / reposition speed
        self._armed_at_sim = 0.0
        self._landed_since_sim: float | None = None
        self._has_flown = False

    def _command(self, target: MotionTarget) -> None:
        self.vehicle.world.command(self.vehicle.vid, target)

    # --- modes -------------------------------------------------------------------------------

    def set_mode(self, mode: Mode) -> None:
        vehicle = self.vehicle
        if mode is not vehicle.mode:
            self.speed_override = None
        if vehicle.mode is Mode.OFFBOARD and mode is not Mode.OFFBOARD:
            # Offboard set the heading: what follows holds the one the vehicle has now (PX4),
            # not a yaw target left from before (a stale takeoff heading turned a docked pair
            # 90 degrees when its master's agent left offboard).
            self.yaw_target = None
        vehicle.mode = mode
        self.enter_mode(mode)

    def enter_mode(self, mode: Mode) -> None:
        """Choose the task for `mode` given the current flight state."""
        vehicle = self.vehicle
        if not vehicle.armed:
            self.idle_on_ground()
            return
        if mode is Mode.OFFBOARD:
            self.task = Task.OFFBOARD
            setpoint = vehicle.offboard.setpoint
            if setpoint is not None:
                self._command(setpoint)
        elif mode is Mode.AUTO_LAND:
            est = vehicle.estimate()
            self.target = (est.x, est.y, est.z)
            self.task = Task.LAND
        elif mode is Mode.AUTO_RTL:
            self.task = Task.RTL_CLIMB
        elif mode is Mode.AUTO_MISSION:
            vehicle.mission.resume()
        elif mode is Mode.AUTO_TAKEOFF:
            pass  # set up by the takeoff command
        elif vehicle.landed():
            self.idle_on_ground()
        else:
            self.hold_here()

    def on_armed(self) -> None:
        """Motors just started: restart the auto-disarm clocks."""
        vehicle = self.vehicle
        self._armed_at_sim = vehicle.world.t
        self._has_flown = not vehicle.landed()
        self._landed_since_sim = None

    # --- tasks -------------------------------------------------------------------------------

    def idle_on_ground(self) -> None:
        self.task = Task.IDLE
        self._command(MotionTarget(position=None, velocity=(0.0, 0.0, 0.0), yaw=None, yaw_rate=0.0))  # fmt: skip

    def hold_here(self) -> None:
        est = self.vehicle.estimate()
        self.hold_at((est.x, est.y, est.z))

    def hold_at(self, point: Vec3) -> None:
        self.task = Task.HOLD
        self.target = point
        yaw = self.yaw_target if self.yaw_target is not None else self.vehicle.estimate().yaw
        self.yaw_target = yaw
        self._command(MotionTarget(position=point, velocity=None, yaw=yaw, yaw_rate=None))

    def fly(self, task: Task, target: Vec3) -> None:
        """Start `task` (TAKEOFF, GOTO, LAND) toward `target`."""
        self.target = target
        self.task = task

    def _cruise_speed(self) -> float:
        params = self.vehicle.params
        speed = self.speed_override or params["MPC_XY_CRUISE"]
        return min(speed, params["MPC_XY_VEL_MAX"])

    def _steer(self, target: Vec3, v_xy: float, v_up: float, v_down: float) -> bool:
        """Fly toward `target` (estimate frame) at bounded speed; True once within reach."""
        est = self.vehicle.estimate()
        ex, ey, ez = target[0] - est.x, target[1] - est.y, target[2] - est.z
        yaw = self.yaw_target
        if math.sqrt(ex * ex + ey * ey + ez * ez) < ARRIVE_RADIUS_M:
            self._command(MotionTarget(position=target, velocity=None, yaw=yaw, yaw_rate=None))
            return True
        vx, vy = STEER_GAIN * ex, STEER_GAIN * ey
        horizontal = math.hypot(vx, vy)
        if horizontal > v_xy > 0:
            vx, vy = vx * v_xy / horizontal, vy * v_xy / horizontal
        vz = max(-v_down, min(v_up, STEER_GAIN * ez))
        self._command(MotionTarget(position=None, velocity=(vx, vy, vz), yaw=yaw, yaw_rate=None))
        return False

    def update(self, est: Estimate) -> None:
        """Steer the current task one control step (armed only)."""
        vehicle = self.vehicle
        if not vehicle.armed:
            return
        if not vehicle.landed():
            self._has_flown = True
        params = vehicle.params
        task = self.task
        if task is Task.TAKEOFF:
            v_up = params["MPC_TKO_SPEED"]
            if self._steer(self.target, 1.0, v_up, v_up) or est.z >= self.target[2] - 0.2:
                self._takeoff_complete()
        elif task is Task.GOTO:
            v_z = params["MPC_Z_VEL_MAX_UP"]
            v_dn = params["MPC_Z_VEL_MAX_DN"]
            if self._steer(self.target, self._cruise_speed(), v_z, v_dn):
                self.task = Task.HOLD
        elif task is Task.LAND:
            self._update_land()
        elif task in (Task.RTL_CLIMB, Task.RTL_RETURN):
            self._update_rtl(est)
        if vehicle.mode is Mode.AUTO_MISSION:
            vehicle.mission.update(est)

    def _takeoff_complete(self) -> None:
        vehicle = self.vehicle
        if vehicle.mode is Mode.AUTO_TAKEOFF:
            vehicle.mode = Mode.AUTO_LOITER  # PX4 holds after a takeoff
            self.hold_at(self.target)
        elif vehicle.mode is Mode.AUTO_MISSION:
            self.task = Task.HOLD
            vehicle.mission.start_item()

    def _update_land(self) -> None:
        if self.vehicle.landed() and self._has_flown:
            self.idle_on_ground()
            return
        # Horizontal: hold the landing point; vertical: descend at the landing speed.
        position = (self.target[0], self.target[1], math.nan)
        velocity = (math.nan, math.nan, -self.vehicle.params["MPC_LAND_SPEED"])
        self._command(MotionTarget(position=position, velocity=velocity, yaw=self.yaw_target, yaw_rate=None))  # fmt: skip

    def _update_rtl(self, est: Estimate) -> None:
        vehicle = self.vehicle
        home = vehicle.home
        assert home is not None
        return_z = max(est.z, home.z + vehicle.params["RTL_RETURN_ALT"])
        if self.task is Task.RTL_CLIMB:
            v_up = vehicle.params["MPC_Z_VEL_MAX_UP"]
            if self._steer((est.x, est.y, return_z), 0.0, v_up, v_up) or est.z >= return_z - 0.3:
                self.task = Task.RTL_RETURN
                self.target = (home.x, home.y, est.z)
        elif self._steer(self.target, self._cruise_speed(), 1.0, 1.0):
            self.task = Task.LAND
            self.target = (home.x, home.y, est.z)

    def update_auto_disarm(self) -> None:
        vehicle = self.vehicle
        if not vehicle.armed:
            return
        if not vehicle.landed():
            self._landed_since_sim = None
            return
        t = vehicle.world.t
        if self._landed_since_sim is None:
            self._landed_since_sim = t
        if self._has_flown:
            delay = vehicle.params["COM_DISARM_LAND"]
            if delay >= 0 and t - self._landed_since_sim >= delay:
                vehicle.commander.disarm_now("Disarmed by landing")
        elif self.task is not Task.TAKEOFF:
            delay = vehicle.params["COM_DISARM_PRFLT"]
            if delay >= 0 and t - self._armed_at_sim >= delay:
                vehicle.commander.disarm_now("Disarmed by auto preflight disarming")
