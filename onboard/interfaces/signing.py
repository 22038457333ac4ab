"""MAVLink 2 message signing for the fleet: the key file, and signing on a pymavlink MAVLink object.

This is the one place that knows the key-file format and how signing is set up; the ground
station (gcs/link.py), the agent (onboard/gcs_link.py) and the simulator (sitl_mock/links.py)
all call `enable_signing`. It is one of the module's definitions (onboard/interfaces/), which
all three may import; it imports nothing but pymavlink and `planner.errors`.

Key file (`modquad-key/1`), created 0600 and refused when group or others may read it:

    {"format": "modquad-key/1", "key": "<64 hex digits: the 32-byte secret>"}

Signing follows https://mavlink.io/en/guide/message_signing.html. Departures from and additions
to pymavlink's own handling (`MAVLink.check_signature`, which `enable_signing` replaces):

- the stream's timestamp is recorded only after the signature is verified (pymavlink records
  it first, so one forged packet with a far-future timestamp would lock the real sender's
  stream out);
- a frame is valid on one link only: its signed link id must be the receiving link's own
  (`link id = ground-station link number + 1` on both ends, docs/SECURITY.md), so a frame
  recorded on one ground-station link and replayed to another is refused (`wrong_link`);
- one `SigningClock` per process holds the timestamp that every MAVLink object of the process
  signs with and that every verified incoming frame advances (the spec's "adopt a newer incoming
  timestamp", which pymavlink applies only to the object that verified); it follows the wall
  clock (pymavlink only counts packets, so a quiet sender falls more than the one-minute "new
  stream" window behind a receiver that restarts), is persisted beside the key file at least
  every SAVE_EVERY_S and at exit, and starts from max(clock, stored). While the wall clock reads
  more than a minute before the last stored clock reading (a board without a real-time clock,
  before time sync) nothing is signed or accepted, unless allowed (`allow_behind`, or the
  environment variable MODQUAD_ALLOW_CLOCK_BEHIND=1: then the stored time is the start).

Every unsigned packet is refused: no message id is exempt.
"""

from __future__ import annotations

import atexit
import errno
import hashlib
import json
import logging
import os
import secrets
import stat
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from planner.errors import InputError

KEY_FORMAT = "modquad-key/1"
KEY_BYTES = 32
DEFAULT_KEY_PATH = Path("~/.config/modquad/fleet.key")
FINGERPRINT_HEX = 8
MAVLINK_EPOCH_S = 1420070400  # 2015-01-01 UTC: signing timestamps count 10 µs from here
NEW_STREAM_WINDOW = 60 * 100_000  # a new stream may start at most one minute in the past
REPORT_EVERY_S = 10.0  # at most one rejection log line per link this often
SAVE_EVERY_S = 30.0  # the signing time is stored at least this often while in use (spec: 60 s)
TIME_FORMAT = "modquad-signing-time/1"
TIME_SUFFIX = ".timestamp"  # the stored signing time lives beside the key: fleet.key.timestamp
ALLOW_CLOCK_BEHIND_ENV = "MODQUAD_ALLOW_CLOCK_BEHIND"

_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13: link id, 6-byte timestamp, 6-byte sig
_TIMESTAMP = struct.Struct("<IH")
_V2_MAGIC = mavlink.PROTOCOL_MARKER_V2

log = logging.getLogger("modquad.signing")


class KeyFileError(InputError):
    """A key file that cannot be used: one line naming the file."""


# ------------------------------------------------------------------ the key file


@dataclass(frozen=True)
class FleetKey:
    """The fleet's 32-byte secret. Its repr and str never show the secret."""

    secret: bytes = field(repr=False)
    path: Path | None = None

    @property
    def fingerprint(self) -> str:
        """First hex digits of sha256(secret): tells keys apart, reveals nothing usable."""
        return hashlib.sha256(self.secret).hexdigest()[:FINGERPRINT_HEX]


def new_key() -> FleetKey:
    return FleetKey(secrets.token_bytes(KEY_BYTES))


def key_path(path: str | os.PathLike[str] | None) -> Path:
    """The given path, or the default one, with ~ expanded."""
    return Path(path if path is not None else DEFAULT_KEY_PATH).expanduser()


def load_key(path: str | os.PathLike[str] | None) -> FleetKey:
    """Read a key file; KeyFileError (one line) when missing, readable by others or malformed."""
    file = key_path(path)
    try:
        fd = os.open(file, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        raise KeyFileError(
            f"key file {file}: not found (create one: modquad-gcs keys new)"
        ) from None
    except OSError as exc:
        raise KeyFileError(f"key file {file}: {exc.strerror or exc}") from None
    with os.fdopen(fd, "rb") as handle:
        info = os.fstat(handle.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise KeyFileError(f"key file {file}: not a regular file")
        if info.st_mode & 0o077:
            raise KeyFileError(
                f"key file {file}: mode {stat.S_IMODE(info.st_mode):04o} lets others read it; "
                f"chmod 600 {file}"
            )
        data = handle.read(4096)
    return FleetKey(_parse_key(data, file), file)


def _parse_key(data: bytes, file: Path) -> bytes:
    bad = f"key file {file}: not a {KEY_FORMAT} file"
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise KeyFileError(f"{bad} (not JSON)") from None
    if not isinstance(doc, dict) or doc.get("format") != KEY_FORMAT:
        raise KeyFileError(f'{bad} (needs "format": "{KEY_FORMAT}")')
    text = doc.get("key")
    if not isinstance(text, str) or len(text) != 2 * KEY_BYTES:
        raise KeyFileError(f'{bad} ("key" must be {2 * KEY_BYTES} hex digits)')
    try:
        return bytes.fromhex(text)
    except ValueError:
        raise KeyFileError(f'{bad} ("key" must be {2 * KEY_BYTES} hex digits)') from None


def write_key(key: FleetKey, path: str | os.PathLike[str], overwrite: bool = False) -> Path:
    """Write `key` to `path` with mode 0600 (a new directory gets 0700); returns the path.

    Written to a 0600 temporary file beside it, then put in place: never a moment readable by
    others, never half written. Without `overwrite` it is put in place by a hard link, which
    fails if the name exists, so a file another writer created meanwhile is never replaced."""
    file = key_path(path)
    try:
        file.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        tmp = file.with_name(f".{file.name}.{secrets.token_hex(4)}.tmp")
        text = json.dumps({"format": KEY_FORMAT, "key": key.secret.hex()}) + "\n"
        _write_new(tmp, text)
        try:
            if overwrite:
                os.replace(tmp, file)
            else:
                _link_new(tmp, file, text)
        finally:
            tmp.unlink(missing_ok=True)
    except OSError as exc:
        raise KeyFileError(f"key file {file}: {exc.strerror or exc}") from None
    return file


def _write_new(file: Path, text: str) -> None:
    """Create `file` (0600, never an existing one or through a symlink), write it, fsync it."""
    fd = os.open(file, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fchmod(handle.fileno(), 0o600)  # whatever the umask did
            os.fsync(handle.fileno())
    except BaseException:
        file.unlink(missing_ok=True)
        raise


def _link_new(tmp: Path, file: Path, text: str) -> None:
    """Give `tmp` the name `file` too, unless that name exists (KeyFileError)."""
    try:
        try:
            os.link(tmp, file)  # EEXIST if the name exists, whoever made it and when
        except OSError as exc:
            if exc.errno not in _NO_HARD_LINKS:
                raise
            # A file system without hard links (a FAT card): create the name itself,
            # exclusively. A crash while writing can leave it short; load_key refuses that.
            _write_new(file, text)
    except FileExistsError:
        raise KeyFileError(f"key file {file}: exists (use --force to replace it)") from None


_NO_HARD_LINKS = {errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK, errno.ENOSYS}


# ------------------------------------------------------------------ the signing clock


class SigningTimeError(InputError):
    """A stored signing-time file that cannot be used: one line naming the file."""


class SigningPaused(RuntimeError):
    """Raised while packing a frame when the clock is behind the stored signing time: the
    frame is not sent (the links catch it and count it in `SigningCounts.unsent`)."""


def now_timestamp(time_source: Callable[[], float] = time.time) -> int:
    """The signing clock: 10 µs units since 2015-01-01 UTC (0 for a clock before 2015)."""
    return int((max(time_source(), MAVLINK_EPOCH_S) - MAVLINK_EPOCH_S) * 100_000)


def time_file_of(key: FleetKey) -> Path | None:
    """Where the signing time of `key`'s users is stored: beside the key file (None for a key
    that has no file). The key file's format is not touched."""
    return None if key.path is None else key.path.with_name(key.path.name + TIME_SUFFIX)


def _allowed_by_environment() -> bool:
    return os.environ.get(ALLOW_CLOCK_BEHIND_ENV, "").strip().lower() in ("1", "yes", "true")


class SigningClock:
    """The signing timestamp of one process, shared by all its MAVLink objects (senders and
    verifiers alike), optionally persisted to `store`.

    The next outgoing timestamp is max(wall clock, last + 1) where `last` is the highest
    timestamp sent, adopted from a verified incoming frame, or stored by an earlier run.
    `time_source` (seconds since 1970, default time.time) is injectable for tests. The store
    holds {"format", "timestamp": last, "clock": the highest wall-clock reading seen}; the clock
    is *behind* when it reads more than NEW_STREAM_WINDOW before that stored reading, and then
    nothing is signed or accepted unless `allow_behind` (default: the environment variable
    MODQUAD_ALLOW_CLOCK_BEHIND)."""

    def __init__(
        self,
        store: Path | None = None,
        *,
        time_source: Callable[[], float] = time.time,
        allow_behind: bool | None = None,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.store = store
        self.time_source = time_source
        self.allow_behind = _allowed_by_environment() if allow_behind is None else allow_behind
        self._monotonic = monotonic
        self._lock = threading.Lock()
        stored_timestamp, stored_clock = self._load() if store is not None else (0, 0)
        self._last = max(stored_timestamp, stored_clock)  # start from max(clock, stored)
        self._clock_seen = stored_clock  # highest wall-clock reading, stored or seen by us
        self._resume_at = 0 if self.allow_behind else stored_clock - NEW_STREAM_WINDOW
        self._said_behind = False
        self._next_save = monotonic() + SAVE_EVERY_S
        self._save_failed = False
        if store is not None:
            atexit.register(self._save_at_exit)

    @classmethod
    def for_key(cls, key: FleetKey) -> SigningClock:
        """The process's clock for `key`, persisted beside its key file: one per file, so the
        agents hosted in one process (and the ground station's links) share it."""
        store = time_file_of(key)
        if store is None:
            return cls()
        store = store.resolve()
        clock = _CLOCKS.get(store)
        if clock is None:
            clock = _CLOCKS[store] = cls(store)
        return clock

    # -- reading the clock

    def wall(self) -> int:
        return now_timestamp(self.time_source)

    def behind(self) -> bool:
        """True while signing is paused: the wall clock reads more than a minute before the
        clock reading stored by the last run (said once on the `modquad.signing` logger)."""
        if self._resume_at <= 0 or self.wall() >= self._resume_at:
            if self._said_behind:
                self._said_behind = False
                log.warning("signing resumed: the clock has caught up with %s", self.store)
            return False
        if not self._said_behind:
            self._said_behind = True
            log.warning(
                "signing paused: the clock reads %.0f s before the time stored in %s (a clock "
                "without time sync?): nothing is signed or accepted until it catches up; set "
                "%s=1 to sign from the stored time instead",
                (self._resume_at + NEW_STREAM_WINDOW - self.wall()) / 100_000,
                self.store,
                ALLOW_CLOCK_BEHIND_ENV,
            )
        return True

    def now(self) -> int:
        """The current signing time: max(wall clock, last timestamp used or adopted)."""
        return max(self.wall(), self._last)

    def next_outgoing(self) -> int:
        """The timestamp for the next frame sent; SigningPaused while the clock is behind."""
        if self._resume_at > 0 and self.behind():
            raise SigningPaused("the clock is behind the stored signing time")
        return max(self.wall(), self._last + 1)

    def advance(self, timestamp: int) -> None:
        """`timestamp` was sent, or came in verified: never sign with it or below again."""
        with self._lock:
            if timestamp > self._last:
                self._last = timestamp
        if self.store is not None and self._monotonic() >= self._next_save:
            self.save()

    # -- the store

    def _load(self) -> tuple[int, int]:
        assert self.store is not None
        try:
            data = self.store.read_bytes()
        except FileNotFoundError:
            return 0, 0  # first run with this key here
        except OSError as exc:
            raise SigningTimeError(f"signing time {self.store}: {exc.strerror or exc}") from None
        try:
            doc = json.loads(data.decode("utf-8"))
            if not isinstance(doc, dict) or doc.get("format") != TIME_FORMAT:
                raise ValueError
            timestamp, clock = doc["timestamp"], doc["clock"]
            if not all(isinstance(v, int) and 0 <= v < 1 << 48 for v in (timestamp, clock)):
                raise ValueError
        except (UnicodeDecodeError, ValueError, KeyError):
            raise SigningTimeError(
                f"signing time {self.store}: not a {TIME_FORMAT} file (remove it only if this "
                "machine's clock is right: it guards against replays after a clock reset)"
            ) from None
        return timestamp, clock

    def save(self) -> None:
        """Store the signing time (0600, temporary file + fsync + rename); a failure is one
        warning, then signing goes on unpersisted."""
        if self.store is None:
            return
        self._next_save = self._monotonic() + SAVE_EVERY_S
        with self._lock:
            wall = self.wall()
            self._clock_seen = max(self._clock_seen, wall)
            timestamp = max(self._last, wall)
            doc = {"format": TIME_FORMAT, "timestamp": timestamp, "clock": self._clock_seen}
        tmp = self.store.with_name(f".{self.store.name}.{secrets.token_hex(4)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            try:
                with os.fdopen(fd, "w", encoding="utf-8") as handle:
                    json.dump(doc, handle)
                    handle.flush()
                    os.fsync(handle.fileno())
                os.replace(tmp, self.store)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
            _fsync_directory(self.store.parent)
        except OSError as exc:
            if not self._save_failed:
                self._save_failed = True
                log.warning(
                    "signing time %s not stored: %s (replays after a clock reset are not refused)",
                    self.store,
                    exc.strerror or exc,
                )

    def close(self) -> None:
        """Store the time now (at exit); the clock stays usable (and is stored again by whoever
        closes it last)."""
        self.save()
        atexit.unregister(self._save_at_exit)

    def _save_at_exit(self) -> None:
        if self.store is not None and self.store.parent.is_dir():  # not a removed temp folder
            self.save()


_CLOCKS: dict[Path, SigningClock] = {}  # SigningClock.for_key: one per time file and process


def _fsync_directory(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ------------------------------------------------------------------ signing on a link


@dataclass
class SigningCounts:
    """What signing refused on one link (and what it let through)."""

    accepted: int = 0  # signed with our key, for this link, timestamp new
    unsigned: int = 0
    bad_signature: int = 0  # signed, but not with our key (or altered)
    replayed: int = 0  # signed with our key, timestamp not newer than the stream's last
    wrong_link: int = 0  # signed with our key for another link (a frame replayed across links)
    clock_behind: int = 0  # refused because our clock is behind the stored signing time
    unsent: int = 0  # frames of ours not sent for the same reason

    @property
    def rejected(self) -> int:
        return (
            self.unsigned + self.bad_signature + self.replayed + self.wrong_link + self.clock_behind
        )

    def describe(self) -> str:
        text = (
            f"{self.rejected} packets rejected ({self.unsigned} unsigned, "
            f"{self.bad_signature} bad signature, {self.replayed} replayed, "
            f"{self.wrong_link} wrong link)"
        )
        if self.clock_behind or self.unsent:
            text += (
                f"; clock behind the stored signing time: {self.clock_behind} refused, "
                f"{self.unsent} not sent"
            )
        return text

    def add(self, other: SigningCounts) -> None:
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))


class _ClockedSigning(mavlink.MAVLinkSigning):
    """pymavlink's signing state whose timestamp is the process's SigningClock.

    pymavlink's `sign_packet` reads `timestamp` for the frame, then does `timestamp += 1`."""

    def __init__(self, clock: SigningClock) -> None:
        self.clock = clock
        super().__init__()

    @property  # type: ignore[override]
    def timestamp(self) -> int:
        return self.clock.next_outgoing()

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        if value:  # MAVLinkSigning.__init__ sets 0
            self.clock.advance(value - 1)  # value = the timestamp just sent + 1


class Verifier:
    """Checks incoming signatures for one MAVLink object (one link) and counts refusals."""

    def __init__(
        self,
        secret: bytes,
        counts: SigningCounts,
        name: str,
        link_id: int,
        clock: SigningClock,
    ) -> None:
        self.secret = secret
        self.counts = counts
        self.name = name
        self.link_id = link_id
        self.clock = clock
        self.streams: dict[tuple[int, int, int], int] = {}
        self._check_failed = False
        self._reported = SigningCounts()
        self._last_report = -float("inf")

    def check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """Replaces MAVLink.check_signature: signature first, then link and timestamp."""
        ok = self.verify(bytes(msgbuf), src_system, src_component)
        self._check_failed = not ok
        return ok

    def verify(self, frame: bytes, src_system: int, src_component: int) -> bool:
        """True for a frame signed with our key for this link and newer than its stream's
        last (counted either way)."""
        signature = frame[-6:]
        digest = hashlib.sha256(self.secret + frame[:-6]).digest()[:6]
        counts = self.counts
        if not secrets.compare_digest(digest, signature):
            counts.bad_signature += 1
            return self._refused()
        link_id = frame[-13]
        if link_id != self.link_id:
            counts.wrong_link += 1
            return self._refused()
        clock = self.clock
        if clock._resume_at > 0 and clock.behind():
            counts.clock_behind += 1
            return self._refused()
        low, high = _TIMESTAMP.unpack_from(frame, len(frame) - 12)
        timestamp = low | high << 32
        stream = (link_id, src_system, src_component)
        last = self.streams.get(stream)
        if last is not None and timestamp <= last:
            counts.replayed += 1
            return self._refused()
        if last is None and timestamp + NEW_STREAM_WINDOW < clock.now():
            counts.replayed += 1  # a new stream more than a minute old: a recording
            return self._refused()
        self.streams[stream] = timestamp
        clock.advance(timestamp)  # the spec: the sender adopts a newer incoming timestamp
        counts.accepted += 1
        return True

    def verify_frame(self, frame: bytes) -> bool:
        """`verify` for a whole MAVLink 2 frame whose CRC is already checked (the ground
        station's fast path): unsigned frames are refused and counted here too."""
        if frame[0] != _V2_MAGIC or not frame[2] & mavlink.MAVLINK_IFLAG_SIGNED:
            self.refuse_unsigned()
            return False
        return self.verify(frame, frame[5], frame[6])

    def refuse_unsigned(self) -> None:
        self.counts.unsigned += 1
        self._refused()

    def allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        """pymavlink asks after a failed check too: only a frame that was not checked (no
        signature at all) counts as unsigned."""
        if self._check_failed:
            self._check_failed = False
        else:
            self.refuse_unsigned()
        return False

    def _refused(self) -> bool:
        now = time.monotonic()
        if now - self._last_report >= REPORT_EVERY_S:
            self._last_report = now
            log.warning("%s: signing on: %s so far", self.name, self.counts.describe())
        return False

    def take_report(self) -> str | None:
        """A summary if anything was rejected since the last call (for STATUSTEXT or a log)."""
        c, r = self.counts, self._reported
        if (c.rejected, c.unsent) == (r.rejected, r.unsent):
            return None
        self._reported = SigningCounts()
        self._reported.add(c)
        return f"{self.name}: {c.describe()}"


def enable_signing(
    mav: Any,
    key: FleetKey,
    counts: SigningCounts | None = None,
    link_id: int = 0,
    name: str = "link",
    clock: SigningClock | None = None,
) -> Verifier:
    """Sign everything `mav` sends with `link_id` and refuse every incoming frame not signed
    with `key` for that same link id.

    `mav` is a pymavlink MAVLink object (for a mavutil connection: `conn.mav`); `counts`
    collects the refusals (a new SigningCounts if None); `clock` is the process's signing time
    (shared by every MAVLink object of a link and of the process, so what one verifies the
    others sign past; a new unpersisted one if None). Returns the verifier, which the ground
    station's fast path also calls directly. `mav.send` drops (and counts) a frame while the
    clock is behind (SigningPaused); code that calls `message.pack(mav)` catches it itself."""
    counts = counts if counts is not None else SigningCounts()
    clock = clock if clock is not None else SigningClock()
    signing = _ClockedSigning(clock)
    signing.secret_key = key.secret
    signing.sign_outgoing = True
    signing.link_id = link_id & 0xFF
    verifier = Verifier(key.secret, counts, name, signing.link_id, clock)
    signing.allow_unsigned_callback = verifier.allow_unsigned
    mav.signing = signing
    mav.check_signature = verifier.check_signature  # the instance's, not pymavlink's
    send = type(mav).send

    def send_unless_paused(message: Any, force_mavlink1: bool = False) -> None:
        try:
            send(mav, message, force_mavlink1)
        except SigningPaused:
            counts.unsent += 1

    mav.send = send_unless_paused
    return verifier


def pack_signed(message: Any, mav: Any, verifier: Verifier | None) -> bytes | None:
    """`message.pack(mav)`, or None (counted as unsent) while signing is paused."""
    try:
        return bytes(message.pack(mav))
    except SigningPaused:
        if verifier is not None:
            verifier.counts.unsent += 1
        return None
