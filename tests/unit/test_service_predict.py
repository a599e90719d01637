"""The service's pure helpers: latency prediction, neighbour advance, bus -> NeighbourData."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.control.follower_mpc import InfoPattern, NeighbourData
from gcs.links.wire import decode, encode_state_full, encode_state_limited
from gcs.service.neighbours import neighbour_data
from gcs.service.predict import advance_neighbour, predict_leader_view, predict_translational_view
from vehicles.dynamics import DynamicsModel, KinematicView
from vehicles.params import PAPER_QUAD


def _view(p=(0.0, 0.0, 2.0), v=(1.0, 0.0, 0.0)):
    return KinematicView(np.array(p, float), np.array(v, float), np.zeros(3), np.array([1.0, 0, 0, 0]),
                         np.zeros(3), None)


def test_translational_prediction_is_constant_acceleration():
    out = predict_translational_view(_view(), np.array([0.0, 2.0, 0.0]), 0.5)
    np.testing.assert_allclose(out.p_enu_m, [0.5, 0.25, 2.0])
    np.testing.assert_allclose(out.v_enu_m_s, [1.0, 1.0, 0.0])
    assert predict_translational_view(_view(), np.ones(3), 0.0) is not None


def test_leader_prediction_at_hover_keeps_height_and_drifts_with_velocity():
    w = np.full(4, PAPER_QUAD.hover_omega_rad_s)
    out = predict_leader_view(_view(), w, 0.1, PAPER_QUAD, DynamicsModel.PAPER)
    np.testing.assert_allclose(out.p_enu_m, [0.1, 0.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(out.euler_rad, 0.0, atol=1e-9)


def test_advance_neighbour_moves_state_along_its_first_input_and_keeps_the_stamp():
    d = NeighbourData(1, np.array([0.0, 0, 2, 1, 0, 0]), np.tile([0.0, 0.0, 1.0], (10, 1)), 3.0)
    a = advance_neighbour(d, 0.2)
    np.testing.assert_allclose(a.x_tr, [0.2, 0.0, 2.02, 1.0, 0.0, 0.2])
    assert a.t_s == 3.0 and a.sysid == 1
    assert advance_neighbour(d, -0.1) is d


def test_neighbour_data_from_either_payload_for_either_pattern():
    x, plan = np.arange(6.0), np.arange(30.0).reshape(10, 3)
    full = decode(encode_state_full(2, 7, 1.5, x, plan), sysid=2)
    lim = decode(encode_state_limited(2, 7, 1.5, x, plan[0]), sysid=2)
    np.testing.assert_allclose(neighbour_data(full, InfoPattern.FULL).u_plan, plan)
    np.testing.assert_allclose(np.reshape(neighbour_data(full, InfoPattern.LIMITED).u_plan, -1), plan[0])
    d = neighbour_data(lim, InfoPattern.LIMITED)
    assert d.t_s == 1.5 and d.sysid == 2
    np.testing.assert_allclose(d.x_tr, x)


# ---------------------------------------------------------------- staleness decision
from gcs.service.failsafe import FreshVerdict, freshness  # noqa: E402


def _fr(stamps, t, *, held=False, starting=False):
    return freshness((1, 2), stamps, t, 0.9, 1.8, held=held, starting=starting)


def test_fresh_neighbours_step_and_stale_ones_are_reported_but_still_step():
    assert _fr({1: 10.0, 2: 10.0}, 10.3).verdict is FreshVerdict.STEP
    f = _fr({1: 10.0, 2: 9.0}, 10.3)
    assert f.verdict is FreshVerdict.STEP and f.stale == {2} and abs(f.worst_age_s - 1.3) < 1e-12


def test_data_older_than_the_hold_age_holds_a_flying_follower_but_never_the_first_step():
    assert _fr({1: 10.0, 2: 6.6}, 10.0).verdict is FreshVerdict.HOLD
    # the step solved before the OFFBOARD switch: 3.4 s old data is extrapolated, not held
    assert _fr({1: 10.0, 2: 6.6}, 10.0, starting=True).verdict is FreshVerdict.STEP


def test_a_neighbour_never_heard_waits_at_the_start_and_holds_in_flight():
    assert _fr({1: 10.0}, 10.0, starting=True).verdict is FreshVerdict.WAIT
    assert _fr({1: 10.0}, 10.0).verdict is FreshVerdict.HOLD


def test_a_held_follower_resumes_only_below_the_stale_age():
    assert _fr({1: 10.0, 2: 8.0}, 10.0, held=True).verdict is FreshVerdict.STAY_HELD  # 2 s: above hold
    assert _fr({1: 10.0, 2: 8.9}, 10.0, held=True).verdict is FreshVerdict.STAY_HELD  # 1.1 s: below hold, still stale
    assert _fr({1: 10.0, 2: 9.5}, 10.0, held=True).verdict is FreshVerdict.RESUME
    assert _fr({1: 10.0}, 10.0, held=True).verdict is FreshVerdict.STAY_HELD


def test_freshness_rejects_inverted_ages():
    with pytest.raises(ValueError, match="stale_s < hold_s"):
        freshness((1,), {1: 0.0}, 0.0, 2.0, 1.0, held=False, starting=False)
