"""The leader's NMPC (Problem P1): prediction model, equilibrium, constraints, warm start,
fallbacks, and the paper's two examples flown closed loop on the paper-model plant.

Real casadi, osqp and ipopt throughout; no timing assertions (speed is reported, not tested).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs.control.leader_nmpc import (
    Discretisation,
    Fallback,
    LeaderMpc,
    LeaderMpcConfig,
    LeaderMpcResult,
    LeaderMpcStatus,
    LeaderScheme,
    available_schemes,
    run_closed_loop,
    time_to_track,
)
from gcs.control.references import LineReference, SpiralReference
from vehicles.dynamics import DynamicsModel
from vehicles.params import PAPER_QUAD
from vehicles.plant import Plant

N, T = 10, 0.3
U_E = PAPER_QUAD.hover_omega_rad_s
PLANT_DT = 0.004  # 250 Hz physics


@pytest.fixture(scope="module")
def rti() -> LeaderMpc:
    return LeaderMpc(PAPER_QUAD)


def _hover_state(p=(0.0, 0.0, 2.0), yaw=0.0) -> np.ndarray:
    x = np.zeros(12)
    x[0:3] = p
    x[5] = yaw
    return x


def _const_ref(p, yaw=0.0) -> np.ndarray:
    y = np.zeros((N + 1, 6))
    y[:, 0:3] = p
    y[:, 5] = yaw
    return y


def test_defaults_are_example_one():
    cfg = LeaderMpcConfig()
    assert (cfg.sample_s, cfg.horizon, cfg.rk4_substeps) == (0.3, 10, 1)
    assert cfg.scheme is LeaderScheme.RTI_DAQP and cfg.discretisation is Discretisation.RK4
    assert cfg.q_diag == (1.0,) * 6 and cfg.p_diag == (1.0,) * 6 and cfg.r_diag == (1e-5,) * 4
    assert abs(U_E - 557.14) < 0.01


def test_rk4_prediction_matches_the_plant(rti):
    """The casadi RK4 prediction (one step per 0.3 s) against the plant at 250 Hz, input held."""
    rng = np.random.default_rng(1)
    plan = U_E + rng.uniform(-4.0, 4.0, size=(N, 4))
    x0 = _hover_state((1.0, -2.0, 5.0), yaw=0.3)
    x0[6:9] = (0.5, -0.2, 0.1)
    pred = rti.predict(x0, plan)
    plant = Plant(PAPER_QUAD, DynamicsModel.PAPER, x0.copy(), on_ground=False)
    sim = [x0.copy()]
    for u in plan:
        for _ in range(int(round(T / PLANT_DT))):
            plant.step(u, PLANT_DT)
        sim.append(plant.x.copy())
    sim = np.array(sim)
    assert pred.shape == (N + 1, 12)
    np.testing.assert_allclose(pred[1], sim[1], atol=1e-4)  # one sample: RK4 error only
    np.testing.assert_allclose(pred[:, 0:3], sim[:, 0:3], atol=2e-3)  # positions over 3 s
    np.testing.assert_allclose(pred[:, 3:6], sim[:, 3:6], atol=2e-3)  # attitude
    np.testing.assert_allclose(pred, sim, atol=5e-3)


def test_euler_prediction_is_the_papers_eq10():
    """Euler is selectable for the comparison: one step is x + T f(x, u)."""
    from vehicles.dynamics import paper_derivative

    mpc = LeaderMpc(PAPER_QUAD, LeaderMpcConfig(discretisation=Discretisation.EULER,
                                                scheme=LeaderScheme.IPOPT))
    x0 = _hover_state((0.0, 0.0, 3.0))
    x0[9:12] = (0.1, -0.2, 0.05)
    plan = np.full((N, 4), U_E) + np.array([3.0, -2.0, 1.0, 0.5])
    pred = mpc.predict(x0, plan)
    np.testing.assert_allclose(pred[1], x0 + T * paper_derivative(x0, plan[0], PAPER_QUAD), atol=1e-12)


def test_hover_is_an_equilibrium(rti):
    x0 = _hover_state((1.0, 2.0, 3.0), yaw=0.4)
    y_ref = _const_ref((1.0, 2.0, 3.0), yaw=0.4)
    cost, grad = rti.cost_gradient(x0, y_ref, np.full((N, 4), U_E))
    assert cost == pytest.approx(0.0, abs=1e-20)
    np.testing.assert_allclose(grad, 0.0, atol=1e-12)
    rti.reset()
    res = rti.solve(x0, y_ref)
    assert res.status is LeaderMpcStatus.SOLVED and res.fallback is None
    np.testing.assert_allclose(res.plan_u, U_E, atol=1e-3)
    np.testing.assert_allclose(res.plan_x[:, 0:3], np.tile(x0[0:3], (N + 1, 1)), atol=1e-6)


@pytest.mark.parametrize("scheme", [LeaderScheme.RTI_DAQP, LeaderScheme.SQP_DAQP, LeaderScheme.RTI_OSQP,
                                    LeaderScheme.SQP_OSQP, LeaderScheme.IPOPT])
def test_constraints_hold_on_random_feasible_problems(scheme):
    """Rotor speeds always in [0, 600]; predicted heights >= 0 (soft: a bounded violation)."""
    mpc = LeaderMpc(PAPER_QUAD, LeaderMpcConfig(scheme=scheme))
    rng = np.random.default_rng(7)
    for _ in range(6):
        mpc.reset()
        x0 = _hover_state((*rng.uniform(-2, 2, 2), rng.uniform(0.3, 2.0)), yaw=rng.uniform(-0.5, 0.5))
        x0[6:9] = rng.uniform(-0.5, 0.5, 3)
        x0[8] = rng.uniform(-1.0, 0.0)  # sinking towards the ground
        # A target within a metre, at most 0.3 m up: with the sink rate z >= 0 becomes active.
        target = (*(x0[0:2] + rng.uniform(-1, 1, 2)), rng.uniform(0.0, 0.3))
        res = mpc.solve(x0, _const_ref(target))
        assert res.fallback is None, res.status
        assert np.all(res.plan_u >= 0.0) and np.all(res.plan_u <= 600.0)
        assert np.all(res.u_rad_s == res.plan_u[0])
        tol = 1e-6 if scheme is LeaderScheme.IPOPT else 0.05
        assert res.plan_x[1:, 2].min() >= -tol
        assert np.abs(res.plan_x[1:, 3:5]).max() <= mpc.tilt_max_rad + tol
        np.testing.assert_allclose(res.plan_x, mpc.predict(x0, res.plan_u), atol=1e-9)


def test_warm_start_takes_fewer_iterations():
    """SQP from the shifted previous plan converges in fewer iterations than from hover."""
    mpc = LeaderMpc(PAPER_QUAD, LeaderMpcConfig(scheme=LeaderScheme.SQP_OSQP))
    ref = LineReference()
    x0 = _hover_state((0.5, 0.0, 0.5))
    first = mpc.solve(x0, ref.stacked(0.0, T, N))
    plant = Plant(PAPER_QUAD, DynamicsModel.PAPER, x0.copy(), on_ground=False)
    for _ in range(75):
        plant.step(first.u_rad_s, PLANT_DT)
    warm = mpc.solve(plant.x, ref.stacked(T, T, N))
    mpc.reset()
    cold = mpc.solve(plant.x, ref.stacked(T, T, N))
    assert warm.status is LeaderMpcStatus.SOLVED and cold.status is LeaderMpcStatus.SOLVED
    assert warm.iterations < cold.iterations
    assert warm.cost == pytest.approx(cold.cost, rel=1e-3)  # the same optimum


def test_forced_failure_falls_back_to_hover_without_a_plan():
    mpc = LeaderMpc(PAPER_QUAD, LeaderMpcConfig(max_iter=0))
    res = mpc.solve(_hover_state(), _const_ref((1.0, 0.0, 2.0)))
    assert res.status is LeaderMpcStatus.FAILED and res.fallback is Fallback.HOVER
    np.testing.assert_array_equal(res.u_rad_s, np.full(4, U_E))


def test_impossible_problem_falls_back_to_the_shifted_plan_then_hover():
    """Hard z >= 0 (ipopt) while diving at 30 m/s from 5 cm: infeasible -> named fallbacks."""
    mpc = LeaderMpc(PAPER_QUAD, LeaderMpcConfig(scheme=LeaderScheme.IPOPT, max_iter=30))
    ok = mpc.solve(_hover_state((0.0, 0.0, 1.0)), LineReference().stacked(0.0, T, N))
    assert ok.fallback is None
    diving = _hover_state((0.0, 0.0, 0.05))
    diving[8] = -30.0
    plan = ok.plan_u
    for k in range(1, N):
        bad = mpc.solve(diving, _const_ref((0.0, 0.0, 1.0)))
        assert bad.status in (LeaderMpcStatus.INFEASIBLE, LeaderMpcStatus.FAILED)
        assert bad.fallback is Fallback.SHIFTED_PLAN
        plan = np.vstack([plan[1:], plan[-1:]])
        np.testing.assert_array_equal(bad.plan_u, plan)
        np.testing.assert_array_equal(bad.u_rad_s, ok.plan_u[min(k, N - 1)])
    last = mpc.solve(diving, _const_ref((0.0, 0.0, 1.0)))
    assert last.fallback is Fallback.HOVER  # the shifted plan has run out


def test_compiled_and_vm_agree(rti):
    vm = LeaderMpc(PAPER_QUAD, LeaderMpcConfig(compile_c=False))
    assert not vm.compiled
    x0 = _hover_state((2.0, 0.0, 0.0))
    y_ref = LineReference().stacked(0.0, T, N)
    plan = np.full((N, 4), U_E) + np.linspace(-5.0, 5.0, 4 * N).reshape(N, 4)
    np.testing.assert_allclose(rti.predict(x0, plan), vm.predict(x0, plan), rtol=1e-12, atol=1e-12)
    ca, ga = rti.cost_gradient(x0, y_ref, plan)
    cb, gb = vm.cost_gradient(x0, y_ref, plan)
    assert ca == pytest.approx(cb, rel=1e-12)
    rti.reset()
    a, b = rti.solve(x0, y_ref), vm.solve(x0, y_ref)
    # Same QPs up to round-off; osqp solves them to eps 1e-4 (scaled), so plans agree loosely.
    np.testing.assert_allclose(a.plan_u, b.plan_u, atol=1.0)
    assert a.cost == pytest.approx(b.cost, rel=1e-2)


def test_bad_input_is_rejected_and_changes_nothing(rti):
    x0, y_ref = _hover_state(), _const_ref((0.0, 0.0, 2.0))
    for bad_x in (np.full(12, np.nan), np.zeros(11)):
        with pytest.raises(ValueError, match="x0"):
            rti.solve(bad_x, y_ref)
    bad_ref = y_ref.copy()
    bad_ref[3, 1] = np.inf
    with pytest.raises(ValueError, match="y_ref"):
        rti.solve(x0, bad_ref)
    with pytest.raises(ValueError, match="y_ref"):
        rti.solve(x0, y_ref[:-1])
    for bad in ({"sample_s": 0.0}, {"horizon": 0}, {"r_diag": (1e-5,) * 3}, {"q_diag": (-1.0,) * 6},
                {"rk4_substeps": 0}, {"max_iter": -1}, {"scheme": "ipopt"}):
        with pytest.raises(ValueError):
            LeaderMpcConfig(**bad)


def test_result_is_frozen(rti):
    rti.reset()
    res = rti.solve(_hover_state(), _const_ref((0.0, 0.0, 2.0)))
    assert isinstance(res, LeaderMpcResult)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.status = LeaderMpcStatus.FAILED  # type: ignore[misc]
    with pytest.raises(ValueError):
        res.u_rad_s[0] = 0.0
    assert res.plan_u.shape == (N, 4) and res.plan_x.shape == (N + 1, 12)
    assert res.iterations >= 1 and res.solver_time_s > 0.0 and np.isfinite(res.cost)


def test_time_to_track():
    t = np.arange(1, 6) * 1.0
    assert time_to_track(t, np.array([1.0, 0.05, 0.2, 0.05, 0.01]), 0.1) == 4.0
    assert time_to_track(t, np.full(5, 0.01), 0.1) == 1.0  # below from the first sample: its time
    assert time_to_track(t, np.full(5, 1.0), 0.1) is None


@pytest.mark.parametrize("name, reference, start_x_m", [("line", LineReference(), 2.0),
                                                         ("spiral", SpiralReference(), 4.0)])
def test_closed_loop_examples(name, reference, start_x_m):
    """Example One (27) and Two (28), 30 s on the paper-model plant at 250 Hz, u held for T."""
    rti = LeaderMpc(PAPER_QUAD)  # a fresh solver: the run is deterministic from here
    x0 = np.zeros(12)
    x0[0] = start_x_m  # on the ground, level, at rest
    run = run_closed_loop(rti, reference, x0, 30.0, plant_dt_s=PLANT_DT)
    assert run.error_m[-1] < 0.01, (name, run.error_m[-1])
    assert run.u_rad_s.min() >= 0.0 and run.u_rad_s.max() <= 600.0
    assert run.z_min_m >= -0.01
    assert run.fallbacks == 0
    assert run.cold == 0  # the warm-up (prepare) was the only cold solve
    assert run.time_to_track_s is not None and run.time_to_track_s < 10.0


def test_prepare_makes_the_first_solve_warm():
    mpc = LeaderMpc(PAPER_QUAD)
    x0, y_ref = _hover_state((2.0, 0.0, 0.0)), LineReference().stacked(0.0, T, N)
    warm_up = mpc.prepare(x0, y_ref)
    assert warm_up.cold and warm_up.iterations > 1 and warm_up.fallback is None
    first = mpc.solve(x0, y_ref)
    assert not first.cold and first.iterations == 1 and not first.reseeded
    np.testing.assert_allclose(first.plan_u, warm_up.plan_u, atol=0.5)  # the same sample, converged


@pytest.mark.parametrize("scheme", [LeaderScheme.RTI_DAQP, LeaderScheme.SQP_DAQP])
def test_a_yaw_turn_on_the_ground_needs_no_fallback(scheme):
    """The README's spiral (r = 6 m, yaw pi/2) from rest on the ground at its start: the
    vehicle bumps the ground while turning (the plant levels and stops it, the model does not
    know), the shifted plan is then worse than hover and is reseeded, never a cold restart.
    (osqp's ADMM does not converge on this ill-conditioned QP within its iterations: that is
    why daqp is the default.)"""
    mpc = LeaderMpc(PAPER_QUAD, LeaderMpcConfig(scheme=scheme))
    x0 = np.zeros(12)
    x0[0] = 6.0
    run = run_closed_loop(mpc, SpiralReference(radius_m=6.0), x0, 12.0, plant_dt_s=PLANT_DT)
    assert run.fallbacks == 0 and run.cold == 0
    assert run.error_m[-1] < 0.01
    assert np.degrees(mpc.tilt_max_rad) == pytest.approx(25.0)


def test_every_available_scheme_is_buildable():
    assert {LeaderScheme.RTI_DAQP, LeaderScheme.RTI_OSQP} <= set(available_schemes())
    for scheme in available_schemes():
        mpc = LeaderMpc(PAPER_QUAD, LeaderMpcConfig(scheme=scheme))
        res = mpc.solve(_hover_state(), _const_ref((0.5, 0.0, 2.0)))
        assert res.fallback is None and res.status is LeaderMpcStatus.SOLVED, scheme
