"""gcs.links.mavlink.peek on frames pymavlink itself encodes (v2, v2 signed, v1, several, cut)."""

from __future__ import annotations

import os

import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav

from gcs.links.mavlink.peek import split_frames


def _encoder(sysid: int = 7, signed: bool = False) -> mav.MAVLink:
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if signed:
        m.signing.secret_key = bytes(range(32))
        m.signing.link_id = 3
        m.signing.timestamp = 1
        m.signing.sign_outgoing = True
    return m


def _attitude(m: mav.MAVLink, **kw) -> bytes:
    return m.attitude_encode(1234, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0).pack(m, **kw)


def _decode(packet: bytes) -> list:
    rx = mav.MAVLink(None)
    rx.robust_parsing = True
    return [msg for msg in rx.parse_buffer(packet) or [] if msg.get_type() != "BAD_DATA"]


def test_v2_frame_id_sysid_and_length():
    m = _encoder(sysid=7)
    # ACTUATOR_OUTPUT_STATUS (375) needs the 3-byte id: its second byte is not zero.
    for pkt, msgid in ((_attitude(m), mav.MAVLINK_MSG_ID_ATTITUDE),
                       (m.actuator_output_status_encode(5, 4, [1.0] * 32).pack(m),
                        mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS),
                       (m.heartbeat_encode(2, 12, 0, 0, 4).pack(m), mav.MAVLINK_MSG_ID_HEARTBEAT)):
        assert pkt[0] == 0xFD
        frames = split_frames(pkt)
        assert frames is not None and len(frames) == 1
        f = frames[0]
        assert (f.start, f.end, f.sysid, f.msgid) == (0, len(pkt), 7, msgid)
        assert _decode(pkt)[0].get_msgId() == msgid


def test_signed_v2_frame_includes_the_13_signature_bytes():
    m = _encoder(sysid=9, signed=True)
    pkt = _attitude(m)
    assert pkt[2] & 0x01  # the incompat flag says signed
    unsigned = _attitude(_encoder(sysid=9))
    assert len(pkt) == len(unsigned) + 13
    frames = split_frames(pkt)
    assert frames is not None and [(f.end, f.sysid, f.msgid) for f in frames] == \
        [(len(pkt), 9, mav.MAVLINK_MSG_ID_ATTITUDE)]
    # Two signed frames back to back: the second starts right after the first's signature.
    two = split_frames(pkt + _attitude(m))
    assert two is not None and [f.start for f in two] == [0, len(pkt)]


def test_v1_frame_id_at_byte_5():
    m = _encoder(sysid=4)
    pkt = m.sys_status_encode(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0).pack(m, force_mavlink1=True)
    assert pkt[0] == 0xFE
    frames = split_frames(pkt)
    assert frames is not None and [(f.start, f.end, f.sysid, f.msgid) for f in frames] == \
        [(0, len(pkt), 4, mav.MAVLINK_MSG_ID_SYS_STATUS)]


def test_several_frames_in_one_datagram_split_into_decodable_packets():
    m = _encoder(sysid=2)
    parts = [_attitude(m), m.local_position_ned_encode(1000, 1, 2, -3, 0, 0, 0).pack(m),
             m.system_time_encode(5, 6).pack(m, force_mavlink1=True),
             m.command_ack_encode(400, 0).pack(m)]
    data = b"".join(parts)
    frames = split_frames(data)
    assert frames is not None
    assert [f.msgid for f in frames] == [mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                         mav.MAVLINK_MSG_ID_SYSTEM_TIME, mav.MAVLINK_MSG_ID_COMMAND_ACK]
    assert [data[f.start:f.end] for f in frames] == parts
    assert [len(_decode(data[f.start:f.end])) for f in frames] == [1, 1, 1, 1]


@pytest.mark.parametrize("cut", [1, 5, 9, 11, -1, -13])
def test_truncated_or_padded_datagrams_are_not_split(cut):
    m = _encoder()
    pkt = _attitude(m) + _attitude(_encoder(signed=True))
    assert split_frames(pkt[:cut]) is None  # the first frame cut, or the second (signature) short
    assert split_frames(_attitude(m)[:cut]) is None


@pytest.mark.parametrize("data", [b"", b"\x00", b"hello", b"\xfd\x00\x02" + bytes(9), b"\xfe\x00"])
def test_unexpected_bytes_fall_back(data):
    """Empty, garbage, an unknown incompat flag (0x02), a cut v1 header: None (decode fully)."""
    assert split_frames(data) is None


def test_trailing_garbage_falls_back():
    m = _encoder()
    assert split_frames(_attitude(m) + b"\x00") is None
