"""The service's pure helpers: latency prediction, neighbour advance, bus -> NeighbourData."""

from __future__ import annotations

import numpy as np

from gcs.control.follower_mpc import InfoPattern, NeighbourData
from gcs.links.codec import decode, encode_state_full, encode_state_limited
from gcs.service_support import (advance_neighbour, neighbour_data, predict_leader_view,
                                 predict_translational_view)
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
