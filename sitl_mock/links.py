"""UDP MAVLink endpoints of one simulated vehicle, the way PX4 SITL opens them.

A link binds its own local UDP port (ephemeral unless given), sends to a default remote address
(e.g. 127.0.0.1:14540+i where MAVSDK listens with udpin), and from then on answers whichever
address last sent it a valid MAVLink 2 frame. Every datagram is parsed on its own by the stack's
one datagram parser (onboard/interfaces/datagram.py): a truncated or corrupt frame never
swallows the start of the next datagram; MAVLink 1 frames are counted and dropped. Outgoing messages are batched into
datagrams of up to MAX_DATAGRAM_BYTES (PX4 does the same), sent by `flush`.

With a fleet key (`enable_signing`, onboard/interfaces/signing.py) the link signs what it sends and drops
every frame not signed with that key for this link (unsigned, badly signed, replayed, signed
for another ground-station link), counting them in `LinkStats.signing`; such frames never
count as "heard" and never move the peer address.
"""

from __future__ import annotations

import errno
import socket
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.datagram import DatagramParser, ParseStats
from onboard.interfaces.enums import AUTOPILOT_COMPONENT
from onboard.interfaces.signing import (
    FleetKey,
    SigningClock,
    Verifier,
    enable_signing,
    pack_signed,
)

MAX_DATAGRAM_BYTES = 1400  # below the Ethernet MTU, as PX4 packs its UDP datagrams
_MAX_DATAGRAMS_PER_POLL = 64  # bound the work one busy peer can cause per loop turn
_TRANSIENT_SEND_ERRORS = {errno.ECONNREFUSED, errno.ENOBUFS, errno.EAGAIN, errno.EHOSTUNREACH}


@dataclass
class LinkStats(ParseStats):
    """The parser's counters (MAVLink 1 frames are dropped: the simulator speaks MAVLink 2
    only) and the link's own."""

    rx_datagrams: int = 0
    tx_messages: int = 0
    tx_dropped: int = 0


class UdpLink:
    """One MAVLink channel: socket, parser, outgoing sequence number and current peer."""

    def __init__(
        self,
        name: str,
        system_id: int,
        remote: tuple[str, int],
        bind_host: str = "127.0.0.1",
        local_port: int = 0,
    ) -> None:
        self.name = name
        self.remote = remote
        self.stats = LinkStats()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.bind((bind_host, local_port))
        self._encoder = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=AUTOPILOT_COMPONENT)
        self._parser = DatagramParser(stats=self.stats, mavlink1=False)
        self.peer_heard = False  # a valid frame arrived at least once
        self.signing: Verifier | None = None
        self._outbox: list[bytes] = []
        self._outbox_bytes = 0

    def enable_signing(
        self, key: FleetKey, link_id: int, name: str, clock: SigningClock | None = None
    ) -> None:
        """Sign everything sent with `link_id` (the ground-station link number + 1); accept
        only frames signed with `key` for that link id. `clock`: the process's signing clock,
        shared by encoder and decoder (and by all the simulator's vehicles)."""
        clock = clock if clock is not None else SigningClock()
        stats = self.stats.signing
        enable_signing(self._encoder, key, stats, link_id, name, clock)
        self.signing = enable_signing(self._parser.decoder, key, stats, link_id, name, clock)
        self._parser.verifier = self.signing

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def send(self, message: mavlink.MAVLink_message) -> None:
        """Queue one message; `flush` sends the batch as one datagram."""
        data = pack_signed(message, self._encoder, self.signing)
        if data is None:
            return  # signing paused (counted): the clock is behind the stored signing time
        self._encoder.seq = (self._encoder.seq + 1) % 256
        if self._outbox_bytes + len(data) > MAX_DATAGRAM_BYTES:
            self.flush()
        self._outbox.append(data)
        self._outbox_bytes += len(data)

    def flush(self) -> None:
        if not self._outbox:
            return
        count = len(self._outbox)
        data = b"".join(self._outbox)
        self._outbox.clear()
        self._outbox_bytes = 0
        try:
            self.sock.sendto(data, self.remote)
            self.stats.tx_messages += count
        except OSError as error:
            # Nobody listening yet (ICMP refused) or a full buffer: UDP semantics, drop it.
            if error.errno not in _TRANSIENT_SEND_ERRORS:
                raise
            self.stats.tx_dropped += count

    def receive(self) -> list[mavlink.MAVLink_message]:
        """Drain pending datagrams; return the valid MAVLink 2 messages among them."""
        messages: list[mavlink.MAVLink_message] = []
        for _ in range(_MAX_DATAGRAMS_PER_POLL):
            try:
                data, address = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as error:
                if error.errno in _TRANSIENT_SEND_ERRORS:
                    continue  # an ICMP error reported for an earlier send
                raise
            self.stats.rx_datagrams += 1
            valid = self._parser.messages(data, address)
            if valid:
                self.remote = address
                self.peer_heard = True
                messages.extend(valid)
        return messages
