"""UDP MAVLink endpoints for the ground station.

One plain UDP socket per link, read with ``recvfrom`` so every datagram's peer address is known
(mavutil's ``udpin`` cannot tell two vehicles on one port apart). Each datagram is parsed on its
own by the stack's one datagram parser (onboard/interfaces/datagram.py): a truncated frame at
its end is counted and dropped, never glued to the next datagram, which may come from another
peer.

MAVLink 1 frames are accepted (decoded and delivered like MAVLink 2 ones) and counted in
``LinkStats.mavlink1``. Garbage bytes, bad-CRC frames, truncated frames and unknown message ids
are counted and skipped; no input stops the intake.

With a fleet key (`UdpLink.enable_signing`, onboard/interfaces/signing.py) every frame sent is signed and
every frame received must be signed with that key for this link (signing link id = the link's
index + 1, the same number the vehicles of that link sign with) and newer than its stream's
last: unsigned, badly signed, replayed and other links' frames are dropped and counted in
``LinkStats.signing``, on the fast path too. MAVLink 1 frames cannot be signed and are dropped
then. All links of a hub share one signing clock (the process's, persisted beside the key).
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.datagram import (
    DatagramParser,
    FastHandler,
    MessageHandler,
    ParseStats,
    Peer,
)
from onboard.interfaces.enums import GCS_COMPONENT, GCS_SYSTEM_ID
from onboard.interfaces.signing import (
    FleetKey,
    SigningClock,
    SigningCounts,
    Verifier,
    enable_signing,
    pack_signed,
)
from planner.errors import InputError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 14550
DEFAULT_URL = f"udpin:{DEFAULT_HOST}:{DEFAULT_PORT}"


# Bursts from hundreds of vehicles overflow the default ~208 KB receive buffer (see the facts note).
RECEIVE_BUFFER_BYTES = 8 * 1024 * 1024
MAX_DATAGRAM = 65535
# Datagrams read per link per wake-up before yielding to the other links and to timers.
BATCH_DATAGRAMS = 512

log = logging.getLogger("modquad.signing")


@dataclass(frozen=True)
class LinkSpec:
    """Where a link listens: ``udpin:HOST:PORT`` (port 0 picks a free port)."""

    host: str
    port: int

    @property
    def url(self) -> str:
        return f"udpin:{self.host}:{self.port}"


def parse_link_url(url: str) -> LinkSpec:
    """Parse ``udpin:HOST:PORT``, ``udp:HOST:PORT`` or ``udpin:PORT`` (host 127.0.0.1)."""
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in ("udpin", "udp"):
        raise InputError(f"bad link URL {url!r}: expected udpin:HOST:PORT, e.g. {DEFAULT_URL}")
    host, sep, port_text = rest.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise InputError(f"bad link URL {url!r}: port must be a number 0-65535")
    if not host:
        raise InputError(f"bad link URL {url!r}: empty host")
    try:
        socket.inet_aton(host)
    except OSError:
        raise InputError(f"bad link URL {url!r}: host must be an IPv4 address") from None
    return LinkSpec(host=host, port=int(port_text))


@dataclass
class LinkStats(ParseStats):
    """What a link has seen: the parser's counters (every rejected byte lands in one of them),
    and the link's own."""

    datagrams: int = 0
    bytes: int = 0
    sent: int = 0
    send_errors: int = 0


@dataclass
class UdpLink:
    """One UDP endpoint: receives from any number of peers, sends to a peer by address."""

    spec: LinkSpec
    index: int = 0
    receive_buffer: int = RECEIVE_BUFFER_BYTES
    stats: LinkStats = field(default_factory=LinkStats)

    def __post_init__(self) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.receive_buffer)
            self._sock.bind((self.spec.host, self.spec.port))
        except OSError as exc:
            self._sock.close()
            raise InputError(f"cannot listen on {self.spec.url}: {exc.strerror or exc}") from None
        self._sock.setblocking(False)
        self._address: Peer = self._sock.getsockname()
        # Decoder and encoder: decode() keeps no stream state; the encoder owns our sequence.
        self.mav = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT)
        # The parser's decoder is its own: signing it keeps receive checks apart from sending.
        self._parser = DatagramParser(stats=self.stats, index=self.index)
        self._parser.on_signed_without_key = self._signed_without_key
        self._verifier: Verifier | None = None
        self._send_lock = threading.Lock()
        # Raw-frame hook (link index, packet), e.g. the tlog: every send (`on_received`: every
        # accepted frame).
        self.on_sent: Callable[[int, bytes], None] | None = None

    @property
    def on_received(self) -> Callable[[int, bytes], None] | None:
        return self._parser.on_received

    @on_received.setter
    def on_received(self, hook: Callable[[int, bytes], None] | None) -> None:
        self._parser.on_received = hook

    def add_fast_path(
        self, message_type: type[mavlink.MAVLink_message], handler: FastHandler
    ) -> None:
        """The parser's fast path (onboard/interfaces/datagram.py DatagramParser.add_fast_path):
        frames of this type reach ``handler`` as payload tuples in wire order."""
        self._parser.add_fast_path(message_type, handler)

    def enable_signing(self, key: FleetKey, clock: SigningClock | None = None) -> None:
        """Sign what this link sends; accept only frames signed with `key` for this link (see
        module doc). `clock`: the process's signing clock (default: the key's)."""
        name = f"gcs link {self.url}"
        link_id = self.index + 1
        clock = clock if clock is not None else SigningClock.for_key(key)
        # Encoder and decoder share the clock: what the decoder verifies, the encoder signs past.
        enable_signing(self.mav, key, self.stats.signing, link_id, name, clock)
        self._verifier = enable_signing(
            self._parser.decoder, key, self.stats.signing, link_id, name, clock
        )
        self._parser.verifier = self._verifier

    @property
    def signing(self) -> Verifier | None:
        """The signature check of incoming frames, None when the link is unsigned."""
        return self._verifier

    @property
    def address(self) -> Peer:
        """The bound (host, port); with port 0 in the URL, the port the OS picked."""
        return self._address

    @property
    def url(self) -> str:
        host, port = self.address
        return f"udpin:{host}:{port}"

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()
        if self._verifier is not None:
            self._verifier.clock.close()  # the signing time is stored at exit

    # -- receiving -------------------------------------------------------------------------

    def read_available(self, handler: MessageHandler, limit: int = BATCH_DATAGRAMS) -> int:
        """Read up to ``limit`` queued datagrams without blocking; returns how many were read."""
        recvfrom = self._sock.recvfrom
        parse = self._parser.parse
        stats = self.stats
        count = 0
        while count < limit:
            try:
                data, peer = recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on a UDP socket
                continue
            count += 1
            stats.bytes += len(data)
            parse(data, peer, handler)
        stats.datagrams += count
        return count

    def parse_datagram(self, data: bytes, peer: Peer, handler: MessageHandler) -> None:
        """Split one datagram into frames, decode each and hand it over (the shared parser)."""
        self._parser.parse(data, peer, handler)

    def _signed_without_key(self) -> None:
        """Signing vehicles ignore an unsigned ground station: say so once per link."""
        if self.stats.signed_without_key == 1:
            log.warning(
                "%s: the vehicles sign their packets but no --key was given: "
                "they will ignore our commands",
                self.url,
            )

    # -- sending ---------------------------------------------------------------------------

    def send(self, peer: Peer, msg: mavlink.MAVLink_message) -> bytes:
        """Encode ``msg`` as MAVLink 2 from the ground station (signed when a key is set) and
        send it to ``peer``. Returns the frame (b"" when signing is paused: not sent)."""
        with self._send_lock:
            buf = pack_signed(msg, self.mav, self._verifier)
            if buf is None:
                return b""
            self.mav.seq = (self.mav.seq + 1) % 256
            try:
                self._sock.sendto(buf, peer)
                self.stats.sent += 1
            except OSError:
                self.stats.send_errors += 1
        if self.on_sent is not None:
            self.on_sent(self.index, buf)
        return buf


class LinkHub:
    """Any number of links read by one intake thread through one selector."""

    def __init__(self, links: Sequence[UdpLink]) -> None:
        self.links = list(links)
        self._selector = selectors.DefaultSelector()
        for link in self.links:
            self._selector.register(link, selectors.EVENT_READ, link)

    @classmethod
    def open(cls, urls: Sequence[str], receive_buffer: int = RECEIVE_BUFFER_BYTES) -> LinkHub:
        """Open one link per URL; a bad URL or busy port raises InputError before any traffic."""
        specs = [parse_link_url(url) for url in urls]
        links: list[UdpLink] = []
        try:
            for index, spec in enumerate(specs):
                links.append(UdpLink(spec, index=index, receive_buffer=receive_buffer))
        except InputError:
            for link in links:
                link.close()
            raise
        return cls(links)

    def poll(self, timeout: float, handler: MessageHandler) -> int:
        """Wait up to ``timeout`` seconds for traffic, then drain what is queued."""
        count = 0
        for key, _ in self._selector.select(timeout):
            count += key.data.read_available(handler)
        return count

    def send(self, link: int, peer: Peer, msg: mavlink.MAVLink_message) -> bytes:
        return self.links[link].send(peer, msg)

    def enable_signing(self, key: FleetKey, clock: SigningClock | None = None) -> None:
        """Every link signs with `key` and refuses what is not signed with it for that link;
        one signing clock for all (default: the key's, persisted beside the key file)."""
        clock = clock if clock is not None else SigningClock.for_key(key)
        for link in self.links:
            link.enable_signing(key, clock)

    def signing_counts(self) -> SigningCounts:
        """Refusals summed over the links (all zero when unsigned)."""
        total = SigningCounts()
        for link in self.links:
            total.add(link.stats.signing)
        return total

    def close(self) -> None:
        self._selector.close()
        for link in self.links:
            link.close()

    def __enter__(self) -> LinkHub:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
