"""Lost-ground-station failsafe of the onboard agent, modelled on PX4's data-link-loss failsafe.

PX4 declares the data link lost when no GCS HEARTBEAT arrived for COM_DL_LOSS_T seconds (only
after one was heard: a vehicle that never saw a ground station is not "lost"), never on the
ground, and then takes NAV_DLL_ACT (hold, return or land). The agent does the same for its
commander, in two stages:

1. No GCS HEARTBEAT for `loss_timeout_s` while flying: HOLD (the phase running is interrupted,
   exactly as the ground station's hold command does).
2. Still none `land_after_s` later: LAND.

If the ground station comes back before the landing starts, the agent stays held: it resumes
phases only when the ground station starts one (barrier) or sends continue; nothing resumes on
its own. A landing that started goes on (as in PX4, regaining the link does not undo the action).

Structures. A passive module (riding in a structure, or a docker that has snapped on) does not
command its vehicle: the structure's master does. So a passive module never holds or lands by
itself (that would be a module trying to leave the structure); it reports the loss and stays
passive, and the structure's master, which runs the same failsafe on the same lost link, holds
and lands the whole structure. A module docked into (the waiting side) is its structure's master
and acts normally.

`GcsLossMonitor` is the pure state machine (feed it the clock); `FailsafeDriver` runs it in the
agent and turns its actions into the agent's own hold/land commands and reports (STATUSTEXT,
Zenoh key `modquad/agent/<id>/failsafe`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import failsafe_key
from onboard.ticks import sleep_to_next_tick

DEFAULT_LOSS_TIMEOUT_S = 5.0
DEFAULT_LAND_AFTER_S = 30.0
TICK_S = 0.25


class LinkState(Enum):
    NEVER_HEARD = "never_heard"  # no GCS heartbeat yet: the failsafe is not armed
    CONNECTED = "connected"
    LOST_HOLDING = "lost_holding"  # stage 1: holding (or riding, if passive)
    LOST_LANDING = "lost_landing"  # stage 2: landing (commanded, or already under way)


class Action(Enum):
    NONE = "none"
    HOLD = "hold"
    LAND = "land"
    REPORT = "report"  # a state change to report, nothing to command


@dataclass(frozen=True)
class FailsafeConfig:
    loss_timeout_s: float = DEFAULT_LOSS_TIMEOUT_S
    land_after_s: float = DEFAULT_LAND_AFTER_S  # after the hold; < 0: hold, never land

    def __post_init__(self) -> None:
        if not (math.isfinite(self.loss_timeout_s) and self.loss_timeout_s > 0):
            raise ValueError(f"--gcs-loss-timeout must be > 0 s, got {self.loss_timeout_s:g}")
        if not math.isfinite(self.land_after_s):
            raise ValueError(f"--gcs-loss-land-after must be finite, got {self.land_after_s:g}")


@dataclass(frozen=True)
class Decision:
    action: Action
    state: LinkState
    reason: str = ""


_NOTHING = Action.NONE


class GcsLossMonitor:
    """The failsafe's state machine: `heard()` on every GCS heartbeat, `update()` periodically
    with whether the vehicle flies, whether this module is passive in a structure and whether
    the agent is already landing."""

    def __init__(self, config: FailsafeConfig) -> None:
        self.config = config
        self.state = LinkState.NEVER_HEARD
        self.last_heard: float | None = None
        self.lost_at: float | None = None  # when stage 1 began

    def heard(self, now: float) -> Decision:
        self.last_heard = now
        before, self.state = self.state, LinkState.CONNECTED
        self.lost_at = None
        if before is LinkState.NEVER_HEARD:
            return Decision(Action.REPORT, self.state, "ground station connected")
        if before is LinkState.LOST_HOLDING:
            why = "ground station regained: holding until it starts a phase"
            return Decision(Action.REPORT, self.state, why)
        if before is LinkState.LOST_LANDING:
            return Decision(Action.REPORT, self.state, "ground station regained: landing goes on")
        return Decision(_NOTHING, self.state)

    def update(self, now: float, in_air: bool, passive: bool, landing: bool = False) -> Decision:
        if self.last_heard is None:
            return Decision(_NOTHING, self.state)
        silent = now - self.last_heard
        if self.state is LinkState.CONNECTED:
            if silent <= self.config.loss_timeout_s or not in_air:
                return Decision(_NOTHING, self.state)  # PX4: no data-link failsafe on the ground
            self.lost_at = now
            lost = f"ground station lost ({silent:.1f} s)"
            if landing:
                self.state = LinkState.LOST_LANDING
                return Decision(Action.REPORT, self.state, f"{lost}: landing goes on")
            self.state = LinkState.LOST_HOLDING
            if passive:
                why = f"{lost}: riding, the structure's master acts"
                return Decision(Action.REPORT, self.state, why)
            return Decision(Action.HOLD, self.state, f"{lost}: holding")
        if self.state is LinkState.LOST_HOLDING:
            assert self.lost_at is not None
            land_after = self.config.land_after_s
            if land_after < 0 or now - self.lost_at < land_after or not in_air:
                return Decision(_NOTHING, self.state)
            self.state = LinkState.LOST_LANDING
            if passive:
                return Decision(Action.REPORT, self.state, "ground station lost: riding down")
            why = f"ground station lost for {silent:.1f} s: landing"
            return Decision(Action.LAND, self.state, why)
        return Decision(_NOTHING, self.state)


def _seconds(text: str, positive: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not math.isfinite(value) or (positive and value <= 0):
        raise argparse.ArgumentTypeError(
            f"expected {'a positive' if positive else 'a finite'} number of seconds, got {text!r}"
        )
    return value


def add_failsafe_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--gcs-loss-timeout",
        type=lambda text: _seconds(text, positive=True),
        default=DEFAULT_LOSS_TIMEOUT_S,
        metavar="S",
        help="hold when no ground-station heartbeat for S s in flight "
        f"(default {DEFAULT_LOSS_TIMEOUT_S:g}; like PX4's COM_DL_LOSS_T)",
    )
    parser.add_argument(
        "--gcs-loss-land-after",
        type=lambda text: _seconds(text, positive=False),
        default=DEFAULT_LAND_AFTER_S,
        metavar="S",
        help=f"then land S s later (default {DEFAULT_LAND_AFTER_S:g}; negative: hold only)",
    )


def config_from_args(args: argparse.Namespace) -> FailsafeConfig:
    """The agent's failsafe settings (defaults when the namespace lacks them)."""
    return FailsafeConfig(
        getattr(args, "gcs_loss_timeout", DEFAULT_LOSS_TIMEOUT_S),
        getattr(args, "gcs_loss_land_after", DEFAULT_LAND_AFTER_S),
    )


class FailsafeDriver:
    """Runs the monitor inside the agent: GCS heartbeats from the agent's MAVLink connection,
    actions through the agent's own hold/land commands, reports by STATUSTEXT and Zenoh."""

    def __init__(
        self, agent: Any, config: FailsafeConfig, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.agent = agent
        self.monitor = GcsLossMonitor(config)
        self.clock = clock
        self.reason = ""
        self._publisher: Any = None
        # Every message the agent's connection parses passes the hooks (pymavlink mavfile).
        agent.gcs.conn.message_hooks.append(self._on_message)

    def _on_message(self, _conn: Any, msg: Any) -> None:
        if msg.get_type() == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS:
            self._apply(self.monitor.heard(self.clock()))

    def tick(self) -> None:
        telemetry = getattr(self.agent.autopilot, "telemetry", None)
        in_air = bool(getattr(telemetry, "in_air", False))
        landing = getattr(self.agent.status, "name", "") == "LANDING"
        decision = self.monitor.update(self.clock(), in_air, bool(self.agent.passive), landing)
        self._apply(decision)

    async def run(self) -> None:
        while True:
            self.tick()
            await sleep_to_next_tick(TICK_S)

    def _apply(self, decision: Decision) -> None:
        if decision.action is Action.NONE:
            return
        self.reason = decision.reason
        lost = decision.state in (LinkState.LOST_HOLDING, LinkState.LOST_LANDING)
        severity = mavlink.MAV_SEVERITY_CRITICAL if lost else mavlink.MAV_SEVERITY_NOTICE
        self.agent.gcs.statustext(f"failsafe: {decision.reason}", severity)
        if decision.action is Action.HOLD:
            self.agent.command(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, (0.0,) * 7)
        elif decision.action is Action.LAND:
            self.agent.command(mavlink.MAV_CMD_NAV_LAND, (0.0,) * 7)
        self._publish(decision)

    def _publish(self, decision: Decision) -> None:
        session = getattr(self.agent, "zenoh", None)
        if session is None:
            return
        with contextlib.suppress(Exception):  # reporting must never stop the failsafe
            if self._publisher is None:
                self._publisher = session.declare_publisher(failsafe_key(self.agent.id))
            payload = {
                "id": self.agent.id,
                "t": time.time(),
                "state": decision.state.value,
                "action": decision.action.value,
                "reason": decision.reason,
            }
            self._publisher.put(json.dumps(payload, separators=(",", ":")).encode())
