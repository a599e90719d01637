"""Read MAVLink frame headers without decoding: which message ids a datagram holds.

pymavlink decodes in pure Python (~85 us per message on this machine). A vehicle streams
~180 messages/s, about half of which the service never looks at (ATTITUDE repeats
ATTITUDE_QUATERNION, SYSTEM_TIME is unused, GLOBAL_POSITION_INT only matters until home is
known), so the link reads each frame's system id and message id straight from the header
and hands pymavlink only the frames it needs. Header layouts (mavlink.io, "Packet
Serialization"):

- MAVLink 2 (STX 0xFD): stx, len, incompat_flags, compat_flags, seq, sysid, compid,
  msgid (3 bytes little-endian at 7..9), payload[len], crc (2), signature (13, only when
  incompat_flags & 0x01);
- MAVLink 1 (STX 0xFE): stx, len, seq, sysid, compid, msgid (byte 5), payload[len], crc (2).

Anything else (an unknown STX, an unknown incompat flag, a frame running past the end of the
datagram, trailing bytes) makes :func:`split_frames` return None, and the caller falls back
to a full decode of the whole datagram, so odd input is handled exactly as before.
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["MAVLINK1_STX", "MAVLINK2_STX", "SIGNED_FLAG", "Frame", "split_frames"]

MAVLINK2_STX = 0xFD
MAVLINK1_STX = 0xFE
SIGNED_FLAG = 0x01  # MAVLINK_IFLAG_SIGNED, the only incompat flag MAVLink 2 defines
_V2_HEADER, _V1_HEADER, _CRC, _SIGNATURE = 10, 6, 2, 13


class Frame(NamedTuple):
    """One whole frame inside a datagram: ``data[start:end]`` is its raw packet."""

    start: int
    end: int
    sysid: int
    msgid: int


def split_frames(data: bytes) -> list[Frame] | None:
    """The frames ``data`` consists of, back to back; None unless it is exactly whole frames."""
    frames: list[Frame] = []
    i, n = 0, len(data)
    while i < n:
        stx = data[i]
        if stx == MAVLINK2_STX:
            if i + _V2_HEADER > n:
                return None
            incompat = data[i + 2]
            if incompat & ~SIGNED_FLAG:
                return None
            end = i + _V2_HEADER + data[i + 1] + _CRC + (_SIGNATURE if incompat & SIGNED_FLAG else 0)
            msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            sysid = data[i + 5]
        elif stx == MAVLINK1_STX:
            if i + _V1_HEADER > n:
                return None
            end = i + _V1_HEADER + data[i + 1] + _CRC
            msgid, sysid = data[i + 5], data[i + 3]
        else:
            return None
        if end > n:
            return None
        frames.append(Frame(i, end, sysid, msgid))
        i = end
    return frames or None
