"""gcs.links.mavlink.telemetry: PX4 mode numbers, ENU decoding and the sim-clock estimator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.links.mavlink.telemetry import (
    FlightMode,
    LandedState,
    SimClockEstimator,
    TelemetryStore,
    mode_from_custom_mode,
    parse_flight_mode,
    px4_main_sub,
)
from vehicles import frames
from vehicles.mavlink_io import mav


@pytest.mark.parametrize("mode, main, sub", [(FlightMode.HOLD, 4, 3), (FlightMode.TAKEOFF, 4, 2),
                                             (FlightMode.LAND, 4, 6), (FlightMode.OFFBOARD, 6, 0)])
def test_px4_custom_mode_numbers(mode, main, sub):
    assert px4_main_sub(mode) == (main, sub)
    assert mode_from_custom_mode(main << 16 | sub << 24) is mode
    assert parse_flight_mode(mode.name.lower()) is mode


def test_unknown_modes():
    assert mode_from_custom_mode(3 << 16) is None  # POSCTL: not a mavswarm mode
    with pytest.raises(ValueError, match="unknown flight mode"):
        parse_flight_mode("acro")


def test_store_decodes_ned_frd_into_enu_flu():
    store = TelemetryStore(sysid=2)
    assert store.snapshot() is None
    q_enu = frames.euler_to_quat(0.1, -0.2, 0.7)
    q_ned = frames.quat_enu_flu_to_ned_frd(q_enu)
    w_frd = frames.flu_to_frd([0.3, -0.1, 0.2])
    custom = 6 << 16  # PX4 OFFBOARD: main 6, sub 0
    store.update(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                               mav.MAV_MODE_FLAG_SAFETY_ARMED | 1, custom, 4, 3), 1.0)
    store.update(mav.MAVLink_local_position_ned_message(1500, -2.0, 3.0, -4.0, 0.5, 0.25, -1.0), 1.0)
    assert store.snapshot() is None  # no attitude yet
    store.update(mav.MAVLink_attitude_quaternion_message(1480, *q_ned, *w_frd), 1.1)
    store.update(mav.MAVLink_extended_sys_state_message(0, mav.MAV_LANDED_STATE_IN_AIR), 1.1)
    snap = store.snapshot()
    assert snap.t_sim_s == pytest.approx(1.48)  # the older of position and attitude
    np.testing.assert_allclose(snap.p_enu_m, [3.0, -2.0, 4.0])
    np.testing.assert_allclose(snap.v_enu_m_s, [0.25, 0.5, 1.0])
    np.testing.assert_allclose(snap.q_wxyz, q_enu, atol=1e-6)
    np.testing.assert_allclose(snap.euler_rad, [0.1, -0.2, 0.7], atol=1e-6)
    np.testing.assert_allclose(snap.w_flu_rad_s, [0.3, -0.1, 0.2], atol=1e-6)
    assert snap.armed and snap.mode is FlightMode.OFFBOARD and snap.landed_state is LandedState.IN_AIR
    assert snap.rotor_rad_s is None and snap.home_amsl_m is None
    with pytest.raises(ValueError):
        snap.p_enu_m[0] = 1.0  # a snapshot is read-only



def test_store_keeps_the_latest_p4_solve_time():
    store = TelemetryStore(sysid=2)
    store.update(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 1, 4 << 16, 4, 3), 1.0)
    store.update(mav.MAVLink_local_position_ned_message(1500, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0), 1.0)
    store.update(mav.MAVLink_attitude_quaternion_message(1500, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 1.0)
    assert store.snapshot().p4_solve_ms is None  # not seen yet
    assert not store.update(mav.MAVLink_named_value_float_message(1500, b"OTHER", 9.0), 1.0)
    assert store.snapshot().p4_solve_ms is None  # another name is not P4's
    store.update(mav.MAVLink_named_value_float_message(1500, b"P4_MS", math.nan), 1.0)
    assert math.isnan(store.snapshot().p4_solve_ms)  # P4 did not run in that window
    store.update(mav.MAVLink_named_value_float_message(1600, b"P4_MS", 1.25), 1.1)
    assert store.snapshot().p4_solve_ms == 1.25


def test_sim_clock_estimator_fits_speedup_and_offset():
    est = SimClockEstimator(window=8, rate_hint=1.0)
    assert est.sim_time_at(0.0) is None and est.rtt_s is None
    rate, offset = 4.0, 100.0
    for k in range(8):
        t1 = 10.0 + k
        est.add(t1, offset + rate * (t1 + 0.0005), t1 + 0.001 + (0.05 if k == 3 else 0.0))  # one slow answer
    assert est.rtt_s == pytest.approx(0.001)
    assert est.rate == pytest.approx(rate, rel=1e-3)
    assert est.sim_time_at(20.0) == pytest.approx(offset + rate * 20.0, abs=0.01)
    for k in range(20):  # telemetry stamps take over the rate
        est.add_stamp(30.0 + 0.1 * k, 5.0 + 2.0 * 0.1 * k)
    assert est.rate == pytest.approx(2.0)
    with pytest.raises(ValueError):
        est.add(1.0, 0.0, 0.5)


def test_store_gives_the_sample_at_a_past_stamp():
    """The service logs each step with the state measured at t_k, after later samples came."""
    store = TelemetryStore(sysid=2)
    store.update(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                               mav.MAV_MODE_FLAG_SAFETY_ARMED | 1, 6 << 16, 4, 3), 1.0)
    q_ned = frames.quat_enu_flu_to_ned_frd(frames.euler_to_quat(0.0, 0.0, 0.0))
    for k in range(10):  # 50 Hz: stamps 1000, 1020, ... ms, north = k m
        t_ms = 1000 + 20 * k
        store.update(mav.MAVLink_local_position_ned_message(t_ms, float(k), 0.0, -1.0, 0.0, 0.0, 0.0), 1.0)
        store.update(mav.MAVLink_attitude_quaternion_message(t_ms, *q_ned, 0.0, 0.0, 0.0), 1.0)
    assert store.snapshot().t_sim_s == pytest.approx(1.18)
    past = store.snapshot(at_s=1.06)
    assert past.t_sim_s == pytest.approx(1.06)
    np.testing.assert_allclose(past.p_enu_m, [0.0, 3.0, 1.0])  # ENU: east 0, north 3, up 1
    assert store.snapshot(at_s=1.07) is None  # no sample stamped then
    assert store.snapshot(at_s=0.5) is None  # older than the history
