"""`mavswarm vehicle` over real UDP on loopback, with pymavlink as the client (docs/mavlink.md).

Tests that do not fly share one vehicle (module fixture); flight tests start their own.
Nothing here asserts wall-clock timing: message rates are checked on the simulated
``time_boot_ms`` stamps, which are exact.
"""

from __future__ import annotations

import math
import signal
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.procs import REPO, VehicleProc, connect, drain, mav, wait_msg
from vehicles import frames
from vehicles.params import PAPER_QUAD

pytestmark = pytest.mark.integration

SYSID = 3
HOLD_MODE = (4 << 16) | (3 << 24)  # PX4 AUTO.LOITER
OFFBOARD_MODE = 6 << 16
LAND_MODE = (4 << 16) | (6 << 24)
NAN = float("nan")


def command(conn, cmd: int, *params: float, target: int = SYSID, timeout_s: float = 20.0):
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(target, 1, cmd, 0, *p)
    return wait_msg(conn, "COMMAND_ACK", timeout_s, lambda m: m.command == cmd)


def arm(conn) -> None:
    assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
    wait_msg(conn, "HEARTBEAT", cond=lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def take_off(conn, altitude_m: float = 2.0) -> None:
    arm(conn)
    assert command(conn, mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, NAN).result == mav.MAV_RESULT_ACCEPTED
    wait_msg(conn, "LOCAL_POSITION_NED", 60, lambda m: m.z < -(altitude_m - 0.15))
    wait_msg(conn, "HEARTBEAT", 30, lambda m: m.custom_mode == HOLD_MODE)


def sys_status(conn):
    return wait_msg(conn, "SYS_STATUS")


@pytest.fixture(scope="module", params=[0, 3], ids=["alone", "in-a-host"])
def ground_vehicle(request):
    """One disarmed vehicle at ENU (3, 1, 0), shared by the tests that do not fly: a
    ``mavswarm vehicle``, then the same vehicle inside a host with 3 others."""
    with VehicleProc(SYSID, speedup=4, extra=["--x", "3", "--y", "1"], neighbours=request.param) as v:
        conn = connect(v.port)
        v.wait_ready(conn)
        yield v, conn
        conn.close()
        assert v.stop() == 0, v.logs()
        assert f"READY sysid={SYSID} port={v.port}" in v.stdout_path.read_text()


@pytest.fixture
def ground(ground_vehicle):
    """The shared vehicle and its client, with the backlog of earlier tests dropped."""
    v, conn = ground_vehicle
    drain(conn)
    v.wait_ready(conn)
    return v, conn


def test_heartbeat_and_every_stream(ground):
    _, conn = ground
    hb = wait_msg(conn, "HEARTBEAT")
    assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4)
    assert hb.custom_mode == HOLD_MODE and hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mav.MAV_STATE_STANDBY
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (SYSID, 1)
    lpn = wait_msg(conn, "LOCAL_POSITION_NED")
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((1.0, 3.0, 0.0), abs=1e-6)  # ENU (3, 1, 0) in NED
    gpi = wait_msg(conn, "GLOBAL_POSITION_INT")
    lat, lon, alt = frames.local_ned_to_geodetic((1.0, 3.0, 0.0), 47.397742, 8.545594, 488.0)
    assert (gpi.lat, gpi.lon, gpi.alt, gpi.relative_alt) == (round(lat * 1e7), round(lon * 1e7), 488000, 0)
    assert gpi.hdg == 9000  # ENU yaw 0 faces east: heading 90 deg
    att = wait_msg(conn, "ATTITUDE")
    assert att.yaw == pytest.approx(math.pi / 2) and att.roll == pytest.approx(0.0)
    q = wait_msg(conn, "ATTITUDE_QUATERNION")
    assert [q.q1, q.q2, q.q3, q.q4] == pytest.approx(list(frames.euler_to_quat(0, 0, math.pi / 2)), abs=1e-6)
    home = wait_msg(conn, "HOME_POSITION")
    assert (home.x, home.y, home.z, home.altitude) == pytest.approx((1.0, 3.0, 0.0, 488000))
    assert wait_msg(conn, "EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    assert list(wait_msg(conn, "ACTUATOR_OUTPUT_STATUS").actuator[:4]) == [0.0] * 4
    st = wait_msg(conn, "SYSTEM_TIME")
    assert st.time_unix_usec > 1.6e15 and st.time_boot_ms > 0
    first = wait_msg(conn, "ATTITUDE").time_boot_ms
    assert wait_msg(conn, "ATTITUDE", cond=lambda m: m.time_boot_ms != first).time_boot_ms > first


def test_two_clients_both_get_telemetry(ground):
    v, conn = ground
    other = connect(v.port)
    try:
        for c in (conn, other):
            assert wait_msg(c, "ATTITUDE").get_srcSystem() == SYSID
            assert wait_msg(c, "HEARTBEAT").get_srcSystem() == SYSID
    finally:
        other.close()


def test_set_message_interval_changes_a_rate(ground):
    _, conn = ground

    def deltas(n: int) -> set[int]:
        stamps = [wait_msg(conn, "ATTITUDE").time_boot_ms for _ in range(n)]
        return set(np.diff(stamps))

    assert deltas(6) == {100}  # the default: 10 Hz of simulated time (docs/vehicles.md)
    assert command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 200_000).result == 0
    wait_msg(conn, "ATTITUDE")  # may still be on the old grid
    assert deltas(4) == {200}
    ack = command(conn, mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE)
    assert ack.result == 0 and wait_msg(conn, "MESSAGE_INTERVAL").interval_us == 200_000
    assert command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -1).result == 0
    t_off = wait_msg(conn, "LOCAL_POSITION_NED").time_boot_ms
    # 1 s of simulated time passes without any ATTITUDE stamped after the switch-off
    late = []
    wait_msg(conn, ["ATTITUDE", "LOCAL_POSITION_NED"],
             cond=lambda m: (m.get_type() == "ATTITUDE" and m.time_boot_ms > t_off and late.append(m))
             or (m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms > t_off + 1000))
    assert not late
    assert command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 20_000).result == 0
    wait_msg(conn, "ATTITUDE")
    assert deltas(4) == {20}
    assert command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 0).result == 0  # default
    wait_msg(conn, "ATTITUDE")
    assert deltas(3) == {100}
    assert command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 1000).result == mav.MAV_RESULT_UNSUPPORTED


def test_request_message_version_home_and_unsupported(ground):
    _, conn = ground
    assert command(conn, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    ver = wait_msg(conn, "AUTOPILOT_VERSION")
    for cap in (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2, mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT, mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET):
        assert ver.capabilities & cap
    assert command(conn, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION).result == 0
    assert wait_msg(conn, "HOME_POSITION").altitude == 488000
    assert command(conn, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE).result == 0
    assert command(conn, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_BATTERY_STATUS).result == \
        mav.MAV_RESULT_UNSUPPORTED
    assert command(conn, mav.MAV_CMD_DO_FLIGHTTERMINATION, 1).result == mav.MAV_RESULT_UNSUPPORTED
    conn.mav.mission_request_list_send(SYSID, 1, 0)  # QGroundControl asks on connect: no mission here
    assert wait_msg(conn, "MISSION_COUNT").count == 0


def test_timesync_answered_with_sim_time(ground):
    _, conn = ground
    conn.mav.timesync_send(0, 123456789)
    ts = wait_msg(conn, "TIMESYNC", cond=lambda m: m.ts1 == 123456789 and m.tc1 != 0)
    t_ms = wait_msg(conn, "ATTITUDE").time_boot_ms
    assert 0 < ts.tc1 <= t_ms * 1_000_000 + 1


def test_commands_for_other_systems_are_ignored(ground):
    _, conn = ground
    conn.mav.command_long_send(SYSID + 1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert command(conn, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HEARTBEAT).result == 0
    assert not wait_msg(conn, "HEARTBEAT").base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


def test_parameters_list_read_set_and_rejected_set(ground):
    _, conn = ground
    conn.mav.param_request_list_send(SYSID, 1)
    first = wait_msg(conn, "PARAM_VALUE")
    values = {first.param_index: first}
    while len(values) < first.param_count:
        m = wait_msg(conn, "PARAM_VALUE")
        values[m.param_index] = m
    assert sorted(values) == list(range(first.param_count))
    by_name = {m.param_id: m for m in values.values()}
    assert all(len(n) <= 16 and m.param_type == mav.MAV_PARAM_TYPE_REAL32 for n, m in by_name.items())
    assert by_name["PHY_MASS_KG"].param_value == pytest.approx(1.4)
    assert by_name["PHY_OMEGA_MAX"].param_value == pytest.approx(600.0)
    assert by_name["COM_OF_LOSS_T"].param_value == pytest.approx(0.5)
    assert by_name["COM_DL_LOSS_T"].param_value == pytest.approx(3.0)

    conn.mav.param_request_read_send(SYSID, 1, b"COM_OF_LOSS_T", -1)
    assert wait_msg(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T").param_value == \
        pytest.approx(0.5)
    idx = by_name["PHY_MASS_KG"].param_index
    conn.mav.param_request_read_send(SYSID, 1, b"", idx)
    assert wait_msg(conn, "PARAM_VALUE", cond=lambda m: m.param_index == idx).param_id == "PHY_MASS_KG"

    conn.mav.param_set_send(SYSID, 1, b"MIS_TAKEOFF_ALT", 3.5, mav.MAV_PARAM_TYPE_REAL32)
    assert wait_msg(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "MIS_TAKEOFF_ALT").param_value == 3.5
    errors_before = sys_status(conn).errors_count3
    for name, value in ((b"PHY_MASS_KG", 2.0), (b"COM_OF_LOSS_T", -1.0)):  # read-only; invalid
        conn.mav.param_set_send(SYSID, 1, name, value, mav.MAV_PARAM_TYPE_REAL32)
        got = {}
        wait_msg(conn, ["PARAM_VALUE", "STATUSTEXT"],
                 cond=lambda m: name.decode() in (m.param_id if m.get_type() == "PARAM_VALUE" else m.text)
                 and got.setdefault(m.get_type(), m) and len(got) == 2)
        assert got["PARAM_VALUE"].param_value == by_name[name.decode()].param_value
    assert sys_status(conn).errors_count3 >= errors_before + 2
    conn.mav.param_set_send(SYSID, 1, b"MIS_TAKEOFF_ALT", 2.0, mav.MAV_PARAM_TYPE_REAL32)
    wait_msg(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "MIS_TAKEOFF_ALT" and m.param_value == 2.0)


def _raw_v2(msg_id: int, payload: bytes, sysid: int = 255, compid: int = 190) -> bytes:
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, sysid, compid, msg_id & 0xFFFF, msg_id >> 16)
    return header + payload + b"\x00\x00"


def test_bad_input_is_counted_reported_and_survived(ground):
    v, conn = ground
    before = sys_status(conn)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    try:
        raw.sendto(b"\x00garbage, not MAVLink at all", ("127.0.0.1", v.port))
        bad_crc = bytearray(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(sender))
        bad_crc[-1] ^= 0xFF
        raw.sendto(bytes(bad_crc), ("127.0.0.1", v.port))
        raw.sendto(_raw_v2(42424, b"\x01\x02\x03"), ("127.0.0.1", v.port))  # no such message id
    finally:
        raw.close()
    conn.mav.set_actuator_control_target_send(0, 0, SYSID, 1, [NAN, 0.5, 0.5, 0.5, 0, 0, 0, 0])
    conn.mav.set_actuator_control_target_send(0, 0, SYSID, 1, [1.5, 0.5, 0.5, 0.5, 0, 0, 0, 0])
    conn.mav.set_attitude_target_send(0, SYSID, 1, 7, [1, 0, 0, 0], 0, 0, 0, NAN)
    conn.mav.set_actuator_control_target_send(0, 0, SYSID, 1, [0.5] * 4 + [0] * 4)  # valid, but disarmed
    needles = ("malformed", "unknown msg id 42424", "non-finite", "out of [0, 1]", "disarmed")
    texts: list[str] = []
    try:
        wait_msg(conn, "STATUSTEXT", cond=lambda m: texts.append(m.text) or all(
            any(n in t for t in texts) for n in needles))
    except AssertionError:
        raise AssertionError(f"STATUSTEXTs seen: {texts}") from None
    after = wait_msg(conn, "SYS_STATUS", cond=lambda m: m.errors_count1 >= before.errors_count1 + 4)
    assert after.errors_comm >= before.errors_comm + 2
    assert after.errors_count2 >= before.errors_count2 + 1
    assert list(wait_msg(conn, "ACTUATOR_OUTPUT_STATUS").actuator[:4]) == [0.0] * 4  # nothing applied
    assert not wait_msg(conn, "HEARTBEAT").base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    t0 = wait_msg(conn, "ATTITUDE").time_boot_ms
    wait_msg(conn, "ATTITUDE", cond=lambda m: m.time_boot_ms > t0 + 500)  # still streaming


def test_bad_and_good_start_parameters():
    bad = subprocess.run([sys.executable, "-m", "mavswarm", "vehicle", "--sysid", "1", "--port", "1999",
                          "--param", "PHY_MASS_KG=-3"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stdout == ""
    assert len(bad.stderr.strip().splitlines()) == 1 and "PHY_MASS_KG" in bad.stderr
    with VehicleProc(9, extra=["--param", "PHY_MASS_KG=1.38", "--param", "mis_takeoff_alt=1.5"]) as v:
        conn = connect(v.port)
        v.wait_ready(conn)
        conn.mav.param_request_read_send(9, 1, b"PHY_MASS_KG", -1)
        assert wait_msg(conn, "PARAM_VALUE").param_value == pytest.approx(1.38)
        conn.close()


@pytest.mark.parametrize("neighbours", [0, 2], ids=["alone", "in-a-host"])
def test_arm_takeoff_hold_and_land(neighbours):
    with VehicleProc(SYSID, speedup=4, neighbours=neighbours) as v:
        conn = connect(v.port)
        v.wait_ready(conn)
        take_off(conn)
        assert wait_msg(conn, "EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_IN_AIR
        hb = wait_msg(conn, "HEARTBEAT")
        assert hb.system_status == mav.MAV_STATE_ACTIVE and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        t0 = wait_msg(conn, "LOCAL_POSITION_NED").time_boot_ms
        held = wait_msg(conn, "LOCAL_POSITION_NED", cond=lambda m: m.time_boot_ms > t0 + 2000)
        assert held.z == pytest.approx(-2.0, abs=0.15) and math.hypot(held.x, held.y) < 0.1
        assert wait_msg(conn, "GLOBAL_POSITION_INT").relative_alt == pytest.approx(2000, abs=150)
        rotors = wait_msg(conn, "ACTUATOR_OUTPUT_STATUS").actuator[:4]
        assert all(abs(w - PAPER_QUAD.hover_omega_rad_s) < 40 for w in rotors)
        assert command(conn, mav.MAV_CMD_NAV_LAND).result == mav.MAV_RESULT_ACCEPTED
        wait_msg(conn, "HEARTBEAT", cond=lambda m: m.custom_mode == LAND_MODE)
        wait_msg(conn, "HEARTBEAT", 60, lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        assert wait_msg(conn, "EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_ON_GROUND
        conn.close()
        assert v.stop() == 0


def stream_until(conn, send, types, cond, timeout_s: float = 30.0):
    """Keep sending a setpoint (every 50 ms wall) until a message matches."""
    while True:
        send()
        try:
            return wait_msg(conn, types, 0.05, cond)
        except AssertionError:
            timeout_s -= 0.05
            if timeout_s <= 0:
                raise


def test_offboard_rotor_speeds_then_offboard_lost_failsafe():
    with VehicleProc(SYSID, speedup=2) as v:
        conn = connect(v.port)
        v.wait_ready(conn)
        arm(conn)
        ratio = 582.0 / PAPER_QUAD.omega_max_rad_s  # above hover (557 rad/s): climbs

        def send():
            conn.mav.set_actuator_control_target_send(0, 0, SYSID, 1, [ratio] * 4 + [0.0] * 4)

        send()
        ack = command(conn, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        stream_until(conn, send, "HEARTBEAT", lambda m: m.custom_mode == OFFBOARD_MODE)
        out = stream_until(conn, send, "ACTUATOR_OUTPUT_STATUS", lambda m: m.actuator[0] > 500)
        assert list(out.actuator[:4]) == pytest.approx([582.0] * 4, abs=0.01)
        stream_until(conn, send, "LOCAL_POSITION_NED", lambda m: m.z < -0.5 and m.vz < -0.3)
        # Setpoints stop: hold onboard, and say so.
        wait_msg(conn, "STATUSTEXT", cond=lambda m: "offboard" in m.text.lower())
        wait_msg(conn, "HEARTBEAT", cond=lambda m: m.custom_mode == HOLD_MODE
                 and m.system_status == mav.MAV_STATE_CRITICAL)
        t0 = wait_msg(conn, "LOCAL_POSITION_NED").time_boot_ms
        held = wait_msg(conn, "LOCAL_POSITION_NED", cond=lambda m: m.time_boot_ms > t0 + 3000)
        assert abs(held.vz) < 0.2 and held.z < -0.3
        conn.close()


def test_offboard_attitude_setpoint_tilts_the_right_way():
    with VehicleProc(SYSID, speedup=2) as v:
        conn = connect(v.port)
        v.wait_ready(conn)
        take_off(conn)
        pitch_enu = math.radians(8.0)  # positive ENU pitch tilts the thrust toward +x (east)
        q_ned = frames.quat_enu_flu_to_ned_frd(frames.euler_to_quat(0.0, pitch_enu, 0.0))
        thrust = PAPER_QUAD.mass_kg * PAPER_QUAD.g_m_s2 / math.cos(pitch_enu) / PAPER_QUAD.thrust_max_n
        start = wait_msg(conn, "LOCAL_POSITION_NED")

        def send():
            conn.mav.set_attitude_target_send(0, SYSID, 1, 7, list(q_ned), 0, 0, 0, thrust)

        send()
        assert command(conn, mav.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == mav.MAV_RESULT_ACCEPTED
        att = stream_until(conn, send, "ATTITUDE", lambda m: m.pitch < -math.radians(6))
        assert abs(att.roll) < math.radians(2)
        moved = stream_until(conn, send, "LOCAL_POSITION_NED", lambda m: m.y > start.y + 0.5)
        assert moved.vy > 0.2 and abs(moved.x - start.x) < 0.3  # east = +y NED, not north
        conn.close()


def test_gcs_lost_failsafe_lands():
    with VehicleProc(SYSID, speedup=4) as v:
        conn = connect(v.port)
        v.wait_ready(conn)
        take_off(conn)
        # From now on the client only listens: no more GCS heartbeats.
        wait_msg(conn, "STATUSTEXT", 30, lambda m: "GCS" in m.text, keepalive=False)
        wait_msg(conn, "HEARTBEAT", 30, lambda m: m.custom_mode == LAND_MODE, keepalive=False)
        wait_msg(conn, "LOCAL_POSITION_NED", 60, lambda m: m.z > -0.05, keepalive=False)
        conn.close()


def test_command_int_legacy_set_mode_and_denied_commands(ground):
    _, conn = ground
    conn.mav.command_int_send(SYSID, 1, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0,
                              1, 0, 0, 0, 0, 0, 0)
    assert wait_msg(conn, "COMMAND_ACK", cond=lambda m: m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM).result == 0
    wait_msg(conn, "HEARTBEAT", cond=lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    # OFFBOARD without a setpoint stream is refused (PX4 does the same), with a reason
    ack = command(conn, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert ack.result == mav.MAV_RESULT_DENIED
    wait_msg(conn, "STATUSTEXT", cond=lambda m: "OFFBOARD denied" in m.text)
    assert command(conn, mav.MAV_CMD_DO_SET_MODE, 1, 3, 0).result == mav.MAV_RESULT_DENIED  # POSCTL: no such mode
    assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 7).result == mav.MAV_RESULT_DENIED
    conn.mav.set_mode_send(SYSID, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LAND_MODE)  # legacy SET_MODE
    wait_msg(conn, "HEARTBEAT", cond=lambda m: m.custom_mode == LAND_MODE
             or not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == 0  # forced disarm
    wait_msg(conn, "HEARTBEAT", cond=lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def test_shared_epoch_stamps_and_sigint_exit():
    epoch = time.time() - 100.0
    with VehicleProc(11, speedup=1, extra=["--epoch", repr(epoch)]) as v:
        conn = connect(v.port)
        v.wait_ready(conn)
        assert wait_msg(conn, "ATTITUDE").time_boot_ms >= 100_000  # simulated time counts from the epoch
        st = wait_msg(conn, "SYSTEM_TIME")
        assert st.time_unix_usec == pytest.approx((epoch + st.time_boot_ms / 1000.0) * 1e6, abs=2e3)
        conn.close()
        v.proc.send_signal(signal.SIGINT)
        assert v.proc.wait(20) == 0


def test_port_in_use_is_a_one_line_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "mavswarm", "vehicle", "--sysid", "1", "--port", str(port)],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and r.stdout == "" and len(r.stderr.strip().splitlines()) == 1, r.stderr


def _boot_ms_over(conn, wall_s: float) -> list[tuple[float, int]]:
    """(wall, time_boot_ms) of every ATTITUDE seen during ``wall_s`` of wall time."""
    out, end = [], time.monotonic() + wall_s
    while time.monotonic() < end:
        m = conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.2)
        if m is not None:
            out.append((time.monotonic(), m.time_boot_ms))
    return out


def test_sim_speedup_set_live_keeps_time_continuous():
    """PARAM_SET SIM_SPEEDUP 4 on a vehicle started at 1: simulated time runs on without a jump
    back and (loosely, the machine is shared) faster than wall time afterwards."""
    with VehicleProc(11, speedup=1) as v:
        conn = connect(v.port)
        v.wait_ready(conn)
        conn.mav.param_request_read_send(11, 1, b"SIM_SPEEDUP", -1)
        assert wait_msg(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "SIM_SPEEDUP").param_value == 1.0
        before = _boot_ms_over(conn, 0.5)
        for bad in (0.0, -2.0, 51.0):  # answered with the unchanged value (STATUSTEXT is rate-limited)
            conn.mav.param_set_send(11, 1, b"SIM_SPEEDUP", bad, mav.MAV_PARAM_TYPE_REAL32)
            assert wait_msg(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "SIM_SPEEDUP").param_value == 1.0
        conn.mav.param_set_send(11, 1, b"SIM_SPEEDUP", 4.0, mav.MAV_PARAM_TYPE_REAL32)
        assert wait_msg(conn, "PARAM_VALUE",
                        cond=lambda m: m.param_id == "SIM_SPEEDUP" and m.param_value == 4.0).param_value == 4.0
        after = _boot_ms_over(conn, 2.0)
        stamps = [ms for _, ms in before + after]
        assert stamps == sorted(stamps), "simulated time jumped backwards"
        (w0, t0), (w1, t1) = after[len(after) // 4], after[-1]
        rate = (t1 - t0) / 1000.0 / (w1 - w0)
        print(f"sim seconds per wall second after SIM_SPEEDUP 4: {rate:.2f}")
        assert rate > 1.5, rate  # ~4 on an idle machine; only "clearly faster than 1" is asserted
        conn.close()
        assert v.stop() == 0, v.logs()
