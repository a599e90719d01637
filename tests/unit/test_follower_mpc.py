"""The followers' upper-layer MPC (P2/P3) with the real osqp: constraints, predictions, fallbacks,
eq. (21), and closed loops of ideal double integrators."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.follower_mpc import (
    Discretisation,
    FollowerFallback,
    FollowerFormulation,
    FollowerMpc,
    FollowerMpcConfig,
    FollowerMpcStatus,
    InfoPattern,
    NeighbourData,
    NeighbourPrediction,
    QpBackend,
    SeparationConfig,
    assumed_trajectory,
    attitude_setpoint_from_u_tr,
    leader_translational_plan,
    transition_matrices,
)
from gcs.control.formation import Formation, paper_formation, v_formation
from gcs.control.references import LineReference
from vehicles.frames import quat_to_euler
from vehicles.params import PAPER_QUAD
from vehicles.translational import accel_from_attitude_thrust, feasible_accel_box

BOX = feasible_accel_box(PAPER_QUAD)
T = 0.3


def _cfg(**kw) -> FollowerMpcConfig:
    """The paper's formulation (the double integrator is the model these tests check against)."""
    kw.setdefault("formulation", FollowerFormulation.PAPER)
    return FollowerMpcConfig(**kw)


def _nd(sysid: int, x, plan, t_s: float = 0.0) -> NeighbourData:
    return NeighbourData(sysid, np.asarray(x, float), np.asarray(plan, float), t_s)


def simulate(formation: Formation, info: InfoPattern, prediction=NeighbourPrediction.ZERO_INPUT,
             duration_s: float = 30.0, leader_start=None, followers_start=None, warm_start: bool = True,
             discretisation=Discretisation.ZERO_ORDER_HOLD, backend=QpBackend.DAQP):
    """Synchronous loop of ideal double integrators (exact ZOH at T): every agent solves at k
    with what its neighbours published at k-1. The leader either rides line (27) exactly
    (``leader_start=None``, zero plan) or is itself a double integrator starting at rest at
    ``leader_start`` and tracking the line with the same MPC (so its plan is not zero).
    Returns (t_s, {follower: error_m per step}, total osqp iterations)."""
    ref = LineReference()
    a, b = transition_matrices(T, Discretisation.ZERO_ORDER_HOLD)  # the "real" vehicles
    cfg = _cfg(info=info, prediction=prediction, warm_start=warm_start,
                            discretisation=discretisation, formulation=FollowerFormulation.PAPER, backend=backend)
    mpcs = {i: FollowerMpc(PAPER_QUAD, formation.offsets(i), cfg) for i in formation.followers}
    x = {i: np.r_[followers_start[i] if followers_start else formation.slot(i) + [0.5, -0.5, -1.0], np.zeros(3)]
         for i in formation.followers}
    n = cfg.horizon
    lead_mpc = None
    if leader_start is None:
        x[1] = np.r_[ref.sample(0.0).p_enu_m, ref.sample(0.0).v_enu_m_s]
    else:
        lead_mpc = FollowerMpc(PAPER_QUAD, {200: np.zeros(3)},
                               _cfg(info=InfoPattern.FULL, formulation=FollowerFormulation.PAPER,
                                                 separation=SeparationConfig(enabled=False)))
        x[1] = np.r_[np.asarray(leader_start, float), np.zeros(3)]
    plans = {i: np.zeros((n, 3)) for i in x}
    published = {i: NeighbourData.publish(i, x[i], plans[i], -T, info) for i in x}
    steps = int(round(duration_s / T))
    errors = {i: np.zeros(steps + 1) for i in formation.followers}
    iterations = 0
    for k in range(steps + 1):
        t = k * T
        for i in formation.followers:
            errors[i][k] = np.linalg.norm(x[i][:3] - x[1][:3] - formation.slot(i))
        if k == steps:
            break
        if lead_mpc is not None:
            s = ref.sample(t - T)
            virtual = {200: NeighbourData(200, np.r_[s.p_enu_m, s.v_enu_m_s], np.zeros((n, 3)), t - T)}
            plans[1] = lead_mpc.solve(x[1], virtual).plan
        for i, mpc in mpcs.items():
            res = mpc.solve(x[i], published)
            assert res.status.usable and res.fallback is FollowerFallback.NONE
            iterations += res.iterations
            plans[i] = res.plan
        published = {i: NeighbourData.publish(i, x[i], plans[i], t, info) for i in x}
        for i in x:
            if i == 1 and lead_mpc is None:
                s = ref.sample(t + T)
                x[1] = np.r_[s.p_enu_m, s.v_enu_m_s]
            else:
                x[i] = a @ x[i] + b @ plans[i][0]
    return T * np.arange(steps + 1), errors, iterations


def time_to_formation(t_s: np.ndarray, err_m: np.ndarray, threshold_m: float = 0.1) -> float | None:
    """docs/metrics.md: the first time after which the error stays below the threshold."""
    above = np.nonzero(err_m >= threshold_m)[0]
    if above.size == 0:
        return float(t_s[0])
    return None if above[-1] == err_m.size - 1 else float(t_s[above[-1] + 1])


EXAMPLE_ONE_START = {2: np.array([1.0, 0.0, 0.0]), 3: np.array([3.0, 0.0, 0.0])}


# --- closed loops ---------------------------------------------------------------------------
@pytest.mark.parametrize("info, prediction", [
    (InfoPattern.FULL, NeighbourPrediction.CONSTANT_INPUT),
    (InfoPattern.LIMITED, NeighbourPrediction.CONSTANT_INPUT),
    (InfoPattern.LIMITED, NeighbourPrediction.ZERO_INPUT),
])
@pytest.mark.parametrize("leader_start", [None, (2.0, 0.0, 0.0)], ids=["leader-on-line", "leader-from-rest"])
def test_example_one_reaches_formation(info, prediction, leader_start) -> None:
    t, errors, _ = simulate(paper_formation(), info, prediction, leader_start=leader_start,
                            followers_start=EXAMPLE_ONE_START)
    for i, e in errors.items():
        assert e[-1] < 0.05, f"follower {i}: final formation error {e[-1]:.3f} m"
        assert time_to_formation(t, e) is not None


@pytest.mark.parametrize("info", list(InfoPattern))
def test_v_formation_with_follower_follower_edges_converges(info) -> None:
    # P3 with the default ZERO_INPUT prediction (CONSTANT_INPUT oscillates on these mutual edges).
    t, errors, _ = simulate(v_formation(10), info, NeighbourPrediction.ZERO_INPUT, duration_s=45.0)
    worst = max(e[-1] for e in errors.values())
    assert worst < 0.05, f"worst final formation error {worst:.3f} m"


def test_warm_start_saves_iterations() -> None:
    _, _, warm = simulate(paper_formation(), InfoPattern.FULL, leader_start=(2, 0, 0),
                          followers_start=EXAMPLE_ONE_START, duration_s=15.0, warm_start=True)
    _, _, cold = simulate(paper_formation(), InfoPattern.FULL, leader_start=(2, 0, 0),
                          followers_start=EXAMPLE_ONE_START, duration_s=15.0, warm_start=False)
    assert warm < cold, (warm, cold)


# --- constraints ----------------------------------------------------------------------------
def _z_reachable(x0: np.ndarray, n: int) -> np.ndarray:
    a, b = transition_matrices(T, Discretisation.ZERO_ORDER_HOLD)
    out, x = [], x0.copy()
    for _ in range(n):
        x = a @ x + b @ np.array([0.0, 0.0, BOX.up_max_m_s2])
        out.append(x[2])
    return np.array(out)


@pytest.mark.parametrize("info", list(InfoPattern))
def test_constraints_hold_on_random_problems(info) -> None:
    rng = np.random.default_rng(7)
    mpc = FollowerMpc(PAPER_QUAD, {1: [2, 0, 2], 3: [4, 0, -3]}, _cfg(info=info))
    for _ in range(200):
        x0 = np.r_[rng.uniform(-5, 5, 2), rng.uniform(0, 4), rng.uniform(-2, 2, 3)]
        nbs = {j: _nd(j, np.r_[rng.uniform(-8, 8, 3), rng.uniform(-2, 2, 3)],
                      rng.uniform(BOX.lower, BOX.upper, (10, 3)))
               for j in (1, 3)}
        res = mpc.solve(x0, nbs)
        assert res.status is FollowerMpcStatus.SOLVED and res.fallback is FollowerFallback.NONE
        assert np.all(res.plan >= BOX.lower - 1e-12) and np.all(res.plan <= BOX.upper + 1e-12)
        np.testing.assert_array_equal(res.u_tr, res.plan[0])
        z_bound = np.minimum(0.0, _z_reachable(x0, 10) - 0.01)
        assert np.all(res.x_pred[1:, 2] >= z_bound - 1e-3), (x0, res.x_pred[:, 2])
        np.testing.assert_allclose(res.x_pred[0], x0)


def test_ground_start_and_falling_below_ground_stay_feasible() -> None:
    mpc = FollowerMpc(PAPER_QUAD, {1: [0, 0, -3]}, _cfg())  # a target under ground
    leader = {1: _nd(1, np.zeros(6), np.zeros((10, 3)))}
    on_ground = mpc.solve(np.zeros(6), leader)
    assert on_ground.status is FollowerMpcStatus.SOLVED
    assert np.all(on_ground.x_pred[:, 2] >= -1e-3)
    falling = mpc.solve(np.array([0, 0, -0.2, 0, 0, -3.0]), leader)  # below ground, still sinking
    assert falling.status is FollowerMpcStatus.SOLVED and falling.fallback is FollowerFallback.NONE
    np.testing.assert_allclose(falling.plan[:, 2], BOX.up_max_m_s2, atol=1e-3)  # climbs as hard as it can


# --- the state set X_tr: a box on the predicted velocities ------------------------------------
V_XY, V_Z = _cfg().v_xy_max_m_s, _cfg().v_z_max_m_s
V_MAX = np.array([V_XY, V_XY, V_Z])


@pytest.mark.parametrize("info", list(InfoPattern))
def test_velocity_bound_holds_on_random_problems(info) -> None:
    rng = np.random.default_rng(11)
    mpc = FollowerMpc(PAPER_QUAD, {1: [2, 0, 2], 3: [4, 0, -3]}, _cfg(info=info))
    fastest = np.zeros(3)
    for _ in range(200):
        x0 = np.r_[rng.uniform(-30, 30, 2), rng.uniform(0, 20), rng.uniform(-V_MAX, V_MAX)]  # inside X_tr
        nbs = {j: _nd(j, np.r_[rng.uniform(-30, 30, 2), rng.uniform(0, 20), rng.uniform(-2, 2, 3)],
                      rng.uniform(BOX.lower, BOX.upper, (10, 3)))
               for j in (1, 3)}
        res = mpc.solve(x0, nbs)
        assert res.status is FollowerMpcStatus.SOLVED and res.fallback is FollowerFallback.NONE
        v = np.abs(res.x_pred[1:, 3:6])
        assert np.all(v <= V_MAX + 1e-3), (x0, v.max(axis=0))
        assert np.all(res.plan >= BOX.lower - 1e-12) and np.all(res.plan <= BOX.upper + 1e-12)
        fastest = np.maximum(fastest, v.max(axis=0))
    np.testing.assert_allclose(fastest, V_MAX, atol=1e-3)  # the targets are far: the bound is reached


@pytest.mark.parametrize("v0", [[10.0, 0.0, 0.0], [-7.0, 8.0, -3.0], [0.0, 0.0, 4.0]])
def test_start_above_the_bound_is_feasible_and_brakes(v0) -> None:
    mpc = FollowerMpc(PAPER_QUAD, {1: [2, 0, 2]}, _cfg())
    v0 = np.asarray(v0)
    target = 40.0 * np.sign(v0)  # ahead: the cost alone would keep going
    leader = {1: _nd(1, np.r_[target[:2] - [2, 0], 20.0 + target[2] - 2, 0, 0, 0], np.zeros((10, 3)))}
    res = mpc.solve(np.r_[0.0, 0.0, 20.0, v0], leader)
    assert res.status is FollowerMpcStatus.SOLVED and res.fallback is FollowerFallback.NONE
    speed = np.abs(res.x_pred[:, 3:6])
    h = np.arange(11)[:, None]
    brake = np.where(v0 > 0, -BOX.lower, BOX.upper)  # the box's deceleration on each axis
    reachable = np.maximum(V_MAX, np.abs(v0) - h * T * brake + 1e-3)
    assert np.all(speed <= reachable + 1e-3), speed
    fast = np.abs(v0) > V_MAX
    assert np.all(np.sign(res.u_tr[fast]) == -np.sign(v0[fast]))  # decelerates now
    # Closed loop of the ideal double integrator: braking at the box until below the bound.
    a, b = transition_matrices(T, Discretisation.ZERO_ORDER_HOLD)
    x = np.r_[0.0, 0.0, 20.0, v0]
    for k in range(1, 16):
        x = a @ x + b @ mpc.solve(x, leader).u_tr
        # each step re-widens from the measured speed by the 1 mm/s margin
        assert np.all(np.abs(x[3:6]) <= np.maximum(V_MAX, np.abs(v0) - k * T * brake + k * 1e-3) + 1e-3), (k, x)
    assert np.all(np.abs(x[3:6]) <= V_MAX + 1e-3)


def _far_start_loop(cfg: FollowerMpcConfig, start) -> tuple[np.ndarray, np.ndarray]:
    a, b = transition_matrices(T, Discretisation.ZERO_ORDER_HOLD)
    mpc = FollowerMpc(PAPER_QUAD, {1: [0.0, 0.0, 2.0]}, cfg)
    leader = {1: _nd(1, np.zeros(6), np.zeros((10, 3)))}  # hovering at the origin
    xs = [np.r_[start, 0.0, 0.0, 0.0]]
    for _ in range(150):
        res = mpc.solve(xs[-1], leader)
        assert res.status.usable and res.fallback is FollowerFallback.NONE
        xs.append(a @ xs[-1] + b @ res.u_tr)
    xs = np.array(xs)
    return xs, np.linalg.norm(xs[:, :3] - [0.0, 0.0, 2.0], axis=1)


def test_large_offset_converges_within_the_bound() -> None:
    start = [30.0, -20.0, 12.0]
    xs, err = _far_start_loop(_cfg(), start)
    assert np.all(np.abs(xs[:, 3:6]) <= V_MAX + 1e-3), np.abs(xs[:, 3:6]).max(axis=0)
    assert xs[:, 0].min() > -0.5 and xs[:, 1].max() < 0.5 and xs[:, 2].min() > 1.5  # little overshoot
    assert err[-1] < 1e-3
    assert time_to_formation(T * np.arange(err.size), err) is not None
    # Without X_tr the same start reaches ~8 m/s and overshoots by metres: what the bound prevents.
    free, _ = _far_start_loop(_cfg(v_xy_max_m_s=math.inf, v_z_max_m_s=math.inf), start)
    assert np.abs(free[:, 3]).max() > 2.0 * V_XY and free[:, 0].min() < -2.0


def test_speed_bounds_are_validated() -> None:
    for bad in (0.0, -1.0, math.nan, True, "3"):
        for name in ("v_xy_max_m_s", "v_z_max_m_s"):
            with pytest.raises(ValueError, match=name):
                _cfg(**{name: bad})
    assert _cfg(v_xy_max_m_s=math.inf).v_xy_max_m_s == math.inf  # inf drops the bound


# --- neighbour predictions, eq. (16)-(17) ---------------------------------------------------
X_J = np.array([1.0, 2.0, 3.0, 0.5, -0.5, 0.1])
PLAN_J = np.array([[0.1 * h, -0.05 * h, 0.2 - 0.03 * h] for h in range(10)])


def _rollout(x0, inputs, disc):
    a, b = transition_matrices(T, disc)
    out = [np.asarray(x0, float)]
    for u in inputs:
        out.append(a @ out[-1] + b @ u)
    return np.array(out)


@pytest.mark.parametrize("disc", list(Discretisation))
def test_full_prediction_is_eq_16_17(disc) -> None:
    cfg = _cfg(info=InfoPattern.FULL, discretisation=disc)
    a, b = transition_matrices(T, disc)
    start = a @ X_J + b @ PLAN_J[0]  # g(x_j(k-1), u_j*(k-1)), errata 4
    inputs = [PLAN_J[h + 1] for h in range(9)] + [PLAN_J[9]]  # h = 0..N-2 shifted, last repeated
    np.testing.assert_allclose(assumed_trajectory(_nd(1, X_J, PLAN_J), cfg), _rollout(start, inputs, disc))


def test_full_prediction_by_hand_zoh() -> None:
    cfg = _cfg(info=InfoPattern.FULL, horizon=2, sample_s=0.5)
    traj = assumed_trajectory(_nd(1, [0, 0, 0, 1, 0, 0], [[2, 0, 0], [4, 0, 0]]), cfg)
    # start: p = 0 + 0.5*1 + 0.125*2 = 0.75, v = 1 + 0.5*2 = 2; then u = 4 (the shifted plan),
    # then u = 4 again (its last stage repeated): p += 0.5 v + 0.125*4, v += 2.
    np.testing.assert_allclose(traj[:, 0], [0.75, 0.75 + 1.0 + 0.5, 2.25 + 2.0 + 0.5])
    np.testing.assert_allclose(traj[:, 3], [2.0, 4.0, 6.0])


@pytest.mark.parametrize("prediction", list(NeighbourPrediction))
def test_limited_predictions(prediction) -> None:
    cfg = _cfg(info=InfoPattern.LIMITED, prediction=prediction)
    disc = Discretisation.ZERO_ORDER_HOLD
    a, b = transition_matrices(T, disc)
    start = a @ X_J + b @ PLAN_J[0]
    later = PLAN_J[0] if prediction is NeighbourPrediction.CONSTANT_INPUT else np.zeros(3)
    expected = _rollout(start, [later] * 10, disc)
    np.testing.assert_allclose(assumed_trajectory(_nd(1, X_J, PLAN_J[:1]), cfg), expected)
    np.testing.assert_allclose(assumed_trajectory(_nd(1, X_J, PLAN_J[0]), cfg), expected)  # (3,) form


def test_prediction_age_follows_stamps() -> None:
    cfg = _cfg(info=InfoPattern.FULL)
    data = _nd(1, X_J, PLAN_J)
    np.testing.assert_allclose(assumed_trajectory(data, cfg, age_steps=0)[0], X_J)
    two = assumed_trajectory(data, cfg, age_steps=2)
    np.testing.assert_allclose(two[0], _rollout(X_J, PLAN_J[:2], Discretisation.ZERO_ORDER_HOLD)[2])


def test_solve_with_stamps_matches_the_one_sample_default() -> None:
    cfg = _cfg(info=InfoPattern.FULL)
    data = {1: _nd(1, X_J, 0.5 * PLAN_J, t_s=6.0)}
    x0 = np.array([0.0, 1.0, 2.0, 0.0, 0.0, 0.0])
    default = FollowerMpc(PAPER_QUAD, {1: [2, 0, 2]}, cfg).solve(x0, data)
    stamped = FollowerMpc(PAPER_QUAD, {1: [2, 0, 2]}, cfg).solve(x0, data, now_s=6.0 + T)
    np.testing.assert_allclose(stamped.plan, default.plan, atol=1e-9)
    fresh = FollowerMpc(PAPER_QUAD, {1: [2, 0, 2]}, cfg).solve(x0, data, now_s=6.0)
    assert np.abs(fresh.plan - default.plan).max() > 1e-3  # age 0: the data is used as it is


@pytest.mark.parametrize("info", list(InfoPattern))
def test_solve_uses_the_assumed_trajectory(info) -> None:
    """With almost free inputs, a follower starting on its target copies the assumed inputs."""
    cfg = _cfg(info=info, r=1e-7, prediction=NeighbourPrediction.CONSTANT_INPUT)
    d = np.array([1.0, -2.0, 3.0])
    data = _nd(1, X_J, 0.5 * PLAN_J)
    traj = assumed_trajectory(data, cfg)
    res = FollowerMpc(PAPER_QUAD, {1: d}, cfg).solve(np.r_[traj[0, :3] + d, traj[0, 3:]], {1: data})
    np.testing.assert_allclose(res.x_pred[:, :3], traj[:, :3] + d, atol=1e-3)


# --- fallbacks and bad input ----------------------------------------------------------------
def test_failed_solve_falls_back_to_shifted_plan_then_hover() -> None:
    mpc = FollowerMpc(PAPER_QUAD, {1: [2, 0, 2]}, _cfg())
    leader = {1: _nd(1, np.zeros(6), np.zeros((10, 3)))}
    good = mpc.solve(np.array([1.0, 0, 0, 0, 0, 0]), leader)
    assert good.fallback is FollowerFallback.NONE
    mpc.set_iteration_limit(1)  # a real osqp run that cannot converge
    for k in range(1, 10):
        bad = mpc.solve(np.array([1.0 + 0.1 * k, 0.3, 0, 0.5, 0, 0]), leader)
        assert bad.status is FollowerMpcStatus.MAX_ITER_REACHED
        assert bad.fallback is FollowerFallback.SHIFTED_PLAN
        np.testing.assert_allclose(bad.u_tr, good.plan[k])
    last = mpc.solve(np.array([2.0, 0.3, 0, 0.5, 0, 0]), leader)
    assert last.fallback is FollowerFallback.HOVER and np.all(last.plan == 0.0)
    fresh = FollowerMpc(PAPER_QUAD, {1: [2, 0, 2]}, _cfg(max_iter=1))
    assert fresh.solve(np.array([1.0, 0, 0, 0, 0, 0]), leader).fallback is FollowerFallback.HOVER


def test_missing_neighbour_and_bad_state_raise() -> None:
    mpc = FollowerMpc(PAPER_QUAD, {1: [2, 0, 2], 3: [4, 0, 0]}, _cfg())
    with pytest.raises(ValueError, match="neighbour 3"):
        mpc.solve(np.zeros(6), {1: _nd(1, np.zeros(6), np.zeros((10, 3)))})
    with pytest.raises(ValueError, match="x_tr"):
        mpc.solve(np.array([0, 0, math.nan, 0, 0, 0]), {})
    with pytest.raises(ValueError, match="u_plan"):
        _nd(1, np.zeros(6), np.zeros((10, 2)))
    with pytest.raises(ValueError, match="x_tr"):
        _nd(1, np.zeros(5), np.zeros((10, 3)))


def test_set_offsets_validates_and_matches_a_fresh_build() -> None:
    cfg = _cfg(separation=SeparationConfig(enabled=False))  # its linearisation depends on the last plan
    nbs = {1: _nd(1, [0, 0, 1, 0.2, 0, 0], np.full((10, 3), 0.1)), 3: _nd(3, [4, 1, 3, 0, 0.1, 0], np.zeros((10, 3)))}
    x0 = np.array([1.0, 0.5, 0.5, 0.0, 0.0, 0.0])
    mpc = FollowerMpc(PAPER_QUAD, {1: [2, 0, 2]}, cfg)
    before = mpc.solve(x0, nbs)
    for bad in ({}, {1: [0, math.inf, 0]}, {0: [0, 0, 1]}, {1: [1, 2]}):
        with pytest.raises(ValueError):
            mpc.set_offsets(bad)
        np.testing.assert_array_equal(list(mpc.offsets), [1])
    np.testing.assert_allclose(mpc.solve(x0, nbs).plan, before.plan, atol=1e-3)  # osqp eps
    new = {1: [2, 0, 2], 3: [-2, -1, -1]}
    mpc.set_offsets(new)
    fresh = FollowerMpc(PAPER_QUAD, new, cfg).solve(x0, nbs)
    np.testing.assert_allclose(mpc.solve(x0, nbs).plan, fresh.plan, atol=1e-3)


def test_config_is_validated() -> None:
    for bad in (dict(horizon=0), dict(sample_s=0.0), dict(r=0.0), dict(q=math.nan), dict(info="full")):
        with pytest.raises(ValueError):
            FollowerMpcConfig(**bad)


# --- eq. (21) and the leader's plan ---------------------------------------------------------
def test_eq21_inverts_eq5_both_ways() -> None:
    rng = np.random.default_rng(3)
    for _ in range(500):
        u = rng.uniform(BOX.lower, BOX.upper)
        yaw = rng.uniform(-math.pi, math.pi)
        thrust, q, euler = attitude_setpoint_from_u_tr(u, yaw, PAPER_QUAD)
        np.testing.assert_allclose(accel_from_attitude_thrust(*euler, thrust, PAPER_QUAD), u, atol=1e-10)
        np.testing.assert_allclose(quat_to_euler(q), euler, atol=1e-9)
        assert thrust <= PAPER_QUAD.thrust_max_n
    for _ in range(500):
        roll, pitch = rng.uniform(-0.6, 0.6, 2)
        yaw, thrust = rng.uniform(-math.pi, math.pi), rng.uniform(5.0, 20.0)
        u = accel_from_attitude_thrust(roll, pitch, yaw, thrust, PAPER_QUAD)
        f2, _, e2 = attitude_setpoint_from_u_tr(u, yaw, PAPER_QUAD)
        np.testing.assert_allclose([f2, e2[0], e2[1]], [thrust, roll, pitch], atol=1e-9)


def test_leader_translational_plan_uses_eq5() -> None:
    n = 4
    plan_x = np.zeros((n + 1, 12))
    plan_x[:, 0:3] = [1.0, 2.0, 3.0]
    plan_x[:, 6:9] = [0.2, 0.0, -0.1]
    plan_x[:, 4] = np.linspace(0.0, 0.2, n + 1)  # pitch
    plan_u = np.full((n, 4), PAPER_QUAD.hover_omega_rad_s)
    x_tr, u_tr = leader_translational_plan(plan_x, plan_u, PAPER_QUAD)
    np.testing.assert_allclose(x_tr, [1, 2, 3, 0.2, 0.0, -0.1])
    np.testing.assert_allclose(u_tr[0], [0.0, 0.0, 0.0], atol=1e-12)  # level, hover thrust
    hover_thrust = PAPER_QUAD.mass_kg * PAPER_QUAD.g_m_s2
    np.testing.assert_allclose(u_tr[2], accel_from_attitude_thrust(0.0, 0.1, 0.0, hover_thrust, PAPER_QUAD))
    assert u_tr[2][0] > 0.0  # positive pitch accelerates toward +x
    with pytest.raises(ValueError, match="plan_x"):
        leader_translational_plan(plan_x[:-1], plan_u, PAPER_QUAD)
