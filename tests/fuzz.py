"""Hostile MAVLink datagrams for the fuzz tests and bench/fuzz_vehicle.py (a seeded generator).

Kinds, mixed: random bytes; truncated valid frames; frames with a valid CRC but a random message
id and random payload (decoded as real messages with random fields when the id is known);
valid setpoints with mutated payload bytes (CRC recomputed half of the time, so they decode);
bad header flags and lengths; fake signature blocks; oversized datagrams (up to 64 KB) of all
of these back to back.
"""

from __future__ import annotations

import itertools
import os
import struct
from collections.abc import Iterator

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav
from pymavlink.generator import mavcrc

__all__ = ["hostile_datagrams", "hostile_stream", "hostile_frame"]

_KNOWN = sorted(mav.mavlink_map)
_MAX_DATAGRAM = 65507


def _crc(body: bytes, crc_extra: int) -> bytes:
    c = mavcrc.x25crc(body)
    c.accumulate(bytes((crc_extra,)))
    return struct.pack("<H", c.crc)


def _frame(msg_id: int, payload: bytes, sysid: int, compid: int, seq: int, flags: int = 0,
           crc_ok: bool = True, rng: np.random.Generator | None = None) -> bytes:
    head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), flags, 0, seq, sysid, compid, msg_id & 0xFFFF, msg_id >> 16)
    cls = mav.mavlink_map.get(msg_id)
    crc = _crc(head[1:] + payload, cls.crc_extra) if (crc_ok and cls is not None) else \
        bytes(rng.integers(0, 256, 2, dtype=np.uint8)) if rng is not None else b"\0\0"
    sig = bytes(rng.integers(0, 256, 13, dtype=np.uint8)) if (flags & 1 and rng is not None) else b""
    return head + payload + crc + sig


def _valid(rng: np.random.Generator, target: int, source: int | None = None) -> bytes:
    tx = mav.MAVLink(None, srcSystem=source or int(rng.integers(1, 256)), srcComponent=int(rng.integers(0, 256)))
    k = int(rng.integers(0, 4))
    if k == 0:
        msg = mav.MAVLink_set_attitude_target_message(int(rng.integers(0, 2**32)), target, 1, 7,
                                                      [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
    elif k == 1:
        msg = mav.MAVLink_set_actuator_control_target_message(0, 0, target, 1, [0.9] * 4 + [0.0] * 4)
    elif k == 2:
        msg = mav.MAVLink_param_request_read_message(target, 1, b"COM_OF_LOSS_T", -1)
    else:
        msg = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, 8, 0, 0, 4, 3)
    return bytes(msg.pack(tx))


def hostile_frame(rng: np.random.Generator, target: int, source: int | None = None) -> bytes:
    """One hostile frame-sized piece of bytes aimed at system ``target``; with ``source``, half
    of the frames claim to come from that system (to fuzz a ground station's parser)."""
    kind = int(rng.integers(0, 6))
    seq, sysid, compid = (int(v) for v in rng.integers(0, 256, 3))
    if source is not None and rng.random() < 0.5:
        sysid = source
    if kind == 0:  # random bytes
        return bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8))
    if kind == 1:  # a valid frame cut short
        v = _valid(rng, target, source)
        return v[:int(rng.integers(1, len(v)))]
    if kind == 2:  # valid CRC, random id and payload (known ids decode to random field values)
        msg_id = int(rng.choice(_KNOWN)) if rng.random() < 0.8 else int(rng.integers(0, 1 << 24))
        payload = bytes(rng.integers(0, 256, int(rng.integers(1, 256)), dtype=np.uint8))
        if payload and rng.random() < 0.5:  # aim the target fields at us, where the message has them
            payload = bytes((target,)) + payload[1:]
        return _frame(msg_id, payload, sysid, compid, seq, flags=int(rng.random() < 0.2), rng=rng)
    if kind == 3:  # a valid setpoint with mutated payload bytes
        f: bytearray = bytearray(_valid(rng, target, source))
        n = f[1]
        for _ in range(int(rng.integers(1, 5))):
            f[10 + int(rng.integers(0, max(1, n)))] = int(rng.integers(0, 256))
        if rng.random() < 0.5:
            cls = mav.mavlink_map[f[7] | f[8] << 8 | f[9] << 16]
            f[10 + n:12 + n] = _crc(bytes(f[1:10 + n]), cls.crc_extra)
        return bytes(f)
    if kind == 4:  # bad incompat flags / a length running past the end
        f = bytearray(_valid(rng, target, source))
        f[2 if rng.random() < 0.5 else 1] = int(rng.integers(0, 256))
        return bytes(f)
    return _frame(int(rng.choice(_KNOWN)), b"\x00", sysid, compid, seq, flags=1, rng=rng)  # fake signature


def hostile_stream(rng: np.random.Generator, target: int, source: int | None = None) -> Iterator[tuple[bytes, int]]:
    """Hostile datagrams without end, each with the number of frame-sized pieces it holds:
    mostly one piece, some several, 1 % oversized (up to 64 KB)."""
    while True:
        r = rng.random()
        if r < 0.01:  # oversized: pieces back to back up to a random size <= 64 KB
            size, parts = int(rng.integers(2000, _MAX_DATAGRAM)), []
            total = 0
            while total < size:
                p = hostile_frame(rng, target, source)
                parts.append(p)
                total += len(p)
            yield b"".join(parts)[:size], len(parts)
        elif r < 0.2:
            k = int(rng.integers(2, 8))
            yield b"".join(hostile_frame(rng, target, source) for _ in range(k)), k
        else:
            yield hostile_frame(rng, target, source), 1


def hostile_datagrams(rng: np.random.Generator, n: int, target: int, source: int | None = None) -> list[bytes]:
    """``n`` datagrams of :func:`hostile_stream`."""
    return [d for d, _ in itertools.islice(hostile_stream(rng, target, source), n)]
