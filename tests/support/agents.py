"""Test-side ground station for one onboard agent: speaks the agent exchange with pymavlink.

It listens on a free UDP port on 127.0.0.1 (the agent's `--gcs udpout:127.0.0.1:<port>`), so
every agent under test gets its own harness and replies always reach the right agent. Every
wait has a timeout; everything received is recorded for assertions. With a fleet key it signs
what it sends and accepts only what is signed with that key, like the ground station.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import AGENT_COMPONENT
from onboard.interfaces.phases import (
    DOCK_STATE_NAME,
    MISSION_TYPE,
    AgentStatus,
    DockState,
    MissionItemFields,
    ModeWord,
    Phase,
    decode_item,
    encode_phase,
)
from onboard.interfaces.signing import FleetKey, SigningCounts, enable_signing
from tests.support.ports import free_udp_port
from tests.support.processes import stop_process

GCS_SYSTEM = 255
GCS_COMPONENT = mavlink.MAV_COMP_ID_MISSIONPLANNER
# A modquad-agent process is up (its first IDLE heartbeat) after importing OpenCV, MAVSDK and
# Zenoh: 2-13 s measured on two cores busy with the suite's flights, and once over 20 s (a CI
# run beside the 41-module hourglass). A wait on the heartbeat, so a quick start costs nothing.
AGENT_UP_TIMEOUT_S = 60.0


@dataclass
class Received:
    heartbeats: list[ModeWord] = field(default_factory=list)
    statustexts: list[tuple[int, str]] = field(default_factory=list)
    reached: list[int] = field(default_factory=list)
    dock_states: list[DockState] = field(default_factory=list)
    mission_current: Any = None


class AgentHarness:
    """One agent's ground station. `url` is what to pass to the agent's --gcs."""

    def __init__(self, agent_id: int, port: int | None = None, key: FleetKey | None = None) -> None:
        self.agent_id = agent_id
        self.port = port or free_udp_port()
        self.conn: Any = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{self.port}",
            source_system=GCS_SYSTEM,
            source_component=GCS_COMPONENT,
            dialect="common",
        )
        self.mav: Any = self.conn.mav
        self.got = Received()
        self._chunks: dict[int, dict[int, str]] = {}
        self.signing_counts = SigningCounts()
        if key is not None:
            self.use_key(key)

    def use_key(self, key: FleetKey) -> None:
        """From now on sign with `key` and accept only what is signed with it."""
        enable_signing(self.mav, key, self.signing_counts, link_id=1, name="agent harness")

    @property
    def url(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def close(self) -> None:
        self.conn.close()

    # ------------------------------------------------------------------ receiving

    def _record(self, msg: Any) -> None:
        if msg.get_srcSystem() != self.agent_id or msg.get_srcComponent() != AGENT_COMPONENT:
            return
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.got.heartbeats.append(ModeWord.decode(msg.custom_mode))
        elif kind == "STATUSTEXT":
            self._statustext(msg)
        elif kind == "MISSION_ITEM_REACHED":
            self.got.reached.append(msg.seq)
        elif kind == "MISSION_CURRENT":
            self.got.mission_current = msg
        elif kind == "NAMED_VALUE_INT" and msg.name == DOCK_STATE_NAME:
            self.got.dock_states.append(DockState(msg.value))

    def _statustext(self, msg: Any) -> None:
        """Record a STATUSTEXT, joining MAVLink 2 chunks (same id != 0) into one text."""
        if msg.id == 0:
            self.got.statustexts.append((msg.severity, msg.text))
            return
        parts = self._chunks.setdefault(msg.id, {})
        parts[msg.chunk_seq] = msg.text
        if len(msg.text) < 50:  # the last chunk is short (pymavlink strips the NUL padding)
            text = "".join(parts[i] for i in sorted(parts))
            del self._chunks[msg.id]
            self.got.statustexts.append((msg.severity, text))

    def recv(
        self, types: Sequence[str], timeout: float, match: Callable[[Any], bool] = bool
    ) -> Any:
        """The next message from the agent of one of `types` satisfying `match`, or None."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.conn.recv_match(blocking=True, timeout=min(left, 0.1))
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            self._record(msg)
            if (
                msg.get_srcSystem() == self.agent_id
                and msg.get_srcComponent() == AGENT_COMPONENT
                and msg.get_type() in types
                and match(msg)
            ):
                return msg
        return None

    def wait_mode(self, predicate: Callable[[ModeWord], bool], timeout: float) -> ModeWord | None:
        """The first agent HEARTBEAT whose mode word satisfies `predicate`."""
        msg = self.recv(["HEARTBEAT"], timeout, lambda m: predicate(ModeWord.decode(m.custom_mode)))
        return None if msg is None else ModeWord.decode(msg.custom_mode)

    def wait_status(self, status: AgentStatus, seq: int | None, timeout: float) -> ModeWord | None:
        return self.wait_mode(
            lambda w: w.status is status and (seq is None or w.seq == seq), timeout
        )

    def wait_text(self, needle: str, timeout: float) -> str | None:
        """A (joined) STATUSTEXT containing `needle`, received before or within `timeout`."""
        deadline = time.monotonic() + timeout
        while True:
            for _, text in self.got.statustexts:
                if needle in text:
                    return text
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.recv(["STATUSTEXT"], min(left, 0.2))

    # ------------------------------------------------------------------ mission protocol

    def _target(self) -> tuple[int, int]:
        return self.agent_id, AGENT_COMPONENT

    def upload(self, phases: Sequence[Phase], timeout: float = 5.0) -> int | None:
        """Upload phases; the MISSION_ACK result (0 accepted), None on timeout."""
        return self.upload_items([encode_phase(p) for p in phases], timeout)

    def upload_items(
        self,
        items: Sequence[MissionItemFields],
        timeout: float = 5.0,
        seq_of: Callable[[int], int] = int,
    ) -> int | None:
        """Upload raw items (to test rejections); `seq_of` maps the requested seq to the seq we
        put on the item we send (identity unless testing out-of-order items)."""
        self.mav.mission_count_send(*self._target(), len(items), MISSION_TYPE)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.recv(["MISSION_REQUEST_INT", "MISSION_ACK"], deadline - time.monotonic())
            if msg is None:
                return None
            if msg.get_type() == "MISSION_ACK":
                return msg.type
            item = items[msg.seq]
            self.mav.send(item.to_message(*self._target(), seq_of(msg.seq)))
        return None

    def download(self, timeout: float = 5.0) -> list[Phase] | None:
        self.mav.mission_request_list_send(*self._target(), MISSION_TYPE)
        count = self.recv(["MISSION_COUNT"], timeout)
        if count is None:
            return None
        phases = []
        for seq in range(count.count):
            self.mav.mission_request_int_send(*self._target(), seq, MISSION_TYPE)
            item = self.recv(["MISSION_ITEM_INT"], timeout, lambda m, s=seq: m.seq == s)
            if item is None:
                return None
            phases.append(decode_item(MissionItemFields.from_message(item)))
        self.mav.mission_ack_send(*self._target(), mavlink.MAV_MISSION_ACCEPTED, MISSION_TYPE)
        return phases

    def clear(self, timeout: float = 3.0) -> int | None:
        self.mav.mission_clear_all_send(*self._target(), MISSION_TYPE)
        ack = self.recv(["MISSION_ACK"], timeout)
        return None if ack is None else ack.type

    # ------------------------------------------------------------------ commands

    def command(
        self, command: int, params: Sequence[float] = (), timeout: float = 3.0
    ) -> int | None:
        """COMMAND_LONG to the agent, retried like a careful ground station; the result."""
        padded = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(3):
            self.mav.command_long_send(*self._target(), command, confirmation, *padded)
            ack = self.recv(["COMMAND_ACK"], timeout / 3, lambda m: m.command == command)
            if ack is not None:
                return ack.result
        return None

    def start(self, seq: int, timeout: float = 3.0) -> int | None:
        """The barrier: "start phase seq" (MAV_CMD_DO_SET_MISSION_CURRENT)."""
        return self.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, [seq], timeout)


@contextlib.contextmanager
def agent_without_vehicle(
    harness: AgentHarness,
    *extra_args: str,
    up_within_s: float = AGENT_UP_TIMEOUT_S,
    autopilot: str | None = None,
    env: dict[str, str] | None = None,
) -> Iterator[subprocess.Popen[str]]:
    """`modquad-agent` talking to `harness` as its ground station. Without `autopilot` its
    autopilot link points at a port nobody sends to (it keeps waiting for a vehicle, so only
    its ground-station side runs). `env`: its environment (default: ours). Up when it reports
    IDLE; stopped (then the harness closed) on exit."""
    autopilot = autopilot or f"udpin://127.0.0.1:{free_udp_port()}"
    command = [sys.executable, "-m", "onboard.agent", "--id", str(harness.agent_id)]
    command += ["--autopilot", autopilot, "--gcs", harness.url]
    process = subprocess.Popen(
        [*command, *extra_args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        up = harness.wait_status(AgentStatus.IDLE, None, up_within_s)
        assert up is not None, "no agent heartbeat"
        yield process
    finally:
        stop_process(process)
        if process.stderr is not None:
            process.stderr.close()
        harness.close()
