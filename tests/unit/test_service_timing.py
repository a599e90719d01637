"""The service's step timing (gcs.service.timing) and its state prediction (gcs.service.predict).

With lockstep the live service samples at t_k itself (D = 0) while the vehicles wait for
u_k; without, or while samples get lost, it samples at t_k - D and predicts to t_k; for a PAPER-model leader the
prediction must be the vehicle's own integration (same plant, same 4 ms steps), so that
live steps see what the offline runner sees at t_k.
"""

import math

import numpy as np
import pytest

from gcs.service.predict import predict_follower_view, predict_leader_view
from gcs.service.timing import SAMPLE_GRID_S, TELEMETRY_PERIOD_S, StepTiming
from vehicles.dynamics import DynamicsModel
from vehicles.params import PAPER_QUAD as P
from vehicles.plant import Plant
from vehicles.translational import accel_from_attitude_thrust


def test_the_lead_is_whole_stream_periods_covering_the_recent_transport():
    tm = StepTiming(0.3)
    assert tm.lead_s(1.0, 0.0005) == pytest.approx(TELEMETRY_PERIOD_S)  # first guess: ~9 ms -> one period
    for _ in range(10):
        tm.note(1.0, 0.98, 0.985, timed=True)  # 5 ms transport
    assert tm.lead_s(1.0, None) == pytest.approx(0.02)
    for _ in range(10):
        tm.note(1.0, 0.98, 1.005, timed=True)  # 25 ms: p95 + margin needs two periods
    assert tm.lead_s(1.0, None) == pytest.approx(0.04)
    assert tm.lead_s(1.0, None, first=True) == pytest.approx(0.14)  # cold first step: at least T/2
    tm.cold_solve_wall_s = 0.1
    assert tm.lead_s(1.0, None, first=True) == pytest.approx(0.22)  # 2 x 100 ms + 11 ms, whole periods
    assert tm.lead_s(4.0, None, first=True) == pytest.approx(0.4)  # never beyond what a vehicle holds
    tm.rate_changed(10.0)  # 10x faster: the same wall time is 10x more sim time, capped at T/2
    assert tm.lead_s(10.0, None) == pytest.approx(0.14)


def test_lockstep_samples_at_t_k_until_a_sample_is_lost():
    tm = StepTiming(0.3, exact=True)
    for _ in range(10):
        tm.note(1.0, 0.98, 1.005, timed=True)  # 25 ms transport: no matter, the vehicles wait at t_k
    tm.begin_step()
    assert tm.lead_s(1.0, None) == 0.0
    assert tm.lead_s(1.0, None, first=True) == pytest.approx(0.14)  # (the first step is solved ahead)
    tm.sample_lost()  # a vehicle waiting at t_k sends no later sample: predict again for a while
    assert tm.late_samples == 1
    for _ in range(40):
        assert tm.lead_s(1.0, None) == pytest.approx(0.04)
        tm.begin_step()
    assert tm.lead_s(1.0, None) == 0.0
    assert StepTiming(0.3).lead_s(1.0, None) == pytest.approx(TELEMETRY_PERIOD_S)  # without lockstep


def test_a_first_step_transport_is_recorded_but_not_adapted_to():
    tm = StepTiming(0.3)
    tm.note(1.0, 0.86, 0.92, timed=True, first=True)  # 60 ms cold solve
    assert tm.transport_s == [pytest.approx(0.06)]
    assert tm.lead_s(1.0, 0.0) == pytest.approx(0.02)


def test_latency_is_sample_to_acting_and_late_setpoints_show():
    tm = StepTiming(0.3)
    tm.begin_step()
    assert tm.note(2.0, 1.98, 1.99, timed=True) == pytest.approx(0.02)  # early: acts at t_k
    assert tm.note(2.0, 1.98, 2.007, timed=True) == pytest.approx(0.027)  # late: acts on arrival
    assert tm.note(2.0, 1.98, 1.99, timed=False) == pytest.approx(0.01)  # untimed: on arrival
    tm.end_step()
    assert tm.step_late_s == [pytest.approx(0.007)]


@pytest.mark.parametrize("now", [0.0, 1.2345, 7.99, 100.001])
def test_the_first_step_is_on_the_grid_with_its_sample_still_to_come(now):
    lead, tm = 0.14, StepTiming(0.3)
    assert tm.grid_s == pytest.approx(0.6)  # 2 T = 15 x 40 ms
    t0 = tm.first_step_at(now, lead, 1.0)
    assert t0 - lead > now
    assert abs(t0 / 0.6 - round(t0 / 0.6)) < 1e-6
    assert t0 - lead - now <= 0.6 + 0.01
    assert StepTiming(0.2).grid_s == pytest.approx(0.2) and StepTiming(0.25).grid_s == pytest.approx(1.0)
    assert pytest.approx(0.04) == SAMPLE_GRID_S


def test_the_leader_is_predicted_as_its_plant_integrates_it():
    plant = Plant.at_rest(P, DynamicsModel.PAPER, (0.0, 0.0, 3.0), 0.3)
    w = np.array([560.0, 555.0, 562.0, 556.0])
    for _ in range(40):
        plant.step(w, 0.004)
    start = plant.view()
    for _ in range(10):  # 40 ms on
        plant.step(w, 0.004)
    pred = predict_leader_view(start, w, 0.04, P, DynamicsModel.PAPER)
    np.testing.assert_allclose(pred.p_enu_m, plant.view().p_enu_m, atol=1e-12)
    np.testing.assert_allclose(pred.euler_rad, plant.view().euler_rad, atol=1e-12)


def test_a_leader_prediction_does_not_sink_into_the_ground():
    start = Plant.at_rest(P, DynamicsModel.PAPER, (1.0, 2.0, 0.0), 0.0).view()
    pred = predict_leader_view(start, np.full(4, 300.0), 0.1, P, DynamicsModel.PAPER)  # below hover
    assert pred.p_enu_m[2] == 0.0 and np.all(pred.v_enu_m_s == 0.0)


def test_a_follower_is_predicted_at_the_acceleration_of_its_attitude_and_thrust():
    view = Plant.at_rest(P, DynamicsModel.PAPER, (0.0, 0.0, 2.0), 0.0).view()
    view = view.__class__(view.p_enu_m, np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.1, 0.0]), view.q_wxyz,
                          view.w_flu_rad_s, view.rotor_rad_s)
    f = P.mass_kg * P.g_m_s2 / math.cos(0.1)
    a = accel_from_attitude_thrust(0.0, 0.1, 0.0, f, P)
    pred = predict_follower_view(view, f, 0.02, P)
    np.testing.assert_allclose(pred.v_enu_m_s, view.v_enu_m_s + a * 0.02)
    np.testing.assert_allclose(pred.p_enu_m, view.p_enu_m + view.v_enu_m_s * 0.02 + 0.5 * a * 0.02 ** 2)
    assert predict_follower_view(pred, f, 0.0, P) is pred
