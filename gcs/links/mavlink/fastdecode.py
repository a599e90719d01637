"""Decode whole MAVLink 2 frames into pymavlink's message objects, several times faster.

pymavlink's parser checks each frame's CRC with a pure-Python loop over its bytes and walks
generic bookkeeping on every message; the service receives ~130 messages per vehicle per
second, so at a hundred vehicles that parser alone needs a core. This module decodes one
whole, unsigned MAVLink 2 frame (as :func:`gcs.links.mavlink.peek.split_frames` finds them)
into the same ``MAVLink_<name>_message`` object pymavlink would build, with:

- the X.25 CRC (CRC-16/MCRF4XX: polynomial 0x1021, reflected, initial 0xFFFF) from the
  standard library's C ``binascii.crc_hqx``, which computes the same polynomial unreflected:
  a reflected CRC is the unreflected one over bit-reversed bytes, bit-reversed at the end
  (``bytes.translate`` reverses the bytes in C);
- per message id, the payload layout planned once (pymavlink's own struct, field order and
  array lengths, MAVLink 2's truncated trailing zeros padded back).

A frame it does not take (MAVLink 1, an unknown id, a bad CRC or length; a signed frame
unless a ``verify`` is given, and then an unsigned one or one ``verify`` refuses) returns
None; the caller then hands the bytes to pymavlink, so odd input is handled exactly as
before. With signing configured the link passes its verifier's own signature check as
``verify`` (the very check pymavlink's parser calls), so a swarm that signs its MAVLink
decodes as fast as an open one.
"""

from __future__ import annotations

import binascii
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav

from gcs.links.mavlink.peek import MAVLINK2_STX, SIGNED_FLAG

__all__ = ["x25_crc", "checked_msgid", "decode_frame", "LazyMessage", "lazy_frame", "LAZY_MSG_IDS", "Verify"]

_REV = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))  # each byte's bits reversed
_V2_HEADER = 10
_SIGNATURE = 13

Verify = Callable[[bytes], bool]
"""A signed frame's check: its whole bytes (signature block included) -> authentic."""


def x25_crc(data: bytes, extra: int | None = None) -> int:
    """MAVLink's CRC of ``data`` (then ``extra``, a message's CRC_EXTRA byte, if given)."""
    c = binascii.crc_hqx(bytes(data).translate(_REV), 0xFFFF)
    if extra is not None:
        c = binascii.crc_hqx(bytes((_REV[extra],)), c)
    return (_REV[c & 0xFF] << 8) | _REV[c >> 8]


@dataclass(frozen=True, slots=True)
class _Plan:
    cls: Any
    extra_rev: bytes  # CRC_EXTRA, bit-reversed, as one byte
    unpacker: struct.Struct
    fields: tuple[tuple[int, int], ...]  # per field in declaration order: (index in the unpacked tuple, length)
    simple: bool  # no arrays: fields are single values


def _plan(cls: Any) -> _Plan:
    lengths = list(cls.lengths)
    fields = tuple((sum(lengths[:o]), lengths[o]) for o in cls.orders)
    return _Plan(cls, bytes((_REV[cls.crc_extra],)), cls.unpacker, fields, sum(lengths) == len(lengths))


_PLANS: dict[int, _Plan] = {mid: _plan(cls) for mid, cls in mav.mavlink_map.items()}


def checked_msgid(data: bytes, start: int = 0, end: int | None = None, verify: Verify | None = None) -> int | None:
    """The message id of the MAVLink 2 frame ``data[start:end]`` if its length and CRC check
    out (and its id is known); else None (see the module doc). Without ``verify`` only an
    unsigned frame is taken; with it only a signed one that ``verify`` accepts (after its CRC)."""
    end = len(data) if end is None else end
    signed = verify is not None
    if end - start < _V2_HEADER + 2 or data[start] != MAVLINK2_STX or data[start + 2] != (SIGNED_FLAG if signed
                                                                                            else 0):
        return None  # too short, MAVLink 1, or other incompat flags than asked for
    crc_at = start + _V2_HEADER + data[start + 1]
    if crc_at + 2 + (_SIGNATURE if signed else 0) != end:
        return None
    msgid = data[start + 7] | data[start + 8] << 8 | data[start + 9] << 16
    plan = _PLANS.get(msgid)
    if plan is None:
        return None
    c = binascii.crc_hqx(data[start + 1:crc_at].translate(_REV), 0xFFFF)
    c = binascii.crc_hqx(plan.extra_rev, c)
    if (_REV[c & 0xFF] << 8) | _REV[c >> 8] != data[crc_at] | data[crc_at + 1] << 8:
        return None
    if verify is not None and not verify(data[start:end]):
        return None
    return msgid


def _payload(data: bytes, start: int, end: int, size: int) -> bytes:
    """The payload of the frame ``data[start:end]`` (a signature block after its CRC is
    skipped), MAVLink 2's truncated trailing zeros restored to ``size`` bytes."""
    payload = data[start + _V2_HEADER:start + _V2_HEADER + data[start + 1]]
    n = len(payload)
    return payload + bytes(size - n) if n < size else payload[:size]


def decode_frame(data: bytes, start: int = 0, end: int | None = None, verify: Verify | None = None) -> Any | None:
    """The message of the MAVLink 2 frame ``data[start:end]`` (a whole frame, as ``split_frames``
    gives it), or None if this decoder does not take it (see the module doc and ``checked_msgid``)."""
    end = len(data) if end is None else end
    msgid = checked_msgid(data, start, end, verify)
    if msgid is None:
        return None
    return _build(_PLANS[msgid], msgid, data, start, end)


def _build(plan: _Plan, msgid: int, data: bytes, start: int, end: int) -> Any:
    t = plan.unpacker.unpack(_payload(data, start, end, plan.unpacker.size))
    if plan.simple:
        values: list[Any] = [t[i] for i, _ in plan.fields]
    else:
        values = []
        for i, n in plan.fields:
            v = t[i]
            values.append(v if n == 1 or isinstance(v, bytes) else list(t[i:i + n]))
    for k, v in enumerate(values):
        if isinstance(v, bytes):
            values[k] = v.rstrip(b"\x00")
    m = plan.cls(*values)
    incompat = data[start + 2]
    m._header = mav.MAVLink_header(msgid, incompat, data[start + 3], data[start + 1], data[start + 4],
                                   data[start + 5], data[start + 6])
    m._msgbuf = bytearray(data[start:end])
    crc_at = start + _V2_HEADER + data[start + 1]
    m._payload = m._msgbuf[6:crc_at - start]
    m._crc = data[crc_at] | data[crc_at + 1] << 8
    m._signed = bool(incompat & SIGNED_FLAG)
    if m._signed:
        m._link_id = data[crc_at + 2]
    return m


# The fields a lazy message knows before it is decoded (they lead the payload in wire order).
_LPN, _AQ = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_LAZY_PREFIX = {_LPN: struct.Struct("<I"), _AQ: struct.Struct("<I4f")}
_LAZY_NAME = {mid: mav.mavlink_map[mid].msgname for mid in _LAZY_PREFIX}
LAZY_MSG_IDS = frozenset(_LAZY_PREFIX)


class LazyMessage:
    """A checked frame of LOCAL_POSITION_NED or ATTITUDE_QUATERNION that decodes itself on
    first use: its stamp (and a quaternion's components) are read at once, everything else
    when asked for. The service keeps 50 Hz of both per vehicle but reads a few a second."""

    __slots__ = ("_data", "_msg", "_msgid", "_name", "_signed", "_src", "q1", "q2", "q3", "q4", "time_boot_ms")

    def __init__(self, data: bytes, msgid: int) -> None:
        self._data, self._msgid, self._msg = data, msgid, None
        self._signed = bool(data[2] & SIGNED_FLAG)
        self._name = _LAZY_NAME[msgid]
        self._src = data[5]
        unpacker = _LAZY_PREFIX[msgid]
        if data[1] >= unpacker.size:
            values = unpacker.unpack_from(data, _V2_HEADER)
        else:
            values = unpacker.unpack(_payload(data, 0, len(data), unpacker.size))
        if msgid == _AQ:
            self.time_boot_ms, self.q1, self.q2, self.q3, self.q4 = values
        else:
            self.time_boot_ms = values[0]

    def get_type(self) -> str:
        return self._name

    def get_srcSystem(self) -> int:
        return self._src

    def get_signed(self) -> bool:
        return self._signed

    def decoded(self) -> Any:
        if self._msg is None:
            self._msg = _build(_PLANS[self._msgid], self._msgid, self._data, 0, len(self._data))
        return self._msg

    def __getattr__(self, name: str) -> Any:  # only for what is not read yet
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.decoded(), name)


def lazy_frame(data: bytes, start: int, end: int, verify: Verify | None = None) -> LazyMessage | None:
    """A :class:`LazyMessage` of the frame if it is one of ``LAZY_MSG_IDS`` and checks out
    (``verify``: as for :func:`checked_msgid`)."""
    msgid = checked_msgid(data, start, end, verify)
    if msgid is None or msgid not in _LAZY_PREFIX:
        return None
    return LazyMessage(data if start == 0 and end == len(data) else data[start:end], msgid)
