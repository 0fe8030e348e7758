"""MAVLink 2 message signing for the ground-station links (MAVLink's "Message signing").

The secret key is the SHA-256 of a passphrase (surrounding white space stripped), as
MAVProxy's `signing setup PASSPHRASE` and QGroundControl derive it, so a user types the
same passphrase into their ground station. With a key, an endpoint signs everything it
sends and accepts only frames signed with the same key whose timestamp is newer than the
last one seen on that stream (link id, system id, component id); the rest is rejected
and counted by reason: `unsigned`, `bad_signature`, `replayed` (a timestamp not newer
than the stream's last, or a new stream more than a minute behind the wall clock).

Timestamps are the wall clock (units of 10 µs since 2015-01-01 00:00:00 UTC, as the
spec asks), never sim time: a lockstep run faster or slower than real time keeps valid
timestamps; each signed frame sent takes max(last + 1, now).

pymavlink checks the replay rule before the signature (a forged frame with a future
timestamp would make every later genuine frame a "replay"); `SignedLink.check` verifies
the signature first and only then moves the stream's timestamp.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import struct
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from tandem.comms.errors import CommsError
from tandem.comms.files import KEY_LIMIT, read_text

__all__ = [
    "REJECT_REASONS",
    "SIGNING_KEY_ENV",
    "FrameSigner",
    "SignedLink",
    "Signing",
    "key_from_passphrase",
    "read_key_file",
    "signing_from",
    "wall_timestamp",
]

SIGNING_KEY_ENV = "TANDEM_SIGNING_KEY_FILE"
EPOCH_2015_S = 1_420_070_400  # 2015-01-01 00:00:00 UTC, the signing timestamps' origin
NEW_STREAM_SLACK = 60 * 100_000  # a new stream may be up to a minute behind (10 µs units)
REJECT_REASONS = ("unsigned", "bad_signature", "replayed")
_TS = struct.Struct("<IH")  # the signature block's 48-bit timestamp, as pymavlink reads it


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte secret key of a passphrase: SHA-256 of its UTF-8 bytes, stripped."""
    text = passphrase.strip()
    if not text:
        raise CommsError("signing passphrase is empty")
    return hashlib.sha256(text.encode("utf-8")).digest()


def read_key_file(path: str | Path) -> bytes:
    """The secret key of the passphrase held in a file (CommsError, one line, if unusable)."""
    p = Path(path)
    text = read_text(p, "signing key file", KEY_LIMIT)  # a regular file of at most 64 KiB
    if not text.strip():
        raise CommsError(f"signing key file {p}: holds no passphrase")
    return key_from_passphrase(text)


def wall_timestamp() -> int:
    """Now, in signing units: 10 µs since 2015-01-01 00:00:00 UTC."""
    return int((time.time() - EPOCH_2015_S) * 100_000)


@dataclass(frozen=True)
class Signing:
    """A link's signing: the secret key and this end's link id (0–255, one per link)."""

    key: bytes
    link_id: int

    def __post_init__(self) -> None:
        if len(self.key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"signing link id must be in 0..255, got {self.link_id}")


def signing_from(key_file: str | Path | None, link_id: int) -> Signing | None:
    """The signing of a link from --signing-key FILE, else $TANDEM_SIGNING_KEY_FILE (None:
    neither given, no signing)."""
    path = key_file or os.environ.get(SIGNING_KEY_ENV) or None
    return None if path is None else Signing(read_key_file(path), link_id)


def _verdict(key: bytes, frame: bytes, sysid: int, compid: int,
             streams: dict[tuple[int, int, int], int]) -> str | None:  # fmt: skip
    """None if a whole signed frame (its 13-byte signature block last) is genuine and newer
    than its stream's last timestamp (the stream then moves on), else "bad_signature" or
    "replayed". The signature is checked first (see the module doc)."""
    link_id = frame[-13]
    lo, hi = _TS.unpack_from(frame, len(frame) - 12)
    timestamp = lo + (hi << 32)
    digest = hashlib.sha256(key + frame[:-6]).digest()[:6]
    if not hmac.compare_digest(digest, frame[-6:]):
        return "bad_signature"
    stream = (link_id, sysid, compid)
    last = streams.get(stream)
    if (last is not None and timestamp <= last) or (
        last is None and timestamp + NEW_STREAM_SLACK < wall_timestamp()
    ):
        return "replayed"
    streams[stream] = timestamp
    return None


class FrameSigner:
    """Signing for frames built and parsed by hand (`tandem.comms.mavframe.Framer`):
    `sign` appends the signature block to an unsigned-looking frame whose incompat flags
    say signed; `check` is `_verdict` with this link's streams. `rejected` counts the
    frames refused, by reason (REJECT_REASONS)."""

    def __init__(self, signing: Signing) -> None:
        self.key, self.link_id = signing.key, signing.link_id
        self.timestamp = wall_timestamp()
        self.streams: dict[tuple[int, int, int], int] = {}
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)

    def sign(self, frame: bytes) -> bytes:
        """frame (STX … CRC, incompat flag 0x01 set) + link id, timestamp, signature."""
        self.timestamp = max(self.timestamp + 1, wall_timestamp())
        ts = self.timestamp
        block = bytes((self.link_id,)) + _TS.pack(ts & 0xFFFFFFFF, ts >> 32)
        signed = frame + block
        return signed + hashlib.sha256(self.key + signed).digest()[:6]

    def check(self, frame: bytes, sysid: int, compid: int) -> bool:
        """Whether a whole frame is signed, genuine and new (a refusal counted)."""
        if not frame[2] & 0x01:
            self.rejected["unsigned"] += 1
            return False
        reason = _verdict(self.key, frame, sysid, compid, self.streams)
        if reason is not None:
            self.rejected[reason] += 1
            return False
        return True


class SignedLink:
    """Signing on a pair of pymavlink `MAVLink` objects (one sending, one parsing).

    `counters` gets `rx_<reason>` for every rejected frame; `rejected` is set during a
    parse when the frame at hand was rejected for its signature (the endpoint then does
    not count it as malformed).
    """

    def __init__(self, signing: Signing, tx, rx, counters: Counter) -> None:
        self.signing = signing
        self.counters = counters
        self.streams: dict[tuple[int, int, int], int] = {}
        self._reason: str | None = None
        s = tx.signing
        s.secret_key, s.link_id, s.sign_outgoing = signing.key, signing.link_id, True
        s.timestamp = wall_timestamp()
        self._tx = tx
        rx.signing.secret_key = signing.key
        rx.signing.allow_unsigned_callback = self._reject
        rx.check_signature = self.check  # the instance's, instead of pymavlink's
        for reason in REJECT_REASONS:
            counters["rx_" + reason] += 0

    def before_send(self) -> None:
        """Keep the outgoing timestamp at or after the wall clock."""
        s = self._tx.signing
        now = wall_timestamp()
        s.timestamp = max(s.timestamp, now)

    def check(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """pymavlink's hook: whether a signed frame is genuine and new (see module doc)."""
        reason = _verdict(self.signing.key, bytes(msgbuf), src_system, src_component,
                          self.streams)  # fmt: skip
        self._reason = reason
        return reason is None

    def _reject(self, mav, msg_id: int) -> bool:
        """pymavlink's unsigned callback, called for every frame refused: count why."""
        reason = self._reason or "unsigned"
        self._reason = None
        self.counters["rx_" + reason] += 1
        return False
