"""The vehicle's MAVLink adapter and parameter table, without sockets (fast, exact)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicles import frames
from vehicles import mavlink_io as mio
from vehicles import mavlink_out as mout
from vehicles.autopilot_config import AutopilotConfig
from vehicles.commands import Arm, AttitudeSetpoint, Failsafe, FlightMode, LandedState, RotorSetpoint, SetMode
from vehicles.mavlink_io import mav
from vehicles.param_table import MAX_NAME_LEN, RUNTIME_WRITABLE, ParamTable
from vehicles.params import PAPER_QUAD

SYSID = 5


def packed(msg, sysid: int = 255) -> bytes:
    return bytes(msg.pack(mav.MAVLink(None, srcSystem=sysid, srcComponent=190)))


def decode(msg) -> list:
    return mio.MavlinkDecoder(SYSID, PAPER_QUAD).decode(packed(msg)).items


@pytest.mark.parametrize("mode, main, sub", [(FlightMode.HOLD, 4, 3), (FlightMode.TAKEOFF, 4, 2),
                                             (FlightMode.LAND, 4, 6), (FlightMode.OFFBOARD, 6, 0)])
def test_px4_custom_mode_round_trip(mode, main, sub):
    c = mio.px4_custom_mode(mode)
    assert c == (main << 16) | (sub << 24)
    assert mio.flight_mode_from_px4((c >> 16) & 0xFF, c >> 24) is mode
    [item] = decode(mav.MAVLink_command_long_message(SYSID, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, main, sub, 0, 0, 0, 0))
    assert item.request == SetMode(mode)


def test_attitude_setpoint_converted_to_enu_flu_and_newtons():
    q_enu = frames.euler_to_quat(0.1, 0.2, 0.3)
    q_ned = frames.quat_enu_flu_to_ned_frd(q_enu)
    [item] = decode(mav.MAVLink_set_attitude_target_message(0, SYSID, 1, 7, list(q_ned), 0, 0, 0, 0.5))
    assert isinstance(item.value, AttitudeSetpoint)
    assert item.value.q_wxyz_enu_flu == pytest.approx(q_enu, abs=1e-6)
    assert item.value.thrust_n == pytest.approx(0.5 * PAPER_QUAD.thrust_max_n, rel=1e-6)


def test_rotor_setpoint_scaled_and_bad_ones_named():
    [item] = decode(mav.MAVLink_set_actuator_control_target_message(0, 0, SYSID, 1, [0.5, 1, 0, 0.25, 0, 0, 0, 0]))
    assert isinstance(item.value, RotorSetpoint)
    assert list(item.value.omega_rad_s) == pytest.approx([300.0, 600.0, 0.0, 150.0])
    cases = [([math.nan, 0, 0, 0], mio.SetpointProblem.NON_FINITE), ([0, -0.1, 0, 0], mio.SetpointProblem.OUT_OF_RANGE)]
    for controls, problem in cases:
        [bad] = decode(mav.MAVLink_set_actuator_control_target_message(0, 0, SYSID, 1, controls + [0] * 4))
        assert isinstance(bad, mio.BadSetpoint) and bad.problem is problem
    [bad] = decode(mav.MAVLink_set_attitude_target_message(0, SYSID, 1, 128 | 7, [1, 0, 0, 0], 0, 0, 0, 0.5))
    assert bad.problem is mio.SetpointProblem.UNSUPPORTED  # attitude ignored: rate control is not offered
    [bad] = decode(mav.MAVLink_set_attitude_target_message(0, SYSID, 1, 7, [0.5, 0, 0, 0], 0, 0, 0, 0.5))
    assert bad.problem is mio.SetpointProblem.OUT_OF_RANGE  # not a unit quaternion


def test_addressing_and_commands():
    assert decode(mav.MAVLink_command_long_message(SYSID + 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)) == []
    assert decode(mav.MAVLink_command_long_message(SYSID, 100, 400, 0, 1, 0, 0, 0, 0, 0, 0)) == []
    [arm] = decode(mav.MAVLink_command_long_message(0, 0, 400, 0, 1, 21196, 0, 0, 0, 0, 0))
    assert arm.request == Arm(True, force=True)
    [nan_arm] = decode(mav.MAVLink_command_long_message(SYSID, 1, 400, 0, math.nan, 0, 0, 0, 0, 0, 0))
    assert isinstance(nan_arm.request, mio.Invalid)
    [tko] = decode(mav.MAVLink_command_long_message(SYSID, 1, 22, 0, *[math.nan] * 7))
    assert tko.request == mio.TakeoffRequest()
    [tko] = decode(mav.MAVLink_command_long_message(SYSID, 1, 22, 0, *[math.nan] * 6, 490.5))
    assert tko.request == mio.TakeoffRequest(z_enu_m=pytest.approx(2.5))
    [tko] = decode(mav.MAVLink_command_int_message(SYSID, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 22, 0, 0,
                                                   0, 0, 0, 0, 0, 0, 3.0))
    assert tko.request == mio.TakeoffRequest(above_home_m=3.0)
    [unk] = decode(mav.MAVLink_command_long_message(SYSID, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0))
    assert isinstance(unk.request, mio.Unsupported)
    assert decode(mav.MAVLink_mission_request_list_message(SYSID, 1, 0)) == [mio.MissionListRequest(255, 190, 0)]


def test_malformed_and_unknown():
    d = mio.MavlinkDecoder(SYSID, PAPER_QUAD)
    good = packed(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    assert d.decode(good).items == [mio.GcsHeartbeat(255)]
    assert isinstance(d.decode(b"\x01\x02 junk").items[0], mio.Malformed)
    corrupt = bytearray(good)
    corrupt[-1] ^= 0x55
    assert isinstance(d.decode(bytes(corrupt)).items[0], mio.Malformed)
    assert isinstance(d.decode(good[:-3]).items[-1], mio.Malformed)  # truncated
    assert d.decode(good).items == [mio.GcsHeartbeat(255)]  # a bad datagram leaves no state behind
    raw = bytes([0xFD, 1, 0, 0, 0, 255, 190, 0x10, 0x27, 0x00, 7, 0, 0])  # msg id 10000
    assert d.decode(raw).items == [mio.UnknownMessage(10000)]


def test_param_table_names_values_and_rules():
    t = ParamTable(PAPER_QUAD, AutopilotConfig())
    assert len(set(t.names)) == len(t) and all(len(n) <= MAX_NAME_LEN for n in t.names)
    assert set(t.names) >= RUNTIME_WRITABLE
    assert t.value("PHY_MASS_KG") == 1.4 and t.value("MIS_TAKEOFF_ALT") == 2.0
    t.set("MIS_TAKEOFF_ALT", 4.0, running=True)
    assert t.config.takeoff_altitude_m == 4.0
    for name, value, running in (("PHY_MASS_KG", 1.3, True), ("COM_OF_LOSS_T", -1.0, True),
                                 ("P4_HORIZON", 2.5, False), ("NO_SUCH", 1.0, False)):
        before = (t.quad, t.config)
        with pytest.raises(ValueError, match=name):
            t.set(name, value, running=running)
        assert (t.quad, t.config) == before
    t.apply_assignments(["phy_mass_kg=1.35", "P4_R_P=3"])
    assert t.quad.mass_kg == 1.35 and t.config.attitude_mpc.r_torque[1] == 3.0
    with pytest.raises(ValueError, match="NAME=VALUE"):
        t.apply_assignments(["PHY_MASS_KG"])


def test_telemetry_encoding_in_ned():
    from vehicles.commands import Failsafe, LandedState
    from vehicles.dynamics import DynamicsModel, initial_state, view

    x = initial_state(DynamicsModel.PAPER, (1.0, 2.0, 3.0), 0.0)
    snap = mout.Snapshot(1.5, 1e9, view(DynamicsModel.PAPER, x), np.zeros(4), True, FlightMode.OFFBOARD,
                        LandedState.IN_AIR, Failsafe.NONE, np.zeros(3), 42, (1, 2, 3, 4, 5, 6, 7, 8, 9, 10))
    enc = mout.TelemetryEncoder(SYSID)
    rx = mav.MAVLink(None)
    lpn = rx.decode(bytearray(enc.encode(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, snap)))
    assert (lpn.time_boot_ms, lpn.x, lpn.y, lpn.z) == (1500, 2.0, 1.0, -3.0)
    hb = rx.decode(bytearray(enc.encode(mav.MAVLINK_MSG_ID_HEARTBEAT, snap)))
    assert hb.custom_mode == 6 << 16 and hb.base_mode == 129 and hb.system_status == mav.MAV_STATE_ACTIVE
    ss = rx.decode(bytearray(enc.encode(mav.MAVLINK_MSG_ID_SYS_STATUS, snap)))
    assert (ss.errors_comm, ss.errors_count1, ss.errors_count2, ss.errors_count3, ss.load) == (1, 2, 3, 4, 42)
    assert ss.errors_count4 == 5 + 6 + 7  # unsigned + bad signature + replayed


def test_p4_solve_time_encoding():
    from vehicles.commands import Failsafe, LandedState
    from vehicles.dynamics import DynamicsModel, initial_state, view

    assert len(mio.P4_SOLVE_NAME) <= 10  # NAMED_VALUE_FLOAT.name is char[10]
    v = view(DynamicsModel.PAPER, initial_state(DynamicsModel.PAPER, (0.0, 0.0, 1.0), 0.0))
    enc, rx = mout.TelemetryEncoder(SYSID), mav.MAVLink(None)
    assert enc.can_encode(mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT)
    for p4_ms in (2.5, math.nan):
        snap = mout.Snapshot(1.5, 1e9, v, np.zeros(4), True, FlightMode.HOLD, LandedState.IN_AIR, Failsafe.NONE,
                            np.zeros(3), 0, (0,) * len(mout.COUNTERS), p4_ms)
        m = rx.decode(bytearray(enc.encode(mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, snap)))
        assert (m.time_boot_ms, m.name) == (1500, mio.P4_SOLVE_NAME)
        assert m.value == p4_ms or (math.isnan(p4_ms) and math.isnan(m.value))


def test_fast_frames_are_the_bytes_pymavlink_packs():
    """TelemetryEncoder.frame (the hot streams' packer): header, payload (trailing zeros
    trimmed), CRC with CRC_EXTRA, sequence numbers shared with the pymavlink path."""
    import numpy as np

    enc = mout.TelemetryEncoder(7)
    ref = mav.MAVLink(None, srcSystem=7, srcComponent=1)
    rng = np.random.default_rng(3)
    for k in range(60):
        cls = mout.FAST[k % 3]
        n = 12 if cls is mav.MAVLink_attitude_quaternion_message else 7
        vals = [int(rng.integers(0, 2**32))] + [float(v) for v in rng.normal(size=n - 1)]
        if k % 5 == 0:
            vals[1:] = [0.0] * (n - 1)  # all-zero payload tail: trimmed
        ref.seq = enc._mav.seq
        if cls is mav.MAVLink_attitude_quaternion_message:
            want = cls(*vals[:8], vals[8:]).pack(ref)
        else:
            want = cls(*vals).pack(ref)
        got = enc.frame(cls, *vals)
        assert got == bytes(want)
        m = mav.MAVLink(None).parse_char(got)
        assert m.get_msgId() == cls.id and m.get_srcSystem() == 7


def test_every_message_the_encoder_builds_is_what_pymavlink_packs():
    import numpy as np

    from vehicles.dynamics import DynamicsModel, initial_state, view

    enc = mout.TelemetryEncoder(9)
    snap = mout.Snapshot(12.345, 1.7e9, view(DynamicsModel.PAPER, initial_state(DynamicsModel.PAPER, (1, 2, 3), 0.4)),
                         np.array([500.0, 510.0, 520.0, 530.0]), True, FlightMode.OFFBOARD, LandedState.IN_AIR,
                         Failsafe.NONE, np.zeros(3), 123, (1, 2, 3, 70000, 0, 0, 0, 2**33, 9, 3), 0.25)
    ref = mav.MAVLink(None, srcSystem=9, srcComponent=1)
    for mid in sorted(enc._streamers):
        msgs = enc._streamers[mid](snap)
        ref.seq = enc._mav.seq
        want = b""
        for msg in msgs if isinstance(msgs, list) else [msgs]:
            want += bytes(msg.pack(ref))
            ref.seq = (ref.seq + 1) % 256
        assert enc.encode(mid, snap) == want, mid
    for build, msg in ((lambda: enc.statustext(4, "a text"), mav.MAVLink_statustext_message(4, b"a text")),
                       (lambda: enc.param_value("PHY_MASS_KG", 1.4, 40, 3),
                        mav.MAVLink_param_value_message(b"PHY_MASS_KG", 1.4, mav.MAV_PARAM_TYPE_REAL32, 40, 3))):
        ref.seq = enc._mav.seq
        assert build() == bytes(msg.pack(ref))


def test_a_long_statustext_goes_in_chunks_and_comes_back_whole():
    from gcs.links.mavlink.types import TextChunks
    enc = mout.TelemetryEncoder(7)
    parser = mav.MAVLink(None)
    for text in ("short", "x" * 50, "Failsafe: " + "a very long reason, " * 6, "y" * 100):
        frames = enc.statustexts(4, text)
        msgs = [parser.parse_char(f) for f in frames]
        assert len(frames) == (1 if len(text) <= 50 else len(text) // 50 + 1)
        assert all(m.get_type() == "STATUSTEXT" for m in msgs)
        if len(frames) > 1:  # one id, numbered chunks
            assert len({m.id for m in msgs}) == 1 and msgs[0].id != 0
            assert [m.chunk_seq for m in msgs] == list(range(len(frames)))
        chunks = TextChunks()
        got = [chunks.add(m) for m in msgs]
        assert got[:-1] == [None] * (len(msgs) - 1) and got[-1] == text
    # a lost middle chunk shows as such, and the text still ends
    msgs = [parser.parse_char(f) for f in enc.statustexts(4, "z" * 120)]
    chunks = TextChunks()
    assert chunks.add(msgs[0]) is None and chunks.add(msgs[2]) == "z" * 50 + "[...]" + "z" * 20
