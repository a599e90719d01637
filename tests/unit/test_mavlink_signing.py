"""MAVLink 2 signing: the vehicle's frames against pymavlink's verifier, the fixed replay logic,
what a signing vehicle accepts unsigned, and the per-datagram cap (no sockets)."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
import itertools

from vehicles import mavlink_io as mio
from vehicles import mavlink_out as mout
from vehicles.commands import Arm, Failsafe, FlightMode, LandedState
from vehicles.dynamics import DynamicsModel, initial_state, view
from vehicles.mavlink_io import mav
from vehicles.mavlink_signing import (
    READ_ONLY_COMMANDS,
    SIGNED_MESSAGES,
    AuthProblem,
    SigningKey,
    VerifyingParser,
    key_from_passphrase,
    needs_signature,
    sign_outgoing,
    signing_timestamp,
)
from vehicles.params import PAPER_QUAD

SYSID = 4
KEY = SigningKey(key_from_passphrase("a-swarm-passphrase"))
OTHER = SigningKey(key_from_passphrase("not-the-swarm-key"))


def sender(key: SigningKey | None, sysid: int = 255, compid: int = 190):
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        sign_outgoing(m, key)
    return m


def pack(tx, msg) -> bytes:
    buf = bytes(msg.pack(tx))
    tx.seq = (tx.seq + 1) % 256
    return buf


def pymavlink_verifier(key: SigningKey):
    """pymavlink's own parser, as a ground station with the key uses it (unsigned refused)."""
    rx = mav.MAVLink(None)
    rx.signing.secret_key = key.secret
    rx.signing.timestamp = signing_timestamp()
    return rx


def snapshot() -> mout.Snapshot:
    v = view(DynamicsModel.PAPER, initial_state(DynamicsModel.PAPER, (1.0, 2.0, 3.0), 0.3))
    return mout.Snapshot(5.0, 1.7e9, v, np.full(4, 550.0), True, FlightMode.HOLD, LandedState.IN_AIR, Failsafe.NONE,
                         np.zeros(3), 10, tuple(range(len(mout.COUNTERS))), 1.5)


def test_every_frame_the_vehicle_sends_passes_pymavlink_s_verifier_and_is_its_bytes():
    enc = mout.TelemetryEncoder(SYSID, signing=KEY)
    rx = pymavlink_verifier(KEY)
    ref = mav.MAVLink(None, srcSystem=SYSID, srcComponent=1)
    sign_outgoing(ref, KEY)
    snap = snapshot()
    frames = [enc.frame(cls, *([1234] + [0.25] * (11 if cls is mav.MAVLink_attitude_quaternion_message else 6)))
              for cls in mout.FAST]
    frames += [enc.encode(mid, snap) for mid in sorted(mout.STREAMABLE)]
    frames += [enc.statustext(4, "signed text"), enc.command_ack(400, 0, 255, 190)]
    seen = 0
    for datagram in frames:
        for m in rx.parse_buffer(datagram):
            assert m.get_signed(), m
            seen += 1
    assert seen >= len(frames) and rx.signing.badsig_count == 0
    # Byte for byte what pymavlink's own pack + sign_packet give, at the same sequence number and timestamp.
    one = enc.encode(mav.MAVLINK_MSG_ID_SYS_STATUS, snap)
    ts = int.from_bytes(one[-12:-6], "little")
    ref.seq, ref.signing.timestamp = one[4], ts
    assert bytes(enc._streamers[mav.MAVLINK_MSG_ID_SYS_STATUS](snap).pack(ref)) == one
    assert one[2] & 0x01 and len(one) == 10 + one[1] + 2 + 13


def test_signing_timestamps_rise_and_keep_up_with_the_clock():
    enc = mout.TelemetryEncoder(SYSID, signing=KEY)
    stamps = [int.from_bytes(enc.statustext(6, "x")[-12:-6], "little") for _ in range(50)]
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert abs(stamps[-1] - signing_timestamp()) < 100_000  # within a second of now (10 us units)


def test_verifier_refuses_unsigned_wrong_key_and_replay_and_is_not_locked_out_by_a_forgery():
    rx = VerifyingParser(KEY)
    tx = sender(KEY)
    genuine = pack(tx, mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    m = rx.parse_char(genuine)
    assert m.get_signed() and rx.problem(m) is None
    assert rx.problem(rx.parse_char(genuine)) is AuthProblem.REPLAYED
    assert rx.problem(rx.parse_char(pack(sender(None), mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))) \
        is AuthProblem.UNSIGNED
    assert rx.problem(rx.parse_char(pack(sender(OTHER), mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))) \
        is AuthProblem.BAD_SIGNATURE
    # A forged frame on the genuine stream with a far-future timestamp and a garbage signature:
    forged = bytearray(genuine)
    forged[-12:-6] = (1 << 47).to_bytes(6, "little")
    for parser, locked_out in ((rx, False), (_plain_pymavlink(KEY), True)):
        parser.parse_char(bytes(forged))
        later = parser.parse_char(pack(tx, mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
        # pymavlink records a stream's timestamp before checking the signature: one forgery locks
        # the real sender out. VerifyingParser checks the signature first.
        assert later.get_signed() is not locked_out


def _plain_pymavlink(key: SigningKey):
    rx = mav.MAVLink(None)
    rx.robust_parsing = True
    rx.signing.secret_key = key.secret
    rx.signing.allow_unsigned_callback = lambda *_: True
    rx.signing.timestamp = signing_timestamp()
    rx.parse_char(pack(sender(key), mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))  # the stream exists
    return rx


def test_a_new_stream_more_than_a_minute_old_is_a_replay():
    rx = VerifyingParser(KEY)
    tx = sender(KEY, compid=77)
    tx.signing.timestamp = signing_timestamp(time.time() - 120.0)  # captured two minutes ago
    assert rx.problem(rx.parse_char(pack(tx, mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))) \
        is AuthProblem.REPLAYED


STATE_CHANGING = [
    mav.MAVLink_command_long_message(SYSID, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0),
    mav.MAVLink_command_int_message(SYSID, 1, 0, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0, 0),
    mav.MAVLink_command_long_message(SYSID, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, -1, 0, 0, 0, 0, 0),
    mav.MAVLink_command_long_message(SYSID, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0),  # unsupported: still signed only
    mav.MAVLink_set_actuator_control_target_message(0, 0, SYSID, 1, [0.0] * 8),
    mav.MAVLink_set_attitude_target_message(0, SYSID, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.0),
    mav.MAVLink_set_mode_message(SYSID, 1, mio.px4_custom_mode(FlightMode.LAND)),
    mav.MAVLink_param_set_message(SYSID, 1, b"COM_OF_LOSS_T", 100.0, 9),
    mav.MAVLink_setup_signing_message(SYSID, 1, [0] * 32, 0),
]
READ_ONLY = [
    mav.MAVLink_command_long_message(SYSID, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
    mav.MAVLink_command_long_message(SYSID, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 32, 0, 0, 0, 0, 0, 0),
    mav.MAVLink_param_request_list_message(SYSID, 1),
    mav.MAVLink_param_request_read_message(SYSID, 1, b"COM_OF_LOSS_T", -1),
    mav.MAVLink_timesync_message(0, 42),
    mav.MAVLink_mission_request_list_message(SYSID, 1, 0),
]


@pytest.mark.parametrize("key", [None, OTHER], ids=["unsigned", "wrong-key"])
def test_a_signing_vehicle_rejects_every_state_changing_message_not_signed_with_its_key(key):
    d = mio.MavlinkDecoder(SYSID, PAPER_QUAD, signing=KEY)
    tx = sender(key)
    problem = AuthProblem.UNSIGNED if key is None else AuthProblem.BAD_SIGNATURE
    for msg in STATE_CHANGING:
        [item] = d.decode(pack(tx, msg)).items
        assert isinstance(item, mio.Unauthenticated) and item.problem is problem, msg
    for msg in READ_ONLY:  # read-only traffic stays open
        [item] = d.decode(pack(tx, msg)).items
        assert not isinstance(item, mio.Unauthenticated), msg
    [hb] = d.decode(pack(tx, mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))).items
    assert hb == mio.GcsHeartbeat(255, authenticated=False)  # does not feed the GCS-loss failsafe


def test_signed_messages_are_accepted_once_and_a_replay_is_not():
    d = mio.MavlinkDecoder(SYSID, PAPER_QUAD, signing=KEY)
    tx = sender(KEY)
    for msg in STATE_CHANGING:
        frame = pack(tx, msg)
        first = d.decode(frame)
        assert first.signed and not isinstance(first.items[0], mio.Unauthenticated), msg
        [again] = d.decode(frame).items
        assert isinstance(again, mio.Unauthenticated) and again.problem is AuthProblem.REPLAYED
    [hb] = d.decode(pack(tx, mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))).items
    assert hb.authenticated
    [arm] = d.decode(pack(tx, STATE_CHANGING[0])).items
    assert arm.request == Arm(False, force=True)


def test_open_vehicle_takes_everything_and_refuses_setup_signing():
    d = mio.MavlinkDecoder(SYSID, PAPER_QUAD)
    tx = sender(KEY)  # a signed client is fine: without a key the signature is not looked at
    kinds = [type(d.decode(pack(tx, msg)).items[0]) for msg in STATE_CHANGING]
    assert mio.Unauthenticated not in kinds and kinds[-1] is mio.SetupSigning


def test_policy_lists():
    assert all(needs_signature(m) for m in SIGNED_MESSAGES - {mav.MAVLINK_MSG_ID_COMMAND_LONG,
                                                               mav.MAVLINK_MSG_ID_COMMAND_INT})
    assert not any(needs_signature(mav.MAVLINK_MSG_ID_COMMAND_LONG, c) for c in READ_ONLY_COMMANDS)
    assert needs_signature(mav.MAVLINK_MSG_ID_COMMAND_INT, mav.MAV_CMD_DO_SET_MODE)
    assert not needs_signature(mav.MAVLINK_MSG_ID_HEARTBEAT)


def test_one_huge_datagram_is_decoded_up_to_the_cap_and_the_rest_counted():
    tx = sender(None)
    frame = pack(tx, mav.MAVLink_param_request_list_message(SYSID, 1))
    n = 65507 // len(frame)
    d = mio.MavlinkDecoder(SYSID, PAPER_QUAD)
    t0 = time.perf_counter()
    out = d.decode(frame * n, 32)
    took = time.perf_counter() - t0
    assert out.parsed == 32 and len(out.items) == 32 and out.dropped == n - 32
    print(f"64 KB datagram of {n} frames, 32 decoded: {took * 1e3:.1f} ms")
    assert mio.count_frames(frame * 3 + b"junk") == 4
    assert d.decode(frame * 3, 0).dropped == 3
    random = np.random.default_rng(1).integers(0, 256, 65507, dtype=np.uint8).tobytes()
    junk = d.decode(random, 32)
    assert junk.parsed <= 32 and len(junk.items) <= 33  # a run of bad bytes is one message


def test_sys_status_wraps_and_named_values_carry_31_bits():
    enc = mout.TelemetryEncoder(SYSID)
    rx = mav.MAVLink(None)
    snap = snapshot()
    big = mout.Snapshot(*[getattr(snap, f) for f in ("t_s", "unix_time_s", "view", "rotor_rad_s", "armed", "mode",
                                                     "landed", "failsafe", "home_enu_m", "load_permille")],
                        errors=(65536 + 5, 70000, 0, 0, 1, 2, 3, 2**31 + 7, 0, 4))
    ss = rx.decode(bytearray(enc.encode(mav.MAVLINK_MSG_ID_SYS_STATUS, big)))
    assert (ss.errors_comm, ss.errors_count1, ss.errors_count4) == (5, 70000 - 65536, 6)
    named = {m.name: m.value for m in rx.parse_buffer(enc.encode(mav.MAVLINK_MSG_ID_NAMED_VALUE_INT, big))}
    assert list(named) == list(mout.COUNTERS)
    assert named["RX_MALFORM"] == 65541 and named["RX_DROPPED"] == 7 and all(len(n) <= 10 for n in named)
    assert min(named.values()) >= 0  # wrapped into 31 bits: never a negative int32
