"""A seeded MAVLink fuzzer shared by the endpoint fuzz tests (tests/test_fuzz_endpoints.py).

It makes five kinds of hostile datagram, and counts each one it makes:

- ``random``: random bytes of random length (empty and 1 byte included);
- ``magic``: a MAVLink 2 start byte and a plausible header followed by random bytes;
- ``corrupt``: a valid frame with 1-3 bytes overwritten (mostly a bad CRC; sometimes a bad
  length or id) or cut short (``truncated``);
- ``unknown_id`` / ``mavlink1``: a well-formed frame with a message id outside the dialect,
  or a valid message framed as MAVLink 1;
- ``valid_crc``: a well-formed MAVLink 2 frame with a correct CRC whose *field values* are wrong:
  any message of the dialect with hostile fields (NaN/inf floats, out-of-range enums, extreme
  integers, undecodable text) addressed to someone else, or an endpoint-specific invalid
  message (``Fuzzer.poisoned``) that the test supplies, such as MISSION_COUNT of 65535.

With a fleet key (`Fuzzer(key=...)`) the frames it builds are signed for `link_id`, and each
well-formed frame (``valid_crc``) is one of these signing kinds, counted in
``FuzzReport.signing``: ``signed`` (our key, this link, fresh: the endpoint accepts the frame
and its handlers must refuse the content), ``unsigned``, ``wrong_key``, ``wrong_link`` (our key,
another link id), ``replayed`` (an earlier ``signed`` frame, byte for byte) and ``stale`` (our
key, a new stream an hour old). Corrupted and truncated frames are corrupted signed frames.

Each endpoint decides what "invalid" means for the messages addressed to it, so the tests pass
their own generators; everything else here is generic. Randomness comes from one
``random.Random(seed)``: a failure reproduces with the printed seed.
"""

from __future__ import annotations

import math
import random
import struct
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.signing import FleetKey, enable_signing, new_key

Message = mavlink.MAVLink_message

FLOAT_POISON = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, -0.0, 1e-45, -1.0, 1e9)
INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}
# Text that is not UTF-8, has NULs inside, or is all padding.
TEXT_POISON = (b"\xff\xfe\xfd" * 20, b"a\x00b\x00c", b"", b"\xc3" * 60, b"%s%n{}" * 10)

# Signing kinds of the well-formed frames and how often each is made, with a key.
SIGNING_MIX = (
    ("signed", 0.5),
    ("unsigned", 0.15),
    ("wrong_key", 0.1),
    ("wrong_link", 0.1),
    ("replayed", 0.1),
    ("stale", 0.05),
)
STALE_S = 3600.0  # a "stale" frame's timestamp is this far in the past

# Makes one endpoint-specific invalid message, optionally with the source to send it from.
Generator = Callable[["Fuzzer"], Message | tuple[Message, tuple[int, int]]]

ALL_MESSAGE_TYPES: tuple[type[Message], ...] = tuple(
    cls for _, cls in sorted(mavlink.mavlink_map.items())
)


@dataclass
class FuzzReport:
    """How many datagrams of each kind were sent (and how long it took)."""

    counts: Counter[str] = field(default_factory=Counter)
    message_types: set[str] = field(default_factory=set)  # types of the valid-CRC frames
    seconds: float = 0.0
    signing: Counter[str] = field(default_factory=Counter)  # well-formed frames, with a key

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def line(self, endpoint: str) -> str:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()))
        text = (
            f"fuzz {endpoint}: {self.total} datagrams in {self.seconds:.1f} s ({kinds}); "
            f"{len(self.message_types)} message types with a valid CRC"
        )
        if self.signing:
            signing = ", ".join(f"{k} {v}" for k, v in sorted(self.signing.items()))
            text += f"; signing on, well-formed frames: {signing}"
        return text


class Fuzzer:
    """Hostile MAVLink datagrams from one seed, as if from (src_system, src_component).

    ``protect`` lists the (system, component) pairs of the endpoint under test: a random
    message addressed to one of them (or to broadcast 0) gets another target, so generic
    random messages never carry a valid command to the endpoint by chance; messages meant for
    the endpoint come only from the test's ``poisoned`` generators, which know what is invalid.
    """

    def __init__(
        self,
        seed: int,
        src_system: int = 255,
        src_component: int = mavlink.MAV_COMP_ID_MISSIONPLANNER,
        protect: Sequence[tuple[int, int]] = (),
        exclude_types: Iterable[str] = (),
        key: FleetKey | None = None,
        link_id: int = 1,
    ) -> None:
        self.seed = seed
        self.rng = random.Random(seed)
        self.source = (src_system, src_component)
        self.mav = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
        self.key = key
        self._signers: dict[str, mavlink.MAVLink] = {}
        self._sent_signed: deque[bytes] = deque(maxlen=256)  # for replays
        if key is not None:
            enable_signing(self.mav, key, link_id=link_id)
            self._signers = {"signed": self.mav, "unsigned": mavlink.MAVLink(None)}
            for kind, signing_key, signing_link in (
                ("wrong_key", new_key(), link_id),
                ("wrong_link", key, (link_id + 1) % 256),
                ("stale", key, link_id),
            ):
                self._signers[kind] = mavlink.MAVLink(None)
                enable_signing(self._signers[kind], signing_key, link_id=signing_link)
            stale = self._signers["stale"].signing.clock
            stale.time_source = lambda: time.time() - STALE_S
            self._signing_kinds = [kind for kind, _ in SIGNING_MIX]
            self._signing_weights = [weight for _, weight in SIGNING_MIX]
        self.protect = set(protect)
        excluded = set(exclude_types)
        self.types = [c for c in ALL_MESSAGE_TYPES if c.msgname not in excluded]
        self.report = FuzzReport()

    # -- building blocks ------------------------------------------------------------------

    def pack(
        self,
        message: Message,
        force_mavlink1: bool = False,
        source: tuple[int, int] | None = None,
        mav: mavlink.MAVLink | None = None,
    ) -> bytes:
        """A correctly framed, correctly checksummed frame (our sequence numbers advance),
        from ``source`` (system, component) or from the fuzzer's own ids; signed when the
        fuzzer has a key (``mav``: another signer of ``_signers``)."""
        mav = mav or self.mav
        mav.srcSystem, mav.srcComponent = source or self.source
        mav.seq = self.mav.seq
        data = message.pack(mav, force_mavlink1=force_mavlink1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(data)

    def signed_variant(self, message: Message, source: tuple[int, int]) -> bytes:
        """A well-formed frame of ``message`` of a random signing kind (counted)."""
        kind = self.rng.choices(self._signing_kinds, self._signing_weights)[0]
        if kind == "replayed" and not self._sent_signed:
            kind = "signed"
        self.report.signing[kind] += 1
        if kind == "replayed":
            return self.rng.choice(self._sent_signed)
        data = self.pack(message, source=source, mav=self._signers[kind])
        if kind == "signed":
            self._sent_signed.append(data)
        return data

    def float_value(self) -> float:
        if self.rng.random() < 0.6:
            return self.rng.choice(FLOAT_POISON)
        return struct.unpack("<f", self.rng.randbytes(4))[0]  # any bit pattern, NaNs included

    def int_value(self, kind: str) -> int:
        low, high = INT_RANGES[kind]
        return self.rng.choice((low, high, 0, self.rng.randint(low, high)))

    def enum_value(self, enum: str, kind: str) -> int:
        """A value of this field's type that is not one of its enum's entries (if one fits)."""
        known = set(mavlink.enums.get(enum, {}))
        low, high = INT_RANGES.get(kind, (0, 255))
        for _ in range(20):
            value = self.int_value(kind)
            if value not in known:
                return value
        return max(high, low)

    def field_value(self, cls: type[Message], name: str) -> Any:
        kind = cls.fieldtypes[cls.fieldnames.index(name)]
        length = cls.array_lengths[cls.ordered_fieldnames.index(name)]  # in wire order
        enum = cls.fieldenums_by_name.get(name)
        if kind == "char":
            return self.rng.choice((*TEXT_POISON, self.rng.randbytes(length)))[:length]

        def one() -> Any:
            if kind in ("float", "double"):
                return self.float_value()
            if enum and self.rng.random() < 0.7:
                return self.enum_value(enum, kind)
            return self.int_value(kind)

        return [one() for _ in range(length)] if length else one()

    def hostile_message(self, cls: type[Message] | None = None) -> Message:
        """A message of ``cls`` (else a random dialect type) with every field hostile and a
        target (if it has one) that is not the endpoint."""
        cls = cls or self.rng.choice(self.types)
        values = {name: self.field_value(cls, name) for name in cls.fieldnames}
        if "target_system" in values:
            values["target_system"], values["target_component"] = self.other_target(
                values["target_system"], values.get("target_component", 0)
            )
            if "target_component" not in cls.fieldnames:
                values.pop("target_component")
        return cls(**values)

    def other_target(self, system: int, component: int) -> tuple[int, int]:
        """(system, component) that is neither broadcast nor a protected endpoint."""
        protected_systems = {s for s, _ in self.protect} | {0}
        while system in protected_systems:
            system = self.rng.randint(1, 255)
        return system, component

    def poisoned(self, message: Message, *names: str) -> Message:
        """A copy of ``message`` with the named fields set to hostile values of their type."""
        cls = type(message)
        values = {name: getattr(message, name) for name in cls.fieldnames}
        for name in names:
            values[name] = self.field_value(cls, name)
        return cls(**values)

    # -- datagrams --------------------------------------------------------------------------

    def random_bytes(self) -> bytes:
        size = self.rng.choice((0, 1, 2, 10, 279, 280, 281, self.rng.randrange(1, 600)))
        return self.rng.randbytes(size)

    def magic_garbage(self) -> bytes:
        header = bytes([0xFD, self.rng.randrange(256), self.rng.choice((0, 1, 0xFF))])
        return header + self.rng.randbytes(self.rng.randrange(0, 300))

    def corrupt(self, frame: bytes) -> tuple[str, bytes]:
        if self.rng.random() < 0.25:
            return "truncated", frame[: self.rng.randrange(1, len(frame))]
        data = bytearray(frame)
        for _ in range(self.rng.randint(1, 3)):
            data[self.rng.randrange(len(data))] = self.rng.randrange(256)
        return "corrupt", bytes(data)

    def unknown_id(self) -> bytes:
        """A well-formed MAVLink 2 frame whose id is outside the dialect (CRC uncheckable)."""
        while (msg_id := self.rng.randrange(1, 2**24)) in mavlink.mavlink_map:
            pass
        payload = self.rng.randbytes(self.rng.randrange(1, 60))
        header = bytes([0xFD, len(payload), 0, 0, self.mav.seq, 255, 190])
        body = header[1:] + msg_id.to_bytes(3, "little") + payload
        crc = mavlink.x25crc(body).crc
        return header[:1] + body + crc.to_bytes(2, "little")

    def datagram(self, valid: Generator | None = None) -> bytes:
        """One hostile datagram; ``valid`` makes the endpoint-specific invalid messages (a
        message, or (message, (source system, source component)))."""
        roll = self.rng.random()
        if roll < 0.15:
            return self._count("random", self.random_bytes())
        if roll < 0.25:
            return self._count("magic", self.magic_garbage())
        if roll < 0.30:
            return self._count("unknown_id", self.unknown_id())
        if valid is not None and roll < 0.65:
            made = valid(self)
            message, source = made if isinstance(made, tuple) else (made, self.source)
        else:  # any message, from any system and component (including the endpoint's own)
            message = self.hostile_message()
            source = (self.rng.randrange(256), self.rng.randrange(256))
        if roll < 0.45:
            kind, data = self.corrupt(self.pack(message, source=source))
            return self._count(kind, data)
        if roll < 0.48 and type(message).id < 256:  # MAVLink 1 ids are one byte
            return self._count("mavlink1", self.pack(message, True, source))
        self.report.message_types.add(message.get_type())
        if self.key is not None:
            return self._count("valid_crc", self.signed_variant(message, source))
        return self._count("valid_crc", self.pack(message, source=source))

    def run(
        self,
        send: Callable[[bytes], None],
        count: int,
        seconds: float,
        valid: Generator | None = None,
        pace_every: int = 50,
        pace_s: float = 0.002,
    ) -> FuzzReport:
        """Send up to ``count`` datagrams, for at most ``seconds``; a short pause every
        ``pace_every`` datagrams keeps the endpoint's receive buffer from overflowing (the
        point is that the endpoint parses them all, not that the kernel drops them)."""
        start = time.monotonic()
        deadline = start + seconds
        for n in range(count):
            if time.monotonic() >= deadline:
                break
            try:
                send(self.datagram(valid))
            except (ValueError, struct.error, OverflowError) as exc:  # pragma: no cover
                raise AssertionError(f"fuzzer (seed {self.seed}) built a bad frame: {exc}") from exc
            if n % pace_every == pace_every - 1:
                time.sleep(pace_s)
        self.report.seconds = time.monotonic() - start
        return self.report

    def _count(self, kind: str, data: bytes) -> bytes:
        self.report.counts[kind] += 1
        return data
