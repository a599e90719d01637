"""The lag-aware prediction model of P2/P3 and its identification from the closed attitude loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.follower_model import (
    DEFAULT_ATTITUDE_LAG,
    AttitudeLag,
    FollowerFormulation,
    lag_state,
    lag_step_response,
    prediction_model,
    propagate_lag,
)
from gcs.control.follower_mpc import Discretisation, transition_matrices
from sitl.lag_identification import acceleration_step_response, fit_attitude_lag
from vehicles.dynamics import DynamicsModel, KinematicView
from vehicles.frames import euler_to_quat
from vehicles.params import PAPER_QUAD
from vehicles.translational import accel_from_attitude_thrust

T = 0.3


@pytest.mark.parametrize("disc", list(Discretisation))
def test_paper_formulation_is_the_double_integrator(disc):
    a, b = prediction_model(FollowerFormulation.PAPER, DEFAULT_ATTITUDE_LAG, T, euler=disc is Discretisation.EULER)
    a0, b0 = transition_matrices(T, disc)
    np.testing.assert_allclose(a, a0, atol=1e-12)
    np.testing.assert_allclose(b, b0, atol=1e-12)


def test_lag_model_holds_the_step_response_and_a_direct_vertical():
    lag = AttitudeLag(6.0, 0.7)
    for t in (0.05, 0.3, 0.9):
        a, b = prediction_model(FollowerFormulation.LAG_AWARE, lag, t)
        # from rest, u = e_x held for t: the lag state's acceleration is the step response
        assert b[6, 0] == pytest.approx(float(lag_step_response(lag, np.array([t]))[0]), abs=1e-9)
        assert b[8, 1] == pytest.approx(b[6, 0], abs=1e-12)  # y as x
        assert b[5, 2] == pytest.approx(t) and b[2, 2] == pytest.approx(0.5 * t * t)  # z: no lag
        assert abs(b[3, 0]) < t * b[6, 0]  # the velocity lags the input
    # the response's integral: v(t) = integral of a; check against a fine Euler sum
    ts = np.linspace(0.0, 0.9, 90001)
    y = lag_step_response(lag, ts)
    a, b = prediction_model(FollowerFormulation.LAG_AWARE, lag, 0.9)
    assert b[3, 0] == pytest.approx(np.trapezoid(y, ts), abs=1e-6)
    for zeta in (0.5, 1.0, 1.5):  # every damping: closed form against the discretised model
        lz = AttitudeLag(5.0, zeta)
        assert prediction_model(FollowerFormulation.LAG_AWARE, lz, 0.4)[1][6, 0] == pytest.approx(
            float(lag_step_response(lz, np.array([0.4]))[0]), abs=1e-9)


def test_lag_state_is_eq5_and_its_rate():
    p = PAPER_QUAD
    thrust = 1.1 * p.mass_kg * p.g_m_s2
    e = np.array([0.05, 0.12, 0.4])
    rates = np.array([0.3, -0.2, 0.1])

    def view(euler, w):
        return KinematicView(np.zeros(3), np.zeros(3), euler, euler_to_quat(*euler), w, None)

    s = lag_state(view(e, rates), thrust, p)
    acc = accel_from_attitude_thrust(*e, thrust, p)
    assert s[0] == pytest.approx(acc[0]) and s[2] == pytest.approx(acc[1])
    h = 1e-6
    acc2 = accel_from_attitude_thrust(*(e + h * rates), thrust, p)
    assert s[1] == pytest.approx((acc2[0] - acc[0]) / h, rel=1e-4)
    assert s[3] == pytest.approx((acc2[1] - acc[1]) / h, rel=1e-4)
    np.testing.assert_allclose(lag_state(view(np.zeros(3), np.zeros(3)), thrust, p), 0.0, atol=1e-12)


def test_attitude_lag_is_validated():
    for bad in (dict(wn_rad_s=0.0, zeta=1.0), dict(wn_rad_s=5.0, zeta=math.nan), dict(wn_rad_s=True, zeta=1.0)):
        with pytest.raises(ValueError):
            AttitudeLag(**bad)


@pytest.mark.parametrize("axis", [0, 1])
def test_default_lag_is_what_the_closed_attitude_loop_does(axis):
    """Identified again from the vehicle (plant + autopilot + P4): the default's constants hold."""
    u = [0.0, 0.0, 0.0]
    u[axis] = 1.0
    t, acc = acceleration_step_response(PAPER_QUAD, DynamicsModel.PAPER, tuple(u), duration_s=2.0)
    lag, rms = fit_attitude_lag(t, acc[:, axis])
    assert rms < 0.01
    assert lag.wn_rad_s == pytest.approx(DEFAULT_ATTITUDE_LAG.wn_rad_s, rel=0.05)
    assert lag.zeta == pytest.approx(DEFAULT_ATTITUDE_LAG.zeta, rel=0.05)
    assert np.abs(acc[-50:, 2]).max() < 0.05  # the vertical channel stays put


def test_propagate_lag_carries_a_stale_lag_state_forward():
    xi = np.array([0.5, 2.0, -0.3, 0.0])
    u = np.array([1.0, -1.0, 0.2])
    np.testing.assert_array_equal(propagate_lag(xi, u, 0.0, DEFAULT_ATTITUDE_LAG), xi)
    a, b = prediction_model(FollowerFormulation.LAG_AWARE, DEFAULT_ATTITUDE_LAG, 0.02)
    x = np.r_[np.zeros(6), xi]
    np.testing.assert_allclose(propagate_lag(xi, u, 0.02, DEFAULT_ATTITUDE_LAG), (a @ x + b @ u)[6:])
    # two halves make the whole
    half = propagate_lag(propagate_lag(xi, u, 0.01, DEFAULT_ATTITUDE_LAG), u, 0.01, DEFAULT_ATTITUDE_LAG)
    np.testing.assert_allclose(half, propagate_lag(xi, u, 0.02, DEFAULT_ATTITUDE_LAG), atol=1e-12)
