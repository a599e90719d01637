"""MAVLink 2 message signing, with pymavlink's algorithm (docs/mavlink.md, "Signing").

A signed frame carries, after its CRC, a 13-byte block: link id (1 byte), timestamp (6 bytes,
little-endian, 10 us units since 2015-01-01 00:00 UTC) and the first 6 bytes of
SHA-256(secret key + header + payload + CRC + link id + timestamp). The header's
``incompat_flags`` has bit 0 set (and the CRC covers it). A receiver accepts a frame when the
signature matches and its timestamp is newer than the last one of its stream (link id,
system id, component id); a stream it has not seen must be at most one minute behind its
own clock.

- :class:`SigningKey`: the 32-byte secret and the link id a sender signs with;
  :func:`key_from_passphrase` derives it as MAVProxy (``signing key PASSPHRASE``) does.
- :class:`Signer`: signs raw frames (the vehicle's fast framing, :mod:`vehicles.mavlink_out`);
  byte for byte what pymavlink's ``sign_packet`` appends, its timestamp never behind the clock.
- :data:`SIGNED_MESSAGES` / :func:`needs_signature`: what a vehicle with a key accepts only
  signed (everything it acts on that changes it); the rest of what it answers only reads.
- :class:`VerifyingParser`: pymavlink's parser, and a ``check_signature`` with pymavlink's
  rules (timestamps, replay, the one-minute window) and three changes: the signature is
  checked *before* the stream's timestamp is recorded (pymavlink records it first, so one
  forged frame with a far-future timestamp would lock the real sender out of its own
  stream); a reordering window (``REORDER_WINDOW_TS``) takes a late frame not seen before;
  and the reason of a refusal is kept (:class:`AuthProblem`). Unsigned frames still decode (the caller decides
  per message what needs a signature); ``MAVLink_message.get_signed()`` says whether a frame
  was authenticated.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import logging
import os
import struct
import time
from dataclasses import dataclass, field
from typing import Any

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported (docs/mavlink.md)

from pymavlink.dialects.v20 import common as mav

# pymavlink logs every signature it checks ("new stream", "old timestamp") at INFO: one line per
# hostile frame would let anyone fill the vehicle's log. Refusals are counted and reported instead.
logging.getLogger(mav.__name__).setLevel(logging.WARNING)

__all__ = ["READ_ONLY_COMMANDS", "SIGNED_MESSAGES", "needs_signature", "KEY_LEN", "SIGNATURE_LEN", "SIGNED_FLAG",
           "SIGNING_EPOCH_UNIX_S", "AuthProblem", "SigningKey", "Signer", "VerifyingParser", "key_from_passphrase",
           "sign_outgoing", "signing_timestamp", "REORDER_WINDOW_TS"]

KEY_LEN = 32
SIGNATURE_LEN = 13  # link id + 6-byte timestamp + 6-byte signature
SIGNED_FLAG = mav.MAVLINK_IFLAG_SIGNED
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC, MAVLink's signing epoch
_TS_PER_S = 100_000  # timestamps count 10 us units
_LINK_TS = struct.Struct("<BQ")
# Replay protection with a reordering window (as IPsec's and DTLS's): a frame is accepted when its
# timestamp is newer than its stream's newest, or at most REORDER_WINDOW_TS older and not seen
# before. A link that delays and reorders datagrams (jitter) then loses none of them, while a
# frame seen once, or older than the window, is still refused as replayed.
REORDER_WINDOW_TS = 50_000  # 0.5 s in 10 us units
_NEW_STREAM_TS = 6_000_000  # a stream not seen yet: at most 60 s behind our clock
_SEEN_PRUNE_AT = 256


def signing_timestamp(unix_s: float | None = None) -> int:
    """MAVLink's signing timestamp of a UNIX time (now by default): 10 us units since 2015."""
    t = time.time() if unix_s is None else unix_s
    return int(max(0.0, t - SIGNING_EPOCH_UNIX_S) * _TS_PER_S)


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte secret of a passphrase: SHA-256 of its ASCII bytes, as MAVProxy's
    ``signing key`` / ``signing setup`` derive it. ValueError for an empty or non-ASCII one."""
    if not isinstance(passphrase, str) or not passphrase or not passphrase.isascii():
        raise ValueError("a signing passphrase must be a non-empty ASCII string")
    return hashlib.sha256(passphrase.encode("ascii")).digest()


@dataclass(frozen=True)
class SigningKey:
    """A MAVLink 2 signing secret (never shown in a repr) and the link id a sender signs with."""

    secret: bytes = field(repr=False)
    link_id: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.secret, bytes) or len(self.secret) != KEY_LEN:
            raise ValueError(f"a signing key is {KEY_LEN} bytes")
        if isinstance(self.link_id, bool) or not isinstance(self.link_id, int) or not 0 <= self.link_id <= 255:
            raise ValueError(f"a signing link id is an integer in 0..255, got {self.link_id!r}")

    def with_link_id(self, link_id: int) -> SigningKey:
        return SigningKey(self.secret, link_id)


def sign_outgoing(mav_obj: Any, key: SigningKey) -> None:
    """Make a pymavlink ``MAVLink`` object sign every frame it packs (its own ``sign_packet``),
    from a timestamp of now (keep it there: ``signing.timestamp = max(it, signing_timestamp())``)."""
    mav_obj.signing.secret_key = key.secret
    mav_obj.signing.link_id = key.link_id
    mav_obj.signing.sign_outgoing = True
    mav_obj.signing.timestamp = signing_timestamp()


class Signer:
    """Appends MAVLink 2 signatures to frames whose header already has the signed flag."""

    def __init__(self, key: SigningKey) -> None:
        self._secret = key.secret
        self._link_id = key.link_id
        self.timestamp = signing_timestamp()

    def sign(self, frame: bytes) -> bytes:
        """``frame`` (header with ``incompat_flags`` bit 0 set, payload, CRC) + its signature block.
        Each frame gets a new timestamp: one more than the last, and never behind the clock
        (a receiver meeting this stream later accepts it only within a minute of its clock)."""
        ts = max(self.timestamp + 1, signing_timestamp())
        self.timestamp = ts
        tail = _LINK_TS.pack(self._link_id, ts)[:7]
        return frame + tail + hashlib.sha256(self._secret + frame + tail).digest()[:6]


class AuthProblem(enum.Enum):
    """Why a frame is not authenticated (each is counted on its own)."""

    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad signature"  # wrong key, or altered in transit
    REPLAYED = "replayed"  # the signature is right but its timestamp is not newer than the stream's


# Commands that only read: open to every peer. Every other command needs a signature.
READ_ONLY_COMMANDS = frozenset({
    mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    mav.MAV_CMD_GET_HOME_POSITION,
})
# Messages this vehicle acts on that change it: signed only (COMMAND_* except READ_ONLY_COMMANDS).
SIGNED_MESSAGES = frozenset({
    mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT, mav.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
    mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, mav.MAVLINK_MSG_ID_SET_MODE, mav.MAVLINK_MSG_ID_PARAM_SET,
    mav.MAVLINK_MSG_ID_SETUP_SIGNING,
})


def needs_signature(msg_id: int, command: int | None = None) -> bool:
    """Whether a signing vehicle requires message ``msg_id`` (a COMMAND_* with ``command``) signed."""
    if msg_id in (mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT):
        return command not in READ_ONLY_COMMANDS
    return msg_id in SIGNED_MESSAGES


def _accept_all(_mav: Any, _msg_id: int) -> bool:
    return True


class VerifyingParser(mav.MAVLink):
    """pymavlink's MAVLink parser (robust parsing on); with ``key`` it checks signatures."""

    def __init__(self, key: SigningKey | None = None, src_system: int = 0, src_component: int = 0) -> None:
        super().__init__(None, srcSystem=src_system, srcComponent=src_component)
        self.robust_parsing = True
        self.last_problem: AuthProblem | None = None
        self._seen: dict[tuple[int, int, int], set[int]] = {}  # per stream: timestamps taken within the window
        if key is not None:
            self.signing.secret_key = key.secret
            self.signing.link_id = key.link_id
            self.signing.allow_unsigned_callback = _accept_all  # decode all; get_signed() tells
            self.signing.timestamp = signing_timestamp()

    @property
    def keyed(self) -> bool:
        return self.signing.secret_key is not None

    def reset(self) -> None:
        """Forget any partial frame: each UDP datagram is parsed on its own, so a truncated one
        cannot swallow the start of the next."""
        self.buf, self.buf_index, self.expected_length = bytearray(), 0, mav.HEADER_LEN_V1 + 2
        self.have_prefix_error = False

    def parse_datagram(self, data: bytes) -> list[Any]:
        """Every message of one datagram, parsed on its own (see :meth:`reset`)."""
        self.reset()
        return self.parse_buffer(data) or []

    def check_signature(self, msgbuf: bytes | bytearray, srcSystem: int, srcComponent: int) -> bool:
        secret = self.signing.secret_key
        assert secret is not None
        if not hmac.compare_digest(hashlib.sha256(secret + bytes(msgbuf[:-6])).digest()[:6], bytes(msgbuf[-6:])):
            self.last_problem = AuthProblem.BAD_SIGNATURE
            return False
        # A stream not seen yet must be within a minute of now (as pymavlink checks it).
        self.signing.timestamp = max(self.signing.timestamp, signing_timestamp())
        link_id = msgbuf[-13]
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        ts = tlow + (thigh << 32)
        stream = (link_id, srcSystem, srcComponent)
        newest = self.signing.stream_timestamps.get(stream)
        seen = self._seen.setdefault(stream, set())
        if (newest is None and ts + _NEW_STREAM_TS < self.signing.timestamp) or \
                (newest is not None and (ts <= newest - REORDER_WINDOW_TS or ts in seen)):
            self.last_problem = AuthProblem.REPLAYED
            return False
        seen.add(ts)
        if newest is None or ts > newest:
            self.signing.stream_timestamps[stream] = newest = ts
            if len(seen) > _SEEN_PRUNE_AT:  # only the window's timestamps are needed
                self._seen[stream] = {t for t in seen if t > newest - REORDER_WINDOW_TS}
        self.signing.timestamp = max(self.signing.timestamp, ts)
        return True

    def problem(self, msg: Any) -> AuthProblem | None:
        """Why the message just decoded is not authenticated; None if it is, or without a key."""
        if not self.keyed or msg.get_signed():
            return None
        if msg.get_header().incompat_flags & SIGNED_FLAG:
            return self.last_problem or AuthProblem.BAD_SIGNATURE
        return AuthProblem.UNSIGNED
