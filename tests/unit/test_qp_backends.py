"""The dense-QP back-ends (daqp, osqp) solve the same problems to the same answers, and say so
with a typed status when they cannot."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.control.follower_mpc import (
    FollowerFormulation,
    FollowerMpc,
    FollowerMpcConfig,
    InfoPattern,
    NeighbourData,
    SeparationConfig,
)
from vehicles.params import PAPER_QUAD
from vehicles.qp_backends import QpBackend, QpSettings, QpStatus, make_dense_solver
from vehicles.translational import feasible_accel_box

TIGHT = QpSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=100000)
BIG = 1e30


def _random_qp(rng, n=12, m=10):
    r = rng.normal(size=(n, n))
    h = r @ r.T + 0.5 * np.eye(n)
    q = rng.normal(size=n) * 5
    a = rng.normal(size=(m, n))
    lb, ub = -rng.uniform(0.2, 1.0, n), rng.uniform(0.2, 1.0, n)
    l, u = -rng.uniform(0.1, 1.0, m), rng.uniform(0.1, 1.0, m)
    u[::3] = BIG  # one-sided rows
    return h, q, a, lb, ub, l, u


def test_both_back_ends_agree_on_random_qps_and_their_updates():
    rng = np.random.default_rng(11)
    h, q, a, lb, ub, l, u = _random_qp(rng)
    solvers = {b: make_dense_solver(b, h, q, a, lb, ub, l, u, TIGHT, a_pattern=np.ones_like(a, bool))
               for b in QpBackend}
    for k in range(40):
        if k:  # new data every round: the linear term, the bounds, and now and then the rows
            q = rng.normal(size=q.size) * 5
            l = -rng.uniform(0.1, 1.0, l.size)
            kw = dict(q=q, l=l, u=u)
            if k % 5 == 0:
                a = rng.normal(size=a.shape)
                kw["a"] = a
            for s in solvers.values():
                s.update(**kw)
        sols = {b: s.solve() for b, s in solvers.items()}
        for sol in sols.values():
            assert sol.status is QpStatus.SOLVED
        x_d, x_o = sols[QpBackend.DAQP].x, sols[QpBackend.OSQP].x
        np.testing.assert_allclose(x_d, x_o, atol=1e-5)
        assert np.all(x_d >= lb - 1e-6) and np.all(x_d <= ub + 1e-6)
        ax = a @ x_d
        assert np.all(ax >= l - 1e-6) and np.all(ax <= u + 1e-6)


@pytest.mark.parametrize("warm", [True, False])
@pytest.mark.parametrize("backend", list(QpBackend))
def test_update_q_is_update_with_q_alone(backend, warm):
    rng = np.random.default_rng(5)
    h, q, a, lb, ub, l, u = _random_qp(rng)
    settings = QpSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=100000, warm_start=warm)
    by_keyword, direct = (make_dense_solver(backend, h, q, a, lb, ub, l, u, settings) for _ in range(2))
    for _ in range(5):  # the same sequence of linear terms: the same solutions, bit for bit
        q = rng.normal(size=q.size) * 5
        by_keyword.update(q=q)
        direct.update_q(q)
        s1, s2 = by_keyword.solve(), direct.solve()
        assert s1.status is s2.status is QpStatus.SOLVED
        assert s1.x.tobytes() == s2.x.tobytes() and s1.iterations == s2.iterations


@pytest.mark.parametrize("backend", list(QpBackend))
def test_infeasible_and_iteration_limited_problems_say_so(backend):
    h = np.eye(2)
    a = np.array([[1.0, 0.0], [1.0, 0.0]])
    s = make_dense_solver(backend, h, np.zeros(2), a, np.full(2, -BIG), np.full(2, BIG),
                          np.array([1.0, -BIG]), np.array([BIG, 0.0]))  # x0 >= 1 and x0 <= 0
    assert s.solve().status is QpStatus.PRIMAL_INFEASIBLE
    rng = np.random.default_rng(2)
    h, q, a, lb, ub, l, u = _random_qp(rng, n=20, m=30)
    limited = make_dense_solver(backend, h, q * 20, a, lb, ub, l, u, QpSettings(max_iter=1))
    sol = limited.solve()
    assert sol.status is QpStatus.MAX_ITER_REACHED and not sol.status.usable


@pytest.mark.parametrize("info", list(InfoPattern))
@pytest.mark.parametrize("formulation", list(FollowerFormulation))
def test_p2_p3_plans_agree_between_back_ends(info, formulation):
    """The follower's own QP (with the separation rows active now and then) on random data."""
    box = feasible_accel_box(PAPER_QUAD)
    rng = np.random.default_rng(5)
    mpcs = {b: FollowerMpc(PAPER_QUAD, {1: [2, 0, 2]},
                           FollowerMpcConfig(info=info, formulation=formulation, backend=b, eps_abs=1e-8,
                                             eps_rel=1e-8, max_iter=200000))
            for b in QpBackend}
    worst = 0.0
    for _ in range(40):
        x0 = np.r_[rng.uniform(-3, 3, 2), rng.uniform(0.5, 4), rng.uniform(-1.5, 1.5, 3)]
        lag = rng.uniform(-1, 1, 4) if formulation is FollowerFormulation.LAG_AWARE else None
        lead = {1: NeighbourData(1, np.r_[rng.uniform(-3, 3, 3), rng.uniform(-1, 1, 3)],
                                 rng.uniform(box.lower, box.upper, (10, 3)), 0.0)}
        other = {3: NeighbourData(3, np.r_[x0[:3] + rng.uniform(-2.5, 2.5, 3), rng.uniform(-1, 1, 3)],
                                  np.zeros((10, 3)), 0.0)}
        res = {b: m.solve(x0, lead, lag_state=lag, others=other, cooperative={3}) for b, m in mpcs.items()}
        for r in res.values():
            assert r.status.usable, r.status
        assert res[QpBackend.DAQP].separation_vehicles == res[QpBackend.OSQP].separation_vehicles
        worst = max(worst, float(np.abs(res[QpBackend.DAQP].plan - res[QpBackend.OSQP].plan).max()))
    assert worst < 1e-3, worst
    assert SeparationConfig().enabled  # the default flies with the rows
