"""P1's condensed Gauss-Newton QP: daqp and osqp solve the same problem to the same answer.

The QP comes from a real linearisation of P1 (casadi Jacobians of the leader model), far
from the reference so that bounds, heights and tilts are active; nothing is mocked.
"""

from __future__ import annotations

import numpy as np
import pytest

from gcs.control.leader_backends import U_SCALE_RAD_S, GaussNewton
from gcs.control.leader_nmpc import LeaderMpc, LeaderMpcConfig, LeaderScheme
from gcs.control.leader_qp import DaqpQp, OsqpQp, QpStatus
from gcs.control.references import LineReference
from vehicles.params import PAPER_QUAD

N = 10


def _p1_qp(x0: np.ndarray, t0_s: float):
    """The data GaussNewton hands its QP at the hover plan, as plain arrays."""
    mpc = LeaderMpc(PAPER_QUAD, LeaderMpcConfig(scheme=LeaderScheme.SQP_DAQP))
    gn = mpc._backend
    assert isinstance(gn, GaussNewton) and mpc._model.lin is not None
    y_ref = LineReference().stacked(t0_s, 0.3, N)
    U = np.full(4 * N, PAPER_QUAD.hover_omega_rad_s)
    ry, js, _X, ct, c_lo, _merit = mpc._model.lin(x0, U, y_ref)
    Js = js.reshape(4 * N, -1)
    su = U_SCALE_RAD_S
    H = Js @ Js.T + su * su * np.diag(gn._r_reg)
    g = Js @ ry + su * gn._r * (U - PAPER_QUAD.hover_omega_rad_s)
    lo, hi = (PAPER_QUAD.omega_min_rad_s - U) / su, (PAPER_QUAD.omega_max_rad_s - U) / su
    return H, g, lo, hi, ct.reshape(5 * N, 4 * N).copy(), c_lo.copy()


def _structure():
    nu = 4 * N
    causal = np.arange(nu)[None, :] < 4 * (np.arange(N)[:, None] + 1)
    pattern = np.vstack([causal] * 5)
    slack_of_row = np.concatenate([np.zeros(N, dtype=int), np.ones(4 * N, dtype=int)])
    return nu, pattern, slack_of_row, np.full(2, 1e3), np.full(2, 1e2)


@pytest.mark.parametrize("x0_p, t0", [((8.0, -6.0, 0.0), 0.0), ((0.0, 0.0, 0.05), 3.0)])
def test_daqp_and_osqp_agree_on_a_p1_qp(x0_p, t0):
    x0 = np.zeros(12)
    x0[0:3] = x0_p
    x0[8] = -0.5 if x0_p[2] > 0 else 0.0  # sinking near the ground: the height rows bind
    data = _p1_qp(x0, t0)
    nu, pattern, slack_of_row, w1, w2 = _structure()
    a = DaqpQp(nu, pattern, slack_of_row, w1, w2).solve(*data)
    b = OsqpQp(nu, pattern, slack_of_row, w1, w2, eps=1e-7, max_iter=200000).solve(*data)
    assert a.status is QpStatus.SOLVED and b.status is QpStatus.SOLVED
    H, g, lo, hi, C, c_lo = data

    def objective(d, s):
        return 0.5 * d @ H @ d + g @ d + w1 @ s + 0.5 * s @ (w2 * s)

    # Both feasible, the same optimum (the cost is strictly convex: the same minimiser).
    for out in (a, b):
        assert np.all(out.d >= lo - 1e-5) and np.all(out.d <= hi + 1e-5) and np.all(out.s >= -1e-6)
        assert np.all(C @ out.d + out.s[slack_of_row] >= c_lo - 1e-5)
    assert objective(a.d, a.s) == pytest.approx(objective(b.d, b.s), rel=1e-5, abs=1e-6)
    np.testing.assert_allclose(a.d * U_SCALE_RAD_S, b.d * U_SCALE_RAD_S, atol=0.05)  # rad/s
    assert np.any(np.isclose(a.d, lo, atol=1e-9) | np.isclose(a.d, hi, atol=1e-9))  # bounds active


def test_the_daqp_workspace_is_reused_and_warm():
    """The same QP twice: the second solve starts from the first's working set."""
    data = _p1_qp(np.array([8.0, -6.0, 0.0] + [0.0] * 9), 0.0)
    nu, pattern, slack_of_row, w1, w2 = _structure()
    qp = DaqpQp(nu, pattern, slack_of_row, w1, w2)
    first, again = qp.solve(*data), qp.solve(*data)
    np.testing.assert_allclose(again.d, first.d, atol=1e-9)
    assert again.iterations < first.iterations


def test_an_infeasible_hard_qp_is_named_and_bad_shapes_are_refused():
    nu = 2
    pattern = np.ones((1, nu), dtype=bool)
    qp = DaqpQp(nu, pattern, np.array([0]), np.array([1.0]), np.array([1.0]))
    # Softened, an impossible row is just paid for: C d >= 5 with |d| <= 1 leaves s = 3.
    out = qp.solve(np.eye(nu), np.zeros(nu), -np.ones(nu), np.ones(nu), np.ones((1, nu)), np.array([5.0]))
    assert out.status is QpStatus.SOLVED and out.s[0] == pytest.approx(3.0, abs=1e-6)
    lo_hi_crossed = qp.solve(np.eye(nu), np.zeros(nu), np.ones(nu), -np.ones(nu), np.ones((1, nu)), np.zeros(1))
    assert lo_hi_crossed.status in (QpStatus.INFEASIBLE, QpStatus.FAILED)
    with pytest.raises(ValueError):
        DaqpQp(3, pattern, np.array([0]), np.array([1.0]), np.array([1.0]))
    with pytest.raises(ValueError):
        OsqpQp(nu, pattern, np.array([1]), np.array([1.0]), np.array([1.0]))


def test_the_soft_rows_read_the_prediction():
    """lin's rows are [z >= z_min; +-roll, +-pitch >= -tilt] of stages 1..N; its merit is the rollout's."""
    mpc = LeaderMpc(PAPER_QUAD)
    model = mpc._model
    rng = np.random.default_rng(3)
    x0 = np.zeros(12)
    x0[0:3], x0[3:5] = (1.0, 0.0, 0.2), (0.3, -0.2)  # tilted beyond 25 deg... in roll, near the ground
    x0[8] = -1.0
    U = PAPER_QUAD.hover_omega_rad_s + rng.uniform(-20, 20, 4 * N)
    y_ref = LineReference().stacked(0.0, 0.3, N)
    _ry, _js, X, ct, c_lo, merit = (a.copy() for a in model.lin(x0, U, y_ref))  # (buffers: reused)
    Xs = X.reshape(N + 1, 12)[1:]
    t = mpc.tilt_max_rad
    expect = np.concatenate([-Xs[:, 2], -t - Xs[:, 3], -t + Xs[:, 3], -t - Xs[:, 4], -t + Xs[:, 4]])
    np.testing.assert_allclose(c_lo, expect, atol=1e-12)
    m_roll, X_roll, _cost = model.merit(x0, y_ref, U.reshape(N, 4))
    assert float(merit[0]) == pytest.approx(m_roll, rel=1e-12)
    np.testing.assert_allclose(X_roll.reshape(-1), X, atol=1e-12)
    viol = max(0.0, -Xs[:, 2].min()), max(0.0, np.abs(Xs[:, 3:5]).max() - t)
    assert m_roll == pytest.approx(_cost + sum(1e3 * v + 50.0 * v * v for v in viol), rel=1e-9)
    # C row by row: the Jacobian of those rows in the scaled step (a finite difference).
    j = 5
    dU = np.zeros(4 * N)
    dU[j] = 1e-3
    c_lo2 = model.lin(x0, U + dU, y_ref)[4].copy()
    C = ct.reshape(5 * N, 4 * N)
    np.testing.assert_allclose(C[:, j] * 1e-3 / U_SCALE_RAD_S, -(c_lo2 - c_lo), atol=1e-8)
