"""The 17-byte header every Zenoh payload starts with, and the enums the payloads share.

    offset size  field
    0      2     magic  b"MS"
    2      1     layout version (VERSION = 1)
    3      1     kind (Kind)
    4      1     sender sysid (u8; 0 = the service or an anonymous viewer)
    5      4     seq (u32, per sender and key, +1 per message)
    9      8     t_sim_s (f64, simulated time of the vehicles' shared epoch)

A receiver that cannot decode a payload raises DecodeError with a RejectReason (the bus
counts them per key) and never hands it on. Layouts: docs/zenoh.md.
"""

from __future__ import annotations

import math
import struct
from enum import IntEnum
from typing import NamedTuple

from gcs.control.info import InfoPattern

__all__ = [
    "MAGIC", "VERSION", "HEADER", "Kind", "RejectReason", "DecodeError", "INFO_CODES", "info_code", "info_of_code",
    "Role",
    "WireMode", "Failsafe", "Header", "check_header_fields", "decode_header",
]

MAGIC = b"MS"
VERSION = 1
MAX_HORIZON = 1000
HEADER = struct.Struct("<2sBBBId")  # 17 bytes


class Kind(IntEnum):
    """Message kind, byte 3 of the header."""

    STATE_LIMITED = 1  # P3: x_tr(k-1) and u_tr*(k-1)
    STATE_FULL = 2  # P2: x_tr(k-1) and the whole plan U_tr*(k-1)
    TELEMETRY = 3
    COMMAND = 4
    COMMAND_REPLY = 5
    SERVICE_STATUS = 6  # the service's phase, settings and formation (wire.status)


class RejectReason(IntEnum):
    BAD_MAGIC = 1
    BAD_VERSION = 2
    BAD_KIND = 3  # unknown kind, or a kind that does not belong on this key
    BAD_LENGTH = 4
    NON_FINITE = 5
    SYSID_MISMATCH = 6  # header sender differs from the sysid in the key
    BAD_FIELD = 7  # a field out of its range (enum value, flag, unit quaternion, ...)


class DecodeError(ValueError):
    """A payload that cannot be decoded; ``reason`` says which check failed."""

    def __init__(self, reason: RejectReason, message: str) -> None:
        super().__init__(f"{reason.name}: {message}")
        self.reason = reason


INFO_CODES: dict[InfoPattern, int] = {InfoPattern.FULL: 1, InfoPattern.LIMITED: 2}  # the u8 on the wire
_INFO_OF_CODE = {code: info for info, code in INFO_CODES.items()}


def info_code(info: InfoPattern) -> int:
    """The wire's number of an information pattern (the one mapping, with :func:`info_of_code`)."""
    return INFO_CODES[InfoPattern(info)]


def info_of_code(code: int) -> InfoPattern:
    """The information pattern of a wire number; ValueError if it names none."""
    try:
        return _INFO_OF_CODE[code]
    except KeyError:
        raise ValueError(f"unknown info pattern code {code!r}") from None


class Role(IntEnum):
    """Who holds a liveliness token (and, for LEADER/FOLLOWER, who sends telemetry).

    The integer is the wire value in telemetry; the lower-case name is the key chunk.
    """

    LEADER = 1
    FOLLOWER = 2
    SERVICE = 3
    VIEWER = 4

    @property
    def key_chunk(self) -> str:
        return self.name.lower()


class WireMode(IntEnum):
    """Flight mode as reported in telemetry (the wire's own, stable numbering)."""

    UNKNOWN = 0
    ON_GROUND = 1
    TAKEOFF = 2
    HOLD = 3
    OFFBOARD = 4
    LAND = 5


class Failsafe(IntEnum):
    NONE = 0
    SETPOINT_TIMEOUT = 1  # onboard hold (docs/mavlink.md)
    LINK_LOST = 2  # onboard land
    NEIGHBOUR_STALE = 3  # the service stopped trusting a neighbour's state
    OTHER = 255


class Header(NamedTuple):
    """The decoded header (a NamedTuple: it is built for every message received)."""

    kind: Kind
    sysid: int
    seq: int
    t_sim_s: float


def check_header_fields(sysid: int, seq: int, t_sim_s: float) -> None:
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 0 <= sysid <= 255:
        raise ValueError(f"sysid must be an integer in 0..255, got {sysid!r}")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= 0xFFFFFFFF:
        raise ValueError(f"seq must be an integer in 0..2**32-1, got {seq!r}")
    if not isinstance(t_sim_s, (int, float)) or not math.isfinite(t_sim_s):
        raise ValueError(f"t_sim_s must be a finite number, got {t_sim_s!r}")


_KINDS = {k.value: k for k in Kind}


def decode_header(buf: bytes) -> Header:
    """Check magic, version and kind; raise DecodeError otherwise."""
    if len(buf) < HEADER.size:
        raise DecodeError(RejectReason.BAD_LENGTH, f"{len(buf)} bytes is shorter than the header")
    magic, version, kind, sysid, seq, t = HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise DecodeError(RejectReason.BAD_MAGIC, f"magic {magic!r}, want {MAGIC!r}")
    if version != VERSION:
        raise DecodeError(RejectReason.BAD_VERSION, f"layout version {version}, this reads {VERSION}")
    k = _KINDS.get(kind)
    if k is None:
        raise DecodeError(RejectReason.BAD_KIND, f"unknown kind {kind}")
    if not math.isfinite(t):
        raise DecodeError(RejectReason.NON_FINITE, "t_sim_s is not finite")
    return Header(k, sysid, seq, t)
