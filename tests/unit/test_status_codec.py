"""SERVICE_STATUS (kind 6): round trips, its layout, and every corruption rejected by reason."""

from __future__ import annotations

import math
import struct

import pytest

from gcs.control.info import InfoPattern
from gcs.links.wire import HEADER, DecodeError, Kind, RejectReason, decode, message_size
from gcs.links.wire.status import (
    STATUS_FIXED,
    ServicePhase,
    ServiceStatus,
    encode_service_status,
    make_status,
)
from gcs.service.commands import Phase

SLOTS = {3: (4.0, 0.0, 2.0), 2: (2.0, 0.0, 2.0), 4: (-2.0, 1.5, 2.0)}
EDGES = [(3, 2), (2, 1), (4, 1), (3, 1)]  # 3 reads 2 and the leader: a follower-follower edge
KINDS = frozenset({Kind.SERVICE_STATUS})


def status(**kw) -> ServiceStatus:
    base = dict(phase=ServicePhase.RUNNING, info=InfoPattern.LIMITED, speedup=2.5, scenario="spiral",
                leader=1, slots_enu_m=tuple(SLOTS.items()), edges=tuple(EDGES), seq=7, t_sim_s=12.3)
    base.update(kw)
    return ServiceStatus(**base)


def reason(buf: bytes) -> RejectReason:
    with pytest.raises(DecodeError) as ei:
        decode(buf, kinds=KINDS)
    return ei.value.reason


def patch(buf: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(buf)
    struct.pack_into("<" + fmt, b, offset, value)
    return bytes(b)


# offsets of the fixed part (docs/zenoh.md)
PHASE, INFO, SPEEDUP, LEADER, TEXT_LEN, N_F, TEXT = 17, 18, 19, 27, 28, 29, 30


def test_round_trip_and_layout():
    m = status()
    buf = encode_service_status(m)
    assert STATUS_FIXED.size == message_size(Kind.SERVICE_STATUS) == 30
    assert len(buf) == 30 + len("spiral") + 25 * 3 + 2 + 2 * 4
    back = decode(buf, kinds=KINDS, sysid=0)
    assert back == m
    assert back.followers == (2, 3, 4)
    assert back.edges == ((2, 1), (3, 1), (3, 2), (4, 1))
    assert back.neighbours(3) == (1, 2) and back.slot(4) == (-2.0, 1.5, 2.0)
    # byte layout as documented
    assert buf[PHASE] == 3 and buf[INFO] == 2 and buf[LEADER] == 1
    assert struct.unpack_from("<d", buf, SPEEDUP)[0] == 2.5
    assert buf[TEXT:TEXT + buf[TEXT_LEN]] == b"spiral" and buf[N_F] == 3
    assert struct.unpack_from("<B3d", buf, TEXT + 6) == (2, 2.0, 0.0, 2.0)
    assert decode(encode_service_status(m, seq=99)).seq == 99


def test_same_formation_same_bytes_and_utf8_scenario():
    a = make_status(ServicePhase.IDLE, InfoPattern.FULL, 1.0, "vol-é", 1, SLOTS, EDGES)
    b = make_status(ServicePhase.IDLE, InfoPattern.FULL, 1.0, "vol-é", 1, dict(reversed(SLOTS.items())),
                    list(reversed(EDGES)))
    assert encode_service_status(a) == encode_service_status(b)
    assert decode(encode_service_status(a)).scenario == "vol-é"
    empty = make_status(ServicePhase.IDLE, InfoPattern.FULL, 1.0, "", 1, {}, [])
    assert decode(encode_service_status(empty)) == empty  # a leader alone


def test_every_service_phase_maps_by_name():
    assert {p.name for p in Phase} == {p.name for p in ServicePhase}
    for p in ServicePhase:
        assert decode(encode_service_status(status(phase=p))).phase is p


@pytest.mark.parametrize("cut", [1, 2, 3, 25])
def test_bad_lengths(cut):
    buf = encode_service_status(status())
    assert reason(buf[:-cut]) is RejectReason.BAD_LENGTH
    assert reason(buf + b"\x00" * cut) is RejectReason.BAD_LENGTH
    assert reason(buf[:STATUS_FIXED.size - 1]) is RejectReason.BAD_LENGTH
    assert reason(patch(buf, N_F, "B", 200)) is RejectReason.BAD_LENGTH  # more followers than bytes
    at_edges = TEXT + 6 + 25 * 3
    assert reason(patch(buf, at_edges, "H", 5)) is RejectReason.BAD_LENGTH


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite(bad):
    buf = encode_service_status(status())
    assert reason(patch(buf, SPEEDUP, "d", bad)) is RejectReason.NON_FINITE
    assert reason(patch(buf, TEXT + 6 + 25 * 2 + 1 + 16, "d", bad)) is RejectReason.NON_FINITE
    assert reason(patch(buf, 9, "d", bad)) is RejectReason.NON_FINITE


def test_bad_fields():
    buf = encode_service_status(status())
    e0 = TEXT + 6 + 25 * 3 + 2
    for offset, fmt, value in [
            (PHASE, "B", 0), (PHASE, "B", 7), (INFO, "B", 0), (INFO, "B", 3),
            (SPEEDUP, "d", 0.0), (SPEEDUP, "d", -1.0), (LEADER, "B", 0),
            (LEADER, "B", 2),  # the leader is also listed as a follower
            (TEXT, "B", 0xFF),  # not UTF-8
            (TEXT + 6, "B", 3),  # follower 2 renamed 3: listed twice
            (e0, "B", 9),  # an edge from a sysid that is no follower
            (e0 + 1, "B", 9),  # an edge to an unknown neighbour
            (e0 + 1, "B", 2),  # self-loop (2, 2)
            (e0 + 2, "BB", None),  # duplicate edge
            (e0 + 6, "BB", None)]:  # (4, 1) becomes (2, 3): follower 4 has no neighbour
        if fmt == "BB":
            b = bytearray(buf)
            b[offset:offset + 2] = buf[e0:e0 + 2] if offset == e0 + 2 else bytes((2, 3))
            bad = bytes(b)
        else:
            bad = patch(buf, offset, fmt, value)
        assert reason(bad) is RejectReason.BAD_FIELD, (offset, value)
    long = bytearray(buf)
    long[TEXT_LEN] = 65
    assert reason(bytes(long)) is RejectReason.BAD_FIELD


def test_kind_must_belong_on_the_key():
    buf = encode_service_status(status())
    with pytest.raises(DecodeError) as ei:
        decode(buf, kinds=frozenset({Kind.TELEMETRY}))
    assert ei.value.reason is RejectReason.BAD_KIND
    with pytest.raises(DecodeError) as ei:
        decode(buf, sysid=1)
    assert ei.value.reason is RejectReason.SYSID_MISMATCH
    assert reason(patch(buf, 3, "B", 99)) is RejectReason.BAD_KIND
    assert reason(b"XY" + buf[2:]) is RejectReason.BAD_MAGIC
    assert reason(patch(buf, 2, "B", 2)) is RejectReason.BAD_VERSION
    assert HEADER.size == 17


@pytest.mark.parametrize("kw", [
    dict(phase=9), dict(info=0), dict(speedup=0.0), dict(speedup=math.inf), dict(speedup=True),
    dict(scenario="x" * 65), dict(scenario="é" * 33), dict(scenario=None), dict(leader=0),
    dict(leader=256), dict(slots_enu_m=((1, (0.0, 0.0, 0.0)),) + tuple(SLOTS.items())),
    dict(slots_enu_m=((2, (0.0, math.nan, 0.0)), (3, (1.0, 0.0, 0.0)), (4, (0.0, 1.0, 0.0)))),
    dict(slots_enu_m=((2, (0.0, 0.0)), (3, (1.0, 0.0, 0.0)), (4, (0.0, 1.0, 0.0)))),
    dict(edges=((2, 1), (3, 3), (4, 1))), dict(edges=((2, 1), (3, 9), (4, 1))),
    dict(edges=((2, 1), (2, 1), (3, 1), (4, 1))), dict(edges=((2, 1), (3, 1))),
    dict(edges=((2, 1), (3, 1), (4, 1), (5, 1))), dict(seq=-1), dict(t_sim_s=math.nan),
])
def test_bad_input_is_a_value_error(kw):
    with pytest.raises(ValueError):
        status(**kw)
