"""MAVLink 2 message signing for the fleet: the key file, and signing on a pymavlink MAVLink object.

This is the one place that knows the key-file format and how signing is set up; the ground
station (gcs/link.py), the agent (onboard/gcs_link.py) and the simulator (sitl_mock/links.py)
all call `enable_signing`. It is one of the module's definitions (onboard/interfaces/), which
all three may import; it imports nothing but pymavlink and `planner.errors`.

Key file (`modquad-key/1`), created 0600 and refused when group or others may read it:

    {"format": "modquad-key/1", "key": "<64 hex digits: the 32-byte secret>"}

Signing follows https://mavlink.io/en/guide/message_signing.html. Two departures from
pymavlink's own receive check (`MAVLink.check_signature`), which `enable_signing` replaces:
the stream's timestamp is recorded only after the signature is verified (pymavlink records it
first, so one forged packet with a far-future timestamp would lock the real sender's stream
out), and the local timestamp follows the wall clock (pymavlink only counts packets, so a quiet
sender falls more than the one-minute "new stream" window behind a receiver that restarts).
Every unsigned packet is refused: no message id is exempt.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import secrets
import stat
import struct
import time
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


# ------------------------------------------------------------------ signing on a link


@dataclass
class SigningCounts:
    """What signing refused on one link (and what it let through)."""

    accepted: int = 0  # signed with our key, timestamp new
    unsigned: int = 0
    bad_signature: int = 0  # signed, but not with our key (or altered)
    replayed: int = 0  # signed with our key, timestamp not newer than the stream's last

    @property
    def rejected(self) -> int:
        return self.unsigned + self.bad_signature + self.replayed

    def describe(self) -> str:
        return (
            f"{self.rejected} packets rejected ({self.unsigned} unsigned, "
            f"{self.bad_signature} bad signature, {self.replayed} replayed)"
        )


def now_timestamp() -> int:
    """The signing clock: 10 µs units since 2015-01-01 UTC."""
    return int((max(time.time(), MAVLINK_EPOCH_S) - MAVLINK_EPOCH_S) * 100_000)


class _ClockedSigning(mavlink.MAVLinkSigning):
    """pymavlink's signing state whose timestamp never falls behind the wall clock."""

    def __init__(self) -> None:
        self._timestamp = 0
        super().__init__()

    @property  # type: ignore[override]
    def timestamp(self) -> int:
        return max(self._timestamp, now_timestamp())

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._timestamp = value


class Verifier:
    """Checks incoming signatures for one MAVLink object (one link) and counts refusals."""

    def __init__(self, mav: Any, secret: bytes, counts: SigningCounts, name: str) -> None:
        self.mav = mav
        self.secret = secret
        self.counts = counts
        self.name = name
        self._check_failed = False
        self._reported = SigningCounts()
        self._last_report = -float("inf")

    def check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """Replaces MAVLink.check_signature: signature first, then the stream's timestamp."""
        ok = self.verify(bytes(msgbuf), src_system, src_component)
        self._check_failed = not ok
        return ok

    def verify(self, frame: bytes, src_system: int, src_component: int) -> bool:
        """True for a frame signed with our key and newer than its stream's last (counted)."""
        signature = frame[-6:]
        digest = hashlib.sha256(self.secret + frame[:-6]).digest()[:6]
        if not secrets.compare_digest(digest, signature):
            self.counts.bad_signature += 1
            self._maybe_report()
            return False
        low, high = _TIMESTAMP.unpack_from(frame, len(frame) - 12)
        timestamp = low | high << 32
        stream = (frame[-13], src_system, src_component)
        streams = self.mav.signing.stream_timestamps
        last = streams.get(stream)
        if last is not None and timestamp <= last:
            self.counts.replayed += 1
            self._maybe_report()
            return False
        if last is None and timestamp + NEW_STREAM_WINDOW < self.mav.signing.timestamp:
            self.counts.replayed += 1  # a new stream more than a minute old: a recording
            self._maybe_report()
            return False
        streams[stream] = timestamp
        self.mav.signing.timestamp = max(self.mav.signing._timestamp, timestamp)
        self.counts.accepted += 1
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
        self._maybe_report()

    def allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        """pymavlink asks after a failed check too: only a frame that was not checked (no
        signature at all) counts as unsigned."""
        if self._check_failed:
            self._check_failed = False
        else:
            self.refuse_unsigned()
        return False

    def _maybe_report(self) -> None:
        now = time.monotonic()
        if now - self._last_report < REPORT_EVERY_S:
            return
        self._last_report = now
        log.warning("%s: signing on: %s so far", self.name, self.counts.describe())

    def take_report(self) -> str | None:
        """A summary if anything was rejected since the last call (for STATUSTEXT or a log)."""
        c, r = self.counts, self._reported
        if c.rejected == r.rejected:
            return None
        self._reported = SigningCounts(c.accepted, c.unsigned, c.bad_signature, c.replayed)
        return f"{self.name}: {c.describe()}"


def enable_signing(
    mav: Any,
    key: FleetKey,
    counts: SigningCounts | None = None,
    link_id: int = 0,
    name: str = "link",
) -> Verifier:
    """Sign everything `mav` sends and refuse every incoming frame not signed with `key`.

    `mav` is a pymavlink MAVLink object (for a mavutil connection: `conn.mav`); `counts`
    collects the refusals (a new SigningCounts if None). Returns the verifier, which the ground
    station's fast path also calls directly."""
    counts = counts if counts is not None else SigningCounts()
    signing = _ClockedSigning()
    signing.secret_key = key.secret
    signing.sign_outgoing = True
    signing.link_id = link_id & 0xFF
    verifier = Verifier(mav, key.secret, counts, name)
    signing.allow_unsigned_callback = verifier.allow_unsigned
    mav.signing = signing
    mav.check_signature = verifier.check_signature  # the instance's, not pymavlink's
    return verifier
