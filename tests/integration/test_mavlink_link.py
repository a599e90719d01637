"""gcs.links.mavlink.link against real ``mavswarm vehicle`` processes on loopback.

Every vehicle is a subprocess from tests/procs.py, stopped by PID in a ``finally`` (the
VehicleProc context manager), also when a test fails. Readiness is a HEARTBEAT seen; every
wait polls with a deadline; no assertion is about speed (RTT figures go to the report).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from gcs.links.mavlink.link import (
    CommandRejected,
    CommandTimeout,
    FlightMode,
    LandedState,
    LinkConfig,
    LinkLost,
    LinkTimeout,
    MavlinkLink,
    ParamRejected,
)
from tests.procs import VehicleProc, free_udp_port
from vehicles.params import PAPER_QUAD

pytestmark = pytest.mark.integration

READY_S = 60.0  # a vehicle process on a shared 2-core machine can take a while to start
WAIT_S = 30.0  # deadline of any poll (a bound against hanging, never a speed claim)
SETPOINT_MSGS = ("SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET")


def _wait_for(pred, what: str, timeout_s: float = WAIT_S, link: MavlinkLink | None = None):
    """Poll ``pred`` on fresh telemetry (or every 20 ms) until it holds; AssertionError after the deadline."""
    deadline = time.monotonic() + timeout_s
    t_sim = -math.inf
    while time.monotonic() < deadline:
        if link is not None:
            tel = link.wait_telemetry_after(t_sim, timeout_s)
            t_sim = tel.t_sim_s
            if pred(tel):
                return tel
        else:
            value = pred()
            if value:
                return value
            time.sleep(0.02)  # polling a condition, not waiting for readiness
    raise AssertionError(f"{what} not seen within {timeout_s} s")


def _take_off(link: MavlinkLink, altitude_m: float = 2.0):
    link.arm()
    link.takeoff(altitude_m)
    return _wait_for(lambda t: t.mode is FlightMode.HOLD and abs(t.p_enu_m[2] - altitude_m) < 0.05
                     and np.linalg.norm(t.v_enu_m_s) < 0.05, f"hover at {altitude_m} m", link=link)


def test_commands_acknowledged_and_telemetry_in_enu():
    """arm, takeoff -> climbs to +2 m in ENU where the vehicle was put, HOLD; land -> ground, disarm."""
    with VehicleProc(sysid=7, speedup=4, extra=["--x", "3", "--y", "-2", "--yaw-deg", "30"]) as v, \
            MavlinkLink(7, v.port) as link:
        link.wait_connected(READY_S)
        tel = link.wait_telemetry_after(-math.inf, WAIT_S)
        assert not tel.armed and tel.mode is FlightMode.HOLD
        np.testing.assert_allclose(tel.p_enu_m, [3.0, -2.0, 0.0], atol=1e-3)
        assert tel.euler_rad[2] == pytest.approx(math.radians(30.0), abs=1e-3)

        ack = link.arm()
        assert ack.result == mav.MAV_RESULT_ACCEPTED and ack.attempts == 1
        _wait_for(lambda t: t.armed, "armed", link=link)
        link.takeoff(2.0)
        _wait_for(lambda t: t.mode is FlightMode.TAKEOFF or t.p_enu_m[2] > 0.1, "takeoff begins", link=link)
        tel = _wait_for(lambda t: t.mode is FlightMode.HOLD and abs(t.p_enu_m[2] - 2.0) < 0.05,
                        "hover at 2 m", link=link)
        # ENU: up is +z, east/north where the vehicle started, heading kept (ENU yaw 30 deg).
        np.testing.assert_allclose(tel.p_enu_m[:2], [3.0, -2.0], atol=0.05)
        assert tel.euler_rad[2] == pytest.approx(math.radians(30.0), abs=0.02)
        q_yaw = [math.cos(math.radians(15.0)), 0.0, 0.0, math.sin(math.radians(15.0))]
        assert abs(float(np.dot(tel.q_wxyz, q_yaw))) == pytest.approx(1.0, abs=1e-3)
        assert tel.landed_state is LandedState.IN_AIR
        assert tel.rotor_rad_s is not None and np.all(tel.rotor_rad_s > 400.0)
        assert tel.home_amsl_m is not None and math.isfinite(tel.home_amsl_m)

        link.land()
        tel = _wait_for(lambda t: t.landed_state is LandedState.ON_GROUND and not t.armed,
                        "landed and disarmed", timeout_s=60.0, link=link)
        assert tel.p_enu_m[2] == pytest.approx(0.0, abs=0.05)
        assert link.command_retries == 0


def test_rejected_command_and_bad_arguments():
    """A DENIED result raises CommandRejected(command, result); bad arguments never reach the wire."""
    with VehicleProc(sysid=3, speedup=4) as v, MavlinkLink(3, v.port) as link:
        link.wait_connected(READY_S)
        with pytest.raises(CommandRejected) as err:
            link.set_mode(FlightMode.OFFBOARD)  # disarmed, and no setpoint streamed
        assert err.value.command == mav.MAV_CMD_DO_SET_MODE and err.value.result == mav.MAV_RESULT_DENIED
        sent = dict(link.tx_counts)
        for bad in (lambda: link.set_mode("sport"), lambda: link.takeoff(-1.0), lambda: link.takeoff(math.nan),
                    lambda: link.set_message_interval(mav.MAVLINK_MSG_ID_ATTITUDE, -5.0)):
            with pytest.raises(ValueError):
                bad()
        assert link.tx_counts.get("COMMAND_LONG") == sent.get("COMMAND_LONG")
        assert link.set_mode("hold").attempts == 1
        link.arm()
        _wait_for(lambda t: t.armed, "armed", link=link)
        assert link.disarm().result == mav.MAV_RESULT_ACCEPTED
        _wait_for(lambda t: not t.armed, "disarmed", link=link)
        link.arm()
        assert link.disarm(force=True).result == mav.MAV_RESULT_ACCEPTED


def test_bad_setpoints_raise_and_nothing_is_sent():
    """ValueError, no datagram: neither our counters nor the vehicle's rejected-setpoint counter move."""
    with VehicleProc(sysid=4, speedup=4) as v, MavlinkLink(4, v.port) as link:
        link.wait_connected(READY_S)
        w_max, f_max = PAPER_QUAD.omega_max_rad_s, PAPER_QUAD.thrust_max_n
        bad_calls = [
            lambda: link.send_rotor_speeds([500.0, 500.0, math.nan, 500.0]),
            lambda: link.send_rotor_speeds([500.0, 500.0, math.inf, 500.0]),
            lambda: link.send_rotor_speeds([500.0, w_max + 1.0, 500.0, 500.0]),
            lambda: link.send_rotor_speeds([500.0, -1.0, 500.0, 500.0]),
            lambda: link.send_rotor_speeds([500.0, 500.0, 500.0]),
            lambda: link.send_attitude([1.0, 0.0, 0.0, math.nan], 10.0),
            lambda: link.send_attitude([0.5, 0.0, 0.0, 0.0], 10.0),
            lambda: link.send_attitude([1.0, 0.0, 0.0], 10.0),
            lambda: link.send_attitude([1.0, 0.0, 0.0, 0.0], -0.1),
            lambda: link.send_attitude([1.0, 0.0, 0.0, 0.0], f_max * 1.01),
            lambda: link.send_attitude([1.0, 0.0, 0.0, 0.0], math.nan),
        ]
        for call in bad_calls:
            with pytest.raises(ValueError):
                call()
        assert not any(link.tx_counts.get(name) for name in SETPOINT_MSGS)

        def vehicle_rejected_setpoints() -> int:
            """errors_count1 of a SYS_STATUS sent after everything we sent so far was handled."""
            link.set_message_interval(mav.MAVLINK_MSG_ID_SYS_STATUS, 20.0)  # its ACK: our datagrams are in
            n0 = link.rx_counts.get("SYS_STATUS", 0)
            _wait_for(lambda: link.rx_counts.get("SYS_STATUS", 0) >= n0 + 2, "two fresh SYS_STATUS")
            return link.last_message("SYS_STATUS").errors_count1

        assert vehicle_rejected_setpoints() == 0
        # The counter is sensitive to what we send: a valid setpoint to a disarmed vehicle is refused.
        link.send_rotor_speeds([300.0, 300.0, 300.0, 300.0])
        assert link.tx_counts["SET_ACTUATOR_CONTROL_TARGET"] == 1
        assert vehicle_rejected_setpoints() == 1


def _arm_in_thread(link: MavlinkLink, tries: int) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def run() -> None:
        try:
            out["ack"] = link.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], timeout_s=0.5, tries=tries)
        except Exception as exc:  # handed to the test thread
            out["error"] = exc

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, out


def test_command_reaches_a_vehicle_that_starts_late_thanks_to_retries():
    port = free_udp_port()
    with MavlinkLink(5, port) as link:
        th, out = _arm_in_thread(link, tries=120)  # up to 60 s: a cold start on a busy machine
        _wait_for(lambda: link.tx_counts.get("COMMAND_LONG", 0) >= 1, "first COMMAND_LONG sent")
        with VehicleProc(sysid=5, port=port, speedup=4):  # only now is anyone listening
            th.join(70.0)
            assert not th.is_alive()
            assert "error" not in out, out.get("error")
            ack = out["ack"]
            assert ack.result == mav.MAV_RESULT_ACCEPTED
            assert ack.attempts >= 2 and link.command_retries == ack.attempts - 1
            assert _wait_for(lambda t: t.armed, "armed", link=link)


def test_command_gets_through_a_stopped_then_continued_vehicle():
    """SIGSTOP during the first try, SIGCONT after the second is sent: the queued retry is answered."""
    cfg = LinkConfig(lost_after_s=30.0)  # the pause must not count as a lost vehicle here
    with VehicleProc(sysid=6, speedup=4) as v, MavlinkLink(6, v.port, config=cfg) as link:
        link.wait_connected(READY_S)
        link.wait_telemetry_after(-math.inf, WAIT_S)
        os.kill(v.pid, signal.SIGSTOP)
        try:
            th, out = _arm_in_thread(link, tries=20)
            _wait_for(lambda: link.tx_counts.get("COMMAND_LONG", 0) >= 2, "a retry sent")
        finally:
            os.kill(v.pid, signal.SIGCONT)
        th.join(20.0)
        assert not th.is_alive() and "error" not in out, out.get("error")
        assert out["ack"].attempts >= 2 and link.command_retries >= 1
        _wait_for(lambda t: t.armed, "armed", link=link)


def test_vanished_vehicle_is_reported_lost_and_pending_calls_raise():
    events: list[tuple[int, bool]] = []
    with VehicleProc(sysid=8, speedup=4) as v, \
            MavlinkLink(8, v.port, on_connection_change=lambda s, c: events.append((s, c))) as link:
        link.wait_connected(READY_S)
        tel = link.wait_telemetry_after(-math.inf, WAIT_S)
        v.proc.kill()  # SIGKILL by PID: no goodbye
        v.proc.wait(10.0)
        th, out = _arm_in_thread(link, tries=1000)  # would wait ~500 s if loss were not noticed
        with pytest.raises(LinkLost):
            for _ in range(10_000):  # telemetry waits also give up once the vehicle is lost
                tel = link.wait_telemetry_after(tel.t_sim_s, WAIT_S)
        th.join(WAIT_S)
        assert not th.is_alive() and isinstance(out.get("error"), LinkLost), out
        assert not link.connected
        # the callback fires on the receive thread just after waiters are woken: poll for it
        _wait_for(lambda: len(events) >= 2, "the lost callback")
        assert events == [(8, True), (8, False)]
        with pytest.raises(LinkLost):
            link.arm()


def test_a_paused_vehicle_is_lost_then_found_again():
    events: list[tuple[int, bool]] = []
    with VehicleProc(sysid=11, speedup=4) as v, \
            MavlinkLink(11, v.port, on_connection_change=lambda s, c: events.append((s, c))) as link:
        link.wait_connected(READY_S)
        os.kill(v.pid, signal.SIGSTOP)
        try:
            _wait_for(lambda: not link.connected, "the paused vehicle reported lost")
            with pytest.raises(LinkLost):
                link.arm()
        finally:
            os.kill(v.pid, signal.SIGCONT)
        link.wait_connected(WAIT_S)
        _wait_for(lambda: len(events) >= 3, "the found-again callback")  # fires after waiters wake
        assert events == [(11, True), (11, False), (11, True)]
        assert link.arm().result == mav.MAV_RESULT_ACCEPTED


def test_wait_connected_times_out_with_a_named_error():
    with MavlinkLink(9, free_udp_port()) as link:
        with pytest.raises(LinkTimeout):
            link.wait_connected(0.5)
        with pytest.raises(CommandTimeout) as err:
            link.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], timeout_s=0.1, tries=3)
        assert err.value.attempts == 3 and link.tx_counts["COMMAND_LONG"] == 3


def test_offboard_rotor_speeds_and_attitude_setpoints_keep_it_hovering():
    """The service's two setpoint kinds: rotor speeds (leader) and attitude + thrust (followers)."""
    with VehicleProc(sysid=2, speedup=2, extra=["--yaw-deg", "30"]) as v, MavlinkLink(2, v.port) as link:
        link.wait_connected(READY_S)
        tel = _take_off(link, 2.0)
        omega_hover = float(np.mean(tel.rotor_rad_s))
        yaw = float(tel.euler_rad[2])
        g, f_hover = PAPER_QUAD.g_m_s2, PAPER_QUAD.mass_kg * PAPER_QUAD.g_m_s2
        kind = {"rotor": True}
        stop = threading.Event()
        sent = {"n": 0}
        errors: list[BaseException] = []

        def control_loop() -> None:
            """A vertical PD on fresh telemetry: collective thrust only, attitude level."""
            t_sim = -math.inf
            try:
                while not stop.is_set():
                    t = link.wait_telemetry_after(t_sim, 10.0)
                    t_sim = t.t_sim_s
                    a = 2.0 * (2.0 - t.p_enu_m[2]) - 1.5 * t.v_enu_m_s[2]
                    scale = max(0.5, 1.0 + a / g)
                    if kind["rotor"]:
                        link.send_rotor_speeds(np.full(4, omega_hover * math.sqrt(scale)))
                    else:
                        q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
                        link.send_attitude(q, f_hover * scale)
                    sent["n"] += 1
            except BaseException as exc:
                errors.append(exc)

        th = threading.Thread(target=control_loop, daemon=True)
        th.start()
        try:
            _wait_for(lambda: sent["n"] >= 10, "setpoints streaming")
            link.set_mode(FlightMode.OFFBOARD)
            # mode comes from HEARTBEAT (1 Hz sim): the next one after the ACK says OFFBOARD
            _wait_for(lambda t: t.mode is FlightMode.OFFBOARD, "OFFBOARD in the heartbeat", link=link)
            for phase in ("rotor", "attitude"):
                kind["rotor"] = phase == "rotor"
                t0 = link.wait_telemetry_after(-math.inf, WAIT_S).t_sim_s
                while (tel := link.wait_telemetry_after(-math.inf, WAIT_S)).t_sim_s < t0 + 3.0:
                    assert tel.mode is FlightMode.OFFBOARD and tel.armed, (phase, tel)
                    assert abs(tel.p_enu_m[2] - 2.0) < 0.3, (phase, tel.p_enu_m)
                    assert np.linalg.norm(tel.p_enu_m[:2]) < 0.3, (phase, tel.p_enu_m)
                    assert abs(tel.euler_rad[0]) < 0.1 and abs(tel.euler_rad[1]) < 0.1, (phase, tel.euler_rad)
                    assert abs(tel.euler_rad[2] - yaw) < 0.1, (phase, tel.euler_rad)
                    link.wait_telemetry_after(tel.t_sim_s, WAIT_S)
                assert not errors, errors
        finally:
            stop.set()
            th.join(15.0)
        assert not errors, errors
        assert link.tx_counts["SET_ACTUATOR_CONTROL_TARGET"] > 0 and link.tx_counts["SET_ATTITUDE_TARGET"] > 0
        assert link.last_message("SYS_STATUS").errors_count1 == 0  # the vehicle refused none


def test_timesync_gives_a_finite_rtt_and_a_sim_clock_estimate():
    with VehicleProc(sysid=10, speedup=4) as v, MavlinkLink(10, v.port) as link:
        link.wait_connected(READY_S)
        _wait_for(lambda: link.timesync_count >= 3, "three TIMESYNC answers")
        rtt = link.rtt_s
        assert rtt is not None and math.isfinite(rtt) and 0.0 < rtt < 1.0
        tel = link.wait_telemetry_after(-math.inf, WAIT_S)
        est = link.sim_time_now_estimate()
        # The estimate is "now", the telemetry a moment ago: est >= its stamp, within a generous bound.
        assert est is not None and tel.t_sim_s - 0.1 <= est <= tel.t_sim_s + 2.0
        assert link.sim_rate == pytest.approx(4.0, rel=0.05)


def test_redundant_streams_are_not_decoded_but_still_recorded(tmp_path):
    """ATTITUDE (after ATTITUDE_QUATERNION), GLOBAL_POSITION_INT (after home), SYSTEM_TIME: skipped,
    yet in the .tlog."""
    from pymavlink import mavutil

    from gcs.links.mavlink.tlog import RecordingLink, TlogWriter

    skipped = ("ATTITUDE", "GLOBAL_POSITION_INT", "SYSTEM_TIME")
    path = tmp_path / "vehicle-11.tlog"
    with VehicleProc(sysid=11, speedup=4) as v, RecordingLink(11, v.port, tlog=TlogWriter(path)) as link:
        link.wait_connected(READY_S)
        _wait_for(lambda _tel: all(link.skipped_counts.get(n, 0) >= 3 for n in skipped), "skipped streams", link=link)
        tel = link.wait_telemetry_after(-math.inf, WAIT_S)
        assert tel.home_amsl_m is not None
        assert link.rx_counts["ATTITUDE_QUATERNION"] > 3 * link.rx_counts.get("ATTITUDE", 0)
        assert link.rx_counts.get("SYSTEM_TIME", 0) == 0
    counted = {n: link.rx_counts.get(n, 0) + link.skipped_counts.get(n, 0) for n in skipped}
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    recorded: dict[str, int] = {}
    while (m := conn.recv_match()) is not None:
        if m.get_srcSystem() == 11:
            recorded[m.get_type()] = recorded.get(m.get_type(), 0) + 1
    for n in skipped:
        assert recorded.get(n, 0) >= counted[n] >= 3, (n, recorded, counted)


def test_set_param_speedup_and_the_clock_refits():
    with VehicleProc(sysid=12, speedup=1) as v, MavlinkLink(12, v.port) as link:
        link.wait_connected(READY_S)
        _wait_for(lambda: link.timesync_count >= 1, "a TIMESYNC answer")
        assert link.set_param("MIS_TAKEOFF_ALT", 3.5) == 3.5
        with pytest.raises(ParamRejected, match="SIM_SPEEDUP"):
            link.set_param("SIM_SPEEDUP", 500.0)
        with pytest.raises(ValueError, match="finite"):
            link.set_param("SIM_SPEEDUP", math.nan)
        assert link.set_param("SIM_SPEEDUP", 4.0) == 4.0
        link.rate_changed(4.0)
        assert link.sim_rate == 4.0  # the hint until re-measured
        assert link.sim_time_now_estimate() is not None  # the offset survives the reset
        with pytest.raises(ValueError, match="sim rate"):
            link.rate_changed(0.0)
        # The re-fitted rate comes from the new stamps only (a loose bound: the machine is shared).
        tel = link.wait_telemetry_after(-math.inf, WAIT_S)
        _wait_for(lambda: link.wait_telemetry_after(tel.t_sim_s + 3.0, WAIT_S) is not None, "3 sim s more")
        assert 2.0 < link.sim_rate < 6.0
        assert link.connected


def test_tlog_flight_modes_are_the_vehicles_own(tmp_path):
    """pymavlink's mavflightmodes.py on a service .tlog reports the vehicle's modes only: the
    service's own HEARTBEATs (sysid 255, no mode) are not recorded, what it sends otherwise is."""
    from pymavlink import mavutil

    from gcs.links.mavlink.tlog import RecordingLink, TlogWriter

    path = tmp_path / "vehicle-13.tlog"
    with VehicleProc(sysid=13, speedup=4) as v, RecordingLink(13, v.port, tlog=TlogWriter(path)) as link:
        link.wait_connected(READY_S)
        tel = link.wait_telemetry_after(-math.inf, WAIT_S)
        _wait_for(lambda: link.wait_telemetry_after(tel.t_sim_s + 6.0, WAIT_S) is not None, "6 sim s of HOLD")
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    beats: dict[int, int] = {}
    sent: set[str] = set()
    while (m := conn.recv_match()) is not None:
        if m.get_type() == "HEARTBEAT":
            beats[m.get_srcSystem()] = beats.get(m.get_srcSystem(), 0) + 1
        elif m.get_srcSystem() != 13:
            sent.add(m.get_type())
    assert set(beats) == {13} and beats[13] >= 5, beats
    assert "TIMESYNC" in sent, sent  # the service's other traffic is still there
    tool = Path(sys.executable).parent / "mavflightmodes.py"
    out = subprocess.run([sys.executable, str(tool), str(path)], capture_output=True, text=True, timeout=60,
                         cwd=tmp_path).stdout
    changes = [ln for ln in out.splitlines() if "MAV.flightmode=" in ln]
    assert len(changes) == 1 and "MAV.flightmode=LOITER" in changes[0], out  # PX4's HOLD, once
    assert "LOITER  100% of flight time" in out, out
