"""A minimal MAVLink ground station on one UDP port, for the simulator's vehicles."""

from __future__ import annotations

import collections
import select
import socket
import time
from collections.abc import Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import px4_modes


class GroundStation:
    """A minimal MAVLink ground station on one UDP port, like QGC on 14550.

    pymavlink's `udpin` answers only the last sender, but here every vehicle sends from its own
    port; this client remembers each system id's address and sends to the right one.
    """

    def __init__(self, port: int, system_id: int = 255, component_id: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # A test that idles for a while must not find replies dropped behind a full buffer.
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", port))
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.addresses: dict[int, tuple[str, int]] = {}
        self.latest: dict[tuple[int, str], mavlink.MAVLink_message] = {}
        self._queue: collections.deque[mavlink.MAVLink_message] = collections.deque()

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _receive(self, timeout: float) -> list[mavlink.MAVLink_message]:
        readable, _, _ = select.select([self.sock], [], [], max(0.0, timeout))
        if not readable:
            return []
        data, address = self.sock.recvfrom(65535)
        messages = [m for m in self.mav.parse_buffer(data) or [] if m.get_msgId() >= 0]
        for message in messages:
            self.addresses[message.get_srcSystem()] = address
            self.latest[(message.get_srcSystem(), message.get_type())] = message
        return messages

    def wait(
        self,
        accept: Callable[[mavlink.MAVLink_message], bool],
        timeout: float = 5.0,
        what: str = "message",
    ) -> mavlink.MAVLink_message:
        """The first message from now on for which `accept` is true (or TimeoutError)."""
        deadline = time.monotonic() + timeout
        while True:
            while self._queue:  # a datagram may carry several messages: keep the rest
                message = self._queue.popleft()
                if accept(message):
                    return message
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no {what} within {timeout} s")
            self._queue.extend(self._receive(left))

    def wait_type(
        self, system_id: int, msg_type: str, timeout: float = 5.0, **fields: Any
    ) -> mavlink.MAVLink_message:
        def accept(m: mavlink.MAVLink_message) -> bool:
            if m.get_srcSystem() != system_id or m.get_type() != msg_type:
                return False
            return all(getattr(m, k) == v for k, v in fields.items())

        return self.wait(accept, timeout, f"{msg_type} {fields} from {system_id}")

    def drain(self) -> None:
        """Read and forget everything already received (keeping `latest` and addresses)."""
        self._queue.clear()
        while select.select([self.sock], [], [], 0.0)[0]:
            self._receive(0.0)

    def pump(self, seconds: float) -> None:
        """Receive (and remember the latest of each message) for `seconds`."""
        deadline = time.monotonic() + seconds
        self._queue.clear()
        while (left := deadline - time.monotonic()) > 0:
            self._receive(left)

    def discover(self, system_ids: Sequence[int], timeout: float = 5.0) -> None:
        """Wait for a heartbeat from each system id (so its address is known)."""
        missing = set(system_ids)

        def accept(m: mavlink.MAVLink_message) -> bool:
            if m.get_type() == "HEARTBEAT":
                missing.discard(m.get_srcSystem())
            return not missing

        self.wait(accept, timeout, f"heartbeats from {sorted(missing)}")

    def send(self, system_id: int, message: mavlink.MAVLink_message) -> None:
        self.send_bytes(system_id, message.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_bytes(self, system_id: int, data: bytes) -> None:
        self.sock.sendto(data, self.addresses[system_id])

    def command(
        self, system_id: int, command: int, *params: float, timeout: float = 3.0
    ) -> mavlink.MAVLink_message:
        """COMMAND_LONG to the autopilot; returns its COMMAND_ACK."""
        self.drain()  # a reply must not queue behind (or be dropped after) an old backlog
        values = [*params, *([0.0] * (7 - len(params)))]
        self.send(
            system_id, mavlink.MAVLink_command_long_message(system_id, 1, command, 0, *values)
        )
        return self.wait_type(system_id, "COMMAND_ACK", timeout, command=command)

    def heartbeat(self) -> None:
        """Announce ourselves to every known vehicle as a GCS."""
        beat = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)  # fmt: skip
        for system_id in list(self.addresses):
            self.send(system_id, beat)


def px4_mode(heartbeat: mavlink.MAVLink_message) -> tuple[int, int]:
    """(main, sub) PX4 mode of a HEARTBEAT."""
    return px4_modes(heartbeat.custom_mode)
