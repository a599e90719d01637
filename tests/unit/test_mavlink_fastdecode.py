"""gcs.links.mavlink.fastdecode against pymavlink: every message of the common dialect with
random fields decodes to the same values; odd frames (signed, v1, bad CRC, cut) are refused."""

from __future__ import annotations

import os
import random
import struct

import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav
from pymavlink.generator import mavcrc

from gcs.links.mavlink.fastdecode import decode_frame, lazy_frame, x25_crc

_INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
               "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
               "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255)}


def _value(rng: random.Random, kind: str, zero: bool):
    if kind == "char":
        return b"" if zero else bytes(rng.randrange(33, 127) for _ in range(1))
    if kind in ("float", "double"):
        return 0.0 if zero else struct.unpack("<f", struct.pack("<f", rng.uniform(-1e3, 1e3)))[0]
    lo, hi = _INT_RANGES[kind]
    return 0 if zero else rng.randint(lo, hi)


def _random_message(cls, rng: random.Random, zero_tail: bool):
    args: list[object] = []
    n = len(cls.fieldnames)
    for k, (name, kind) in enumerate(zip(cls.fieldnames, cls.fieldtypes)):
        alen = cls.array_lengths[cls.ordered_fieldnames.index(name)]  # (in wire order)
        zero = zero_tail and k >= n // 2  # trailing zeros: MAVLink 2 truncates the payload
        if kind == "char" and alen:
            args.append(b"" if zero else bytes(rng.randrange(33, 127) for _ in range(rng.randint(1, alen))))
        elif alen:
            args.append([_value(rng, kind, zero) for _ in range(alen)])
        else:
            args.append(_value(rng, kind, zero))
    return cls(*args)


def _reference(packet: bytes):
    rx = mav.MAVLink(None)
    msgs = [m for m in rx.parse_buffer(packet) or [] if m.get_type() != "BAD_DATA"]
    assert len(msgs) == 1
    return msgs[0]


@pytest.mark.parametrize("zero_tail", [False, True])
def test_every_common_message_decodes_as_pymavlink_does(zero_tail):
    rng = random.Random(11)
    tx = mav.MAVLink(None, srcSystem=42, srcComponent=7)
    for msgid, cls in sorted(mav.mavlink_map.items()):
        msg = _random_message(cls, rng, zero_tail)
        packet = bytes(msg.pack(tx))
        ref = _reference(packet)
        got = decode_frame(b"junk" + packet + b"more", 4, 4 + len(packet))
        assert got is not None, cls.msgname
        assert got.get_type() == ref.get_type() and got.to_dict() == ref.to_dict(), cls.msgname
        assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq(), got.get_msgId()) == \
            (42, 7, ref.get_seq(), msgid)
        assert bytes(got.get_msgbuf()) == packet


def test_crc_equals_pymavlinks():
    rng = random.Random(3)
    for n in (0, 1, 7, 100, 255):
        data = bytes(rng.randrange(256) for _ in range(n))
        ref = mavcrc.x25crc(data)
        assert x25_crc(data) == ref.crc
        ref.accumulate(bytes((200,)))
        assert x25_crc(data, 200) == ref.crc


def test_odd_frames_are_left_to_pymavlink():
    tx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    packet = bytes(tx.heartbeat_encode(2, 12, 0, 0, 4).pack(tx))
    assert decode_frame(packet) is not None
    bad_crc = packet[:-1] + bytes(((packet[-1] + 1) & 0xFF,))
    assert decode_frame(bad_crc) is None
    assert decode_frame(packet[:-1]) is None  # cut
    assert decode_frame(packet + b"\x00") is None  # not exactly one frame
    signer = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key, signer.signing.link_id, signer.signing.timestamp = bytes(32), 1, 1
    signer.signing.sign_outgoing = True
    assert decode_frame(bytes(signer.heartbeat_encode(2, 12, 0, 0, 4).pack(signer))) is None
    v1 = bytes.fromhex("fe09000101000000000002030c0403") + b"\x00\x00"
    assert decode_frame(v1) is None


def test_signed_frames_decode_as_the_verifying_parser_does_once_the_verifier_accepts_them():
    from vehicles.mavlink_signing import SigningKey, VerifyingParser, key_from_passphrase, sign_outgoing

    key = SigningKey(key_from_passphrase("fast-signed"))
    tx = mav.MAVLink(None, srcSystem=5, srcComponent=1)
    sign_outgoing(tx, key)
    rng = random.Random(5)
    fast, slow = VerifyingParser(key), VerifyingParser(key)

    def verify(frame: bytes) -> bool:
        return fast.check_signature(frame, frame[5], frame[6])

    for cls in (mav.MAVLink_local_position_ned_message, mav.MAVLink_heartbeat_message,
                mav.MAVLink_statustext_message, mav.MAVLink_command_ack_message):
        packet = bytes(_random_message(cls, rng, False).pack(tx))
        ref = slow.parse_datagram(packet)[0]
        assert ref.get_signed() and slow.problem(ref) is None
        got = decode_frame(packet, verify=verify)
        assert got is not None and got.get_signed() and fast.problem(got) is None
        assert got.to_dict() == ref.to_dict() and bytes(got.get_msgbuf()) == packet
        assert decode_frame(packet, verify=verify) is None  # the same frame again: a replay, refused
        assert decode_frame(packet) is None  # signed, but no verifier: left to pymavlink
    lazy = lazy_frame(packet := bytes(_random_message(mav.MAVLink_attitude_quaternion_message, rng, False).pack(tx)),
                      0, len(packet), verify)
    assert lazy is not None and lazy.get_signed() and lazy.q1 == _reference(packet).q1
    forged = bytearray(bytes(_random_message(mav.MAVLink_heartbeat_message, rng, False).pack(tx)))
    forged[-1] ^= 0xFF
    assert decode_frame(bytes(forged), verify=verify) is None
    open_tx = mav.MAVLink(None, srcSystem=5, srcComponent=1)
    assert decode_frame(bytes(open_tx.heartbeat_encode(2, 12, 0, 0, 4).pack(open_tx)), verify=verify) is None
