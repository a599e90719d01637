"""Zenoh payload codec: round trips for every kind, every corruption rejected by reason."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from gcs.control.info import InfoPattern
from gcs.links.wire import (
    HEADER,
    DecodeError,
    Failsafe,
    Kind,
    RejectReason,
    StateFull,
    StateLimited,
    Telemetry,
    WireMode,
    decode,
    encode_state_full,
    encode_state_limited,
    encode_telemetry,
    message_size,
)
from gcs.links.wire.command import (
    COMMAND_FIXED,
    Command,
    CommandCode,
    CommandReply,
    ReplyStatus,
    encode_command,
    encode_command_reply,
)
from gcs.links.wire.status import ServicePhase, encode_service_status, make_status
from gcs.links.zenoh.keys import Role, SwarmKeys, parse_agent_key, parse_alive_key

RNG = np.random.default_rng(7)
X = RNG.normal(size=6)
PLAN = RNG.normal(size=(10, 3))


def telemetry(**kw) -> Telemetry:
    base = dict(sysid=3, seq=9, t_sim_s=12.6, role=Role.FOLLOWER, mode=WireMode.OFFBOARD,
                armed=True, failsafe=Failsafe.NONE, p_enu_m=(1.0, -2.0, 3.0),
                q_wxyz=(math.cos(0.2), 0.0, 0.0, math.sin(0.2)), v_enu_m_s=(0.1, 0.2, -0.3),
                rotor_rad_s=(550.0, 560.0, 557.0, 554.5), solve_time_s=0.0012, error_m=0.03,
                target_enu_m=(2.0, 0.0, 2.0))
    base.update(kw)
    return Telemetry(**base)


def patch(buf: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(buf)
    struct.pack_into("<" + fmt, b, offset, value)
    return bytes(b)


# ------------------------------------------------------------------ round trips

def test_state_limited_round_trip_and_size():
    buf = encode_state_limited(2, 41, 12.3, X, PLAN[0])
    assert len(buf) == message_size(Kind.STATE_LIMITED) == 89
    m = decode(buf, kinds=frozenset({Kind.STATE_LIMITED}), sysid=2)
    assert isinstance(m, StateLimited)
    assert (m.sysid, m.seq, m.t_sim_s) == (2, 41, 12.3)
    np.testing.assert_array_equal(m.x_tr, X)
    np.testing.assert_array_equal(m.u_tr_first_m_s2, PLAN[0])
    np.testing.assert_array_equal(m.p_enu_m, X[:3])
    np.testing.assert_array_equal(m.v_enu_m_s, X[3:])
    assert not m.x_tr.flags.writeable


@pytest.mark.parametrize("n", [1, 10, 25])
def test_state_full_round_trip_any_horizon(n):
    plan = RNG.normal(size=(n, 3))
    buf = encode_state_full(1, 0xFFFFFFFF, 0.0, X, plan)
    assert len(buf) == message_size(Kind.STATE_FULL, n) == 19 + 8 * (6 + 3 * n)
    m = decode(buf)
    assert isinstance(m, StateFull) and m.horizon == n and m.seq == 0xFFFFFFFF
    np.testing.assert_array_equal(m.plan_tr_m_s2, plan)
    np.testing.assert_array_equal(m.u_tr_first_m_s2, plan[0])
    np.testing.assert_array_equal(m.x_tr, X)


def test_p2_is_bigger_than_p3_by_the_plan():
    assert message_size(Kind.STATE_FULL, 10) - message_size(Kind.STATE_LIMITED) == 307 - 89


@pytest.mark.parametrize("optional", [True, False])
def test_telemetry_round_trip(optional):
    t = telemetry() if optional else telemetry(solve_time_s=None, error_m=None, target_enu_m=None)
    buf = encode_telemetry(t)
    assert len(buf) == message_size(Kind.TELEMETRY) == 174
    assert decode(buf, kinds=frozenset({Kind.TELEMETRY}), sysid=3) == t
    assert decode(encode_telemetry(t, seq=77)).seq == 77


ALL_COMMANDS = [Command.arm_all(), Command.takeoff(2.5), Command.start(), Command.hold(),
                Command.resume(), Command.land(), Command.disarm(), Command.set_scenario("spiral"),
                Command.set_info_pattern(InfoPattern.LIMITED), Command.set_offset(3, (-2.0, 0.0, 2.0)),
                Command.set_speedup(4.0)]


def test_every_command_code_is_covered():
    assert {c.code for c in ALL_COMMANDS} == set(CommandCode)


@pytest.mark.parametrize("cmd", ALL_COMMANDS, ids=lambda c: c.code.name)
def test_command_round_trip(cmd):
    import dataclasses
    cmd = dataclasses.replace(cmd, sysid=200, seq=5, t_sim_s=3.3)
    assert decode(encode_command(cmd), kinds=frozenset({Kind.COMMAND})) == cmd


@pytest.mark.parametrize("status", list(ReplyStatus))
def test_command_reply_round_trip(status):
    r = CommandReply(status, CommandCode.SET_OFFSET, 1234, "follower 3 offset set: ok ✓", seq=8)
    assert decode(encode_command_reply(r)) == r
    r0 = CommandReply(ReplyStatus.REFUSED, None, 0, "cannot decode")
    assert decode(encode_command_reply(r0)) == r0


# ------------------------------------------------------------------ corruptions

def good_payloads() -> dict[str, bytes]:
    return {"limited": encode_state_limited(2, 1, 1.0, X, PLAN[0]),
            "full": encode_state_full(2, 1, 1.0, X, PLAN),
            "telemetry": encode_telemetry(telemetry(sysid=2)),
            "command": encode_command(Command.set_offset(2, (1.0, 2.0, 3.0))),
            "reply": encode_command_reply(CommandReply(ReplyStatus.ACCEPTED, CommandCode.LAND, 1, "ok")),
            "status": encode_service_status(make_status(
                ServicePhase.RUNNING, InfoPattern.FULL, 2.0, "spiral", 1,
                {2: (2.0, 0.0, 2.0), 3: (4.0, 0.0, 2.0)}, [(2, 1), (3, 2)]))}


def reason(buf: bytes, **kw) -> RejectReason:
    with pytest.raises(DecodeError) as ei:
        decode(buf, **kw)
    assert isinstance(ei.value, ValueError)
    return ei.value.reason


@pytest.mark.parametrize("name", list(good_payloads()))
def test_header_corruptions_rejected(name):
    buf = good_payloads()[name]
    assert reason(b"XY" + buf[2:]) is RejectReason.BAD_MAGIC
    assert reason(patch(buf, 2, "B", 2)) is RejectReason.BAD_VERSION
    assert reason(patch(buf, 3, "B", 99)) is RejectReason.BAD_KIND
    assert reason(patch(buf, 9, "d", math.nan)) is RejectReason.NON_FINITE
    assert reason(buf[:HEADER.size - 1]) is RejectReason.BAD_LENGTH
    assert reason(b"") is RejectReason.BAD_LENGTH


@pytest.mark.parametrize("name", list(good_payloads()))
def test_wrong_length_rejected(name):
    buf = good_payloads()[name]
    assert reason(buf[:-1]) is RejectReason.BAD_LENGTH
    assert reason(buf + b"\x00") is RejectReason.BAD_LENGTH
    assert reason(buf[:HEADER.size]) is RejectReason.BAD_LENGTH


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_floats_rejected(bad):
    p = good_payloads()
    assert reason(patch(p["limited"], HEADER.size + 8 * 8, "d", bad)) is RejectReason.NON_FINITE
    assert reason(patch(p["full"], len(p["full"]) - 8, "d", bad)) is RejectReason.NON_FINITE
    assert reason(patch(p["full"], HEADER.size + 2, "d", bad)) is RejectReason.NON_FINITE
    assert reason(patch(p["telemetry"], HEADER.size + 5 + 8 * 18, "d", bad)) is RejectReason.NON_FINITE
    assert reason(patch(p["command"], HEADER.size + 3 + 8, "d", bad)) is RejectReason.NON_FINITE


def test_sysid_and_kind_must_match_the_key():
    p = good_payloads()
    assert reason(p["limited"], sysid=3) is RejectReason.SYSID_MISMATCH
    assert reason(p["telemetry"], sysid=9) is RejectReason.SYSID_MISMATCH
    state_kinds = frozenset({Kind.STATE_LIMITED, Kind.STATE_FULL})
    assert reason(p["telemetry"], kinds=state_kinds) is RejectReason.BAD_KIND
    assert reason(p["command"], kinds=frozenset({Kind.TELEMETRY})) is RejectReason.BAD_KIND
    assert decode(p["full"], kinds=state_kinds, sysid=2).sysid == 2


def test_state_full_horizon_field_checked():
    full = good_payloads()["full"]
    assert reason(patch(full, HEADER.size, "H", 0)) is RejectReason.BAD_FIELD
    assert reason(patch(full, HEADER.size, "H", 11)) is RejectReason.BAD_LENGTH
    assert reason(patch(full, HEADER.size, "H", 9)) is RejectReason.BAD_LENGTH


@pytest.mark.parametrize("offset,fmt,value", [
    (0, "B", 3),  # role SERVICE is not a telemetry role
    (0, "B", 0),
    (1, "B", 42),  # unknown mode
    (2, "B", 2),  # armed is 0 or 1
    (3, "B", 77),  # unknown failsafe
    (4, "B", 8),  # unknown valid flag
    (5 + 8 * 3, "d", 0.5),  # q_w: no longer a unit quaternion
    (5 + 8 * 10, "d", -1.0),  # negative rotor speed
    (5 + 8 * 14, "d", -0.1),  # negative solve time
])
def test_telemetry_field_corruptions_rejected(offset, fmt, value):
    buf = patch(good_payloads()["telemetry"], HEADER.size + offset, fmt, value)
    assert reason(buf) is RejectReason.BAD_FIELD


def test_command_field_corruptions_rejected():
    cmd = good_payloads()["command"]  # SET_OFFSET to follower 2
    b = HEADER.size
    assert reason(patch(cmd, b, "B", 0)) is RejectReason.BAD_FIELD  # unknown code
    assert reason(patch(cmd, b, "B", 200)) is RejectReason.BAD_FIELD
    assert reason(patch(cmd, b + 1, "B", 1)) is RejectReason.BAD_FIELD  # offset of the leader
    assert reason(patch(cmd, b + 2, "B", 1)) is RejectReason.BAD_FIELD  # info on SET_OFFSET
    land = encode_command(Command.land())
    assert reason(patch(land, b + 3, "d", 1.0)) is RejectReason.BAD_FIELD  # unused value set
    assert reason(land[:-1] + b"\x01" + b"x") is RejectReason.BAD_FIELD  # text on LAND
    scen = encode_command(Command.set_scenario("line"))
    assert reason(scen[:-4] + b"li\xffe") is RejectReason.BAD_FIELD  # not ASCII
    assert reason(scen[:-4] + b"L/NE") is RejectReason.BAD_FIELD  # not a scenario name
    take = encode_command(Command.takeoff(2.0))
    assert reason(patch(take, b + 3, "d", -2.0)) is RejectReason.BAD_FIELD
    assert len(land) == COMMAND_FIXED.size


def test_reply_field_corruptions_rejected():
    r = good_payloads()["reply"]
    b = HEADER.size
    assert reason(patch(r, b, "B", 9)) is RejectReason.BAD_FIELD  # status
    assert reason(patch(r, b + 1, "B", 99)) is RejectReason.BAD_FIELD  # code
    assert reason(r[:-2] + b"\xc3\x28") is RejectReason.BAD_FIELD  # invalid UTF-8


# ------------------------------------------------------------------ bad input to encoders

@pytest.mark.parametrize("call", [
    lambda: encode_state_limited(2, 0, 0.0, np.zeros(5), np.zeros(3)),
    lambda: encode_state_limited(2, 0, 0.0, np.zeros(6), [0.0, math.nan, 0.0]),
    lambda: encode_state_limited(256, 0, 0.0, np.zeros(6), np.zeros(3)),
    lambda: encode_state_limited(2, -1, 0.0, np.zeros(6), np.zeros(3)),
    lambda: encode_state_limited(2, 2 ** 32, 0.0, np.zeros(6), np.zeros(3)),
    lambda: encode_state_limited(2, 0, math.inf, np.zeros(6), np.zeros(3)),
    lambda: encode_state_full(2, 0, 0.0, np.zeros(6), np.zeros((10, 2))),
    lambda: encode_state_full(2, 0, 0.0, np.zeros(6), np.zeros((0, 3))),
    lambda: encode_state_full(2, 0, 0.0, np.zeros(6), np.full((4, 3), math.inf)),
    lambda: telemetry(q_wxyz=(1.0, 1.0, 0.0, 0.0)),
    lambda: telemetry(role=Role.VIEWER),
    lambda: telemetry(armed=1),
    lambda: telemetry(rotor_rad_s=(1.0, 2.0, 3.0)),
    lambda: telemetry(error_m=math.nan),
    lambda: Command(CommandCode.TAKEOFF),
    lambda: Command(CommandCode.LAND, altitude_m=2.0),
    lambda: Command.takeoff(0.0),
    lambda: Command.set_speedup(-1.0),
    lambda: Command.set_offset(1, (0.0, 0.0, 2.0)),
    lambda: Command(CommandCode.HOLD, target_sysid=4),
    lambda: Command.set_scenario("Line Two"),
    lambda: Command.set_offset(2, (0.0, math.nan, 2.0)),
    lambda: CommandReply(ReplyStatus.ACCEPTED, None, -1),
    lambda: CommandReply(ReplyStatus.ACCEPTED, None, 0, "x" * 2000),
])
def test_bad_input_is_a_value_error(call):
    with pytest.raises(ValueError):
        call()


def test_frozen_messages_copy_their_input():
    x = np.zeros(6)
    m = StateLimited(2, 0, 0.0, x, np.zeros(3))
    x[0] = 5.0
    assert m.x_tr[0] == 0.0 and not m.x_tr.flags.writeable
    with pytest.raises(AttributeError):
        m.seq = 3  # type: ignore[misc]


# ------------------------------------------------------------------ key expressions

def test_key_builders_and_parsers():
    k = SwarmKeys("alpha")
    assert k.state(2) == "mavswarm/alpha/agent/2/state"
    assert k.telemetry(17) == "mavswarm/alpha/agent/17/telemetry"
    assert k.cmd == "mavswarm/alpha/cmd"
    assert k.service_status == "mavswarm/alpha/service/status"
    assert k.alive(Role.FOLLOWER, 3) == "mavswarm/alpha/alive/follower/3"
    assert k.all_states == "mavswarm/alpha/agent/*/state"
    assert parse_agent_key(k, k.state(12)) == (12, "state")
    assert parse_alive_key(k, k.alive(Role.VIEWER, 0)) == (Role.VIEWER, 0)
    for bad in ("mavswarm/beta/agent/2/state", "mavswarm/alpha/agent/02/state",
                "mavswarm/alpha/agent/x/state", "mavswarm/alpha/agent/999/state"):
        assert parse_agent_key(k, bad) is None
    assert parse_alive_key(k, "mavswarm/alpha/alive/pilot/2") is None
    for name in ("", "a/b", "a*", "x" * 65, "$x"):
        with pytest.raises(ValueError):
            SwarmKeys(name)
    with pytest.raises(ValueError):
        k.state(256)

