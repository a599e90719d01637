"""The onboard attitude MPC (P4): model, constraints, warm start, fallbacks, closed loops.

Closed loops run the real plant (vehicles.plant.Plant, 250 Hz RK4) with the MPC output held
between MPC samples. Settling is measured in simulated time, so it is deterministic.
"""

import math

import numpy as np
import pytest

from vehicles import frames
from vehicles.attitude_mpc import AttitudeMpc, AttitudeMpcConfig, AttitudeMpcFallback, AttitudeMpcStatus
from vehicles.dynamics import DynamicsModel, gyro_omega, mixer_matrix
from vehicles.params import PAPER_QUAD as P
from vehicles.plant import Plant

PHYS_DT_S = 0.004
HOVER_F_N = P.mass_kg * P.g_m_s2
SETTLE_TOL_DEG = 0.5
SETTLE_BOUND_S = 1.0  # default preset: measured 0.41-0.54 s for the 10 deg steps below


def closed_loop(model, cfg, ref_deg, duration_s=2.0, w0=(0.0, 0.0, 0.0)):
    """Fly an attitude step; returns (t, euler, rotor speeds, v_enu, results)."""
    plant = Plant.at_rest(P, model, (0.0, 0.0, 50.0), 0.0)
    if model is DynamicsModel.RIGID_BODY:
        plant.x[13:17] = P.hover_omega_rad_s
        plant.x[10:13] = w0
    else:
        plant.x[9:12] = w0
    mpc = AttitudeMpc(P, cfg)
    ref = np.radians(ref_deg)
    hold = cfg.hold_steps(PHYS_DT_S)
    omega = np.full(4, P.hover_omega_rad_s)
    t, eul, rot, vel, results = [], [], [], [], []
    for k in range(int(round(duration_s / PHYS_DT_S))):
        if k % hold == 0:
            v = plant.view()
            e = v.euler_rad
            if model is DynamicsModel.PAPER:
                rates = plant.x[9:12]  # the paper model's rates are Euler rates
            else:
                rates = frames.body_rates_to_euler_rates(e[0], e[1], v.w_flu_rad_s)
            res = mpc.solve(e, rates, ref, HOVER_F_N, gyro_omega(plant.rotor_rad_s))
            results.append(res)
            omega = res.omega_cmd_rad_s
        plant.step(omega, PHYS_DT_S)
        v = plant.view()
        t.append((k + 1) * PHYS_DT_S)
        eul.append(v.euler_rad)
        rot.append(plant.rotor_rad_s)
        vel.append(v.v_enu_m_s)
    return np.array(t), np.array(eul), np.array(rot), np.array(vel), results


def settling_time_s(t, eul, ref_deg, tol_deg=SETTLE_TOL_DEG):
    err = np.degrees(eul) - np.asarray(ref_deg)
    err[:, 2] = (err[:, 2] + 180.0) % 360.0 - 180.0
    outside = np.flatnonzero(np.abs(err).max(axis=1) > tol_deg)
    if len(outside) == 0:
        return 0.0
    return math.inf if outside[-1] + 1 >= len(t) else float(t[outside[-1] + 1])


# --- the model and the QP -----------------------------------------------------------------

def test_hover_equilibrium_gives_zero_torque_and_hover_rotors():
    res = AttitudeMpc(P).solve([0, 0, 0], [0, 0, 0], [0, 0, 0], HOVER_F_N, 0.0)
    assert res.status is AttitudeMpcStatus.SOLVED and res.fallback is None
    assert np.allclose(res.tau_flu_nm, 0.0, atol=1e-7)
    assert np.allclose(res.omega_cmd_rad_s, P.hover_omega_rad_s, atol=1e-3)  # u_e = 557.14
    assert res.thrust_n == pytest.approx(HOVER_F_N) and not res.thrust_clipped


def test_torques_point_toward_the_reference():
    mpc = AttitudeMpc(P)
    for axis in range(3):
        ref = np.zeros(3)
        ref[axis] = 0.2
        tau = mpc.solve([0, 0, 0], [0, 0, 0], ref, HOVER_F_N, 0.0).tau_flu_nm
        assert tau[axis] > 1e-3 and np.all(np.abs(np.delete(tau, axis)) < 1e-3 * abs(tau[axis]) + 1e-9)


def test_yaw_error_is_wrapped():
    mpc = AttitudeMpc(P)
    across = mpc.solve([0, 0, 3.1], [0, 0, 0], [0, 0, -3.1], HOVER_F_N, 0.0).tau_flu_nm
    mpc.reset()
    near = mpc.solve([0, 0, 0.0], [0, 0, 0], [0, 0, 2 * math.pi - 6.2], HOVER_F_N, 0.0).tau_flu_nm
    assert across[2] > 0.0  # -3.1 is 0.083 rad counter-clockwise of 3.1, not 6.2 clockwise
    assert across[2] == pytest.approx(near[2], rel=1e-3)


@pytest.mark.parametrize("seed", range(3))
def test_rotor_limits_hold_on_random_feasible_problems(seed):
    rng = np.random.default_rng(seed)
    mpc = AttitudeMpc(P)
    minv = np.linalg.inv(mixer_matrix(P))
    lo2, hi2 = P.omega_min_rad_s**2, P.omega_max_rad_s**2
    for _ in range(60):
        thrust = rng.uniform(0.2, 1.1) * P.thrust_max_n  # some beyond what the rotors can give
        res = mpc.solve(rng.uniform(-0.5, 0.5, 3), rng.uniform(-3, 3, 3),
                        np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(-math.pi, math.pi)],
                        thrust, rng.uniform(-100, 100))
        assert res.status is AttitudeMpcStatus.SOLVED, res
        assert np.all(res.omega_cmd_rad_s >= P.omega_min_rad_s)
        assert np.all(res.omega_cmd_rad_s <= P.omega_max_rad_s)
        # The QP itself respects the limits (not just the final clip), to solver tolerance.
        sq = minv @ np.r_[res.thrust_n, res.tau_flu_nm]
        assert np.all(sq >= lo2 - 1e-3 * hi2) and np.all(sq <= hi2 + 1e-3 * hi2)
        assert res.thrust_clipped == (res.thrust_n != thrust)
        assert res.thrust_n <= 0.97 * P.thrust_max_n + 1e-9


def test_infeasible_thrust_is_clipped_and_reported():
    mpc = AttitudeMpc(P)
    high = mpc.solve([0, 0, 0], [0, 0, 0], [0.1, 0, 0], 2.0 * P.thrust_max_n, 0.0)
    low = mpc.solve([0, 0, 0], [0, 0, 0], [0.1, 0, 0], -1.0, 0.0)
    for res in (high, low):
        assert res.thrust_clipped and res.status is AttitudeMpcStatus.SOLVED
        assert abs(res.tau_flu_nm[0]) > 1e-4  # torque authority was left
    assert high.thrust_n == pytest.approx(0.97 * P.thrust_max_n)
    assert low.thrust_n == pytest.approx(0.03 * P.thrust_max_n)


def test_warm_start_needs_fewer_iterations_than_cold():
    _, eul, _, _, results = closed_loop(DynamicsModel.PAPER, AttitudeMpcConfig(), (10, -5, 20), 0.8)
    # Replay the same sequence of problems: once warm-started, once cold each time.
    plant = Plant.at_rest(P, DynamicsModel.PAPER, (0, 0, 50.0), 0.0)
    cfg = AttitudeMpcConfig()
    warm, cold = AttitudeMpc(P, cfg), AttitudeMpc(P, cfg)
    ref = np.radians((10, -5, 20))
    it_warm = it_cold = 0
    hold = cfg.hold_steps(PHYS_DT_S)
    for _ in range(len(results)):
        e, rates = plant.x[3:6].copy(), plant.x[9:12].copy()
        rw = warm.solve(e, rates, ref, HOVER_F_N, 0.0)
        cold.reset()
        rc = cold.solve(e, rates, ref, HOVER_F_N, 0.0)
        it_warm, it_cold = it_warm + rw.iterations, it_cold + rc.iterations
        assert np.allclose(rw.tau_flu_nm, rc.tau_flu_nm, atol=2e-3)
        for _ in range(hold):
            plant.step(rw.omega_cmd_rad_s, PHYS_DT_S)
    assert it_warm < it_cold


def test_failed_solve_applies_the_shifted_plan_then_zero_torque():
    cfg = AttitudeMpcConfig(max_iter=30)  # enough for a mild step, not for a violent state
    mpc = AttitudeMpc(P, cfg)
    ok = mpc.solve([0, 0, 0], [0, 0, 0], [0.17, 0, 0], HOVER_F_N, 0.0)
    assert ok.status is AttitudeMpcStatus.SOLVED and ok.tau_flu_nm[0] > 0.0
    hard = ([0.5, -0.5, 0.0], [8.0, -8.0, 3.0], [-0.5, 0.5, 2.0], 15.4, 40.0)
    first = mpc.solve(*hard)
    assert first.status is AttitudeMpcStatus.FAILED
    assert first.fallback is AttitudeMpcFallback.SHIFTED_PLAN and first.fallback == "shifted-plan"
    assert 0.0 < first.tau_flu_nm[0] < ok.tau_flu_nm[0]  # stage 1 of the solved plan
    fallbacks = [mpc.solve(*hard).fallback for _ in range(cfg.horizon)]
    assert fallbacks[-1] is AttitudeMpcFallback.ZERO_TORQUE
    assert set(fallbacks) <= {AttitudeMpcFallback.SHIFTED_PLAN, AttitudeMpcFallback.ZERO_TORQUE}
    last = mpc.solve(*hard)
    assert np.all(last.tau_flu_nm == 0.0)
    assert np.all((last.omega_cmd_rad_s >= 0.0) & (last.omega_cmd_rad_s <= P.omega_max_rad_s))


def test_non_converging_settings_fall_back_to_zero_torque_without_a_plan():
    res = AttitudeMpc(P, AttitudeMpcConfig(max_iter=1)).solve([0, 0, 0], [0, 0, 0], [0.3, 0, 0], HOVER_F_N, 0.0)
    assert res.status is AttitudeMpcStatus.FAILED and res.fallback is AttitudeMpcFallback.ZERO_TORQUE
    assert np.allclose(res.omega_cmd_rad_s, P.hover_omega_rad_s)


@pytest.mark.parametrize("bad", [
    dict(euler_rad=[0, math.nan, 0]), dict(rates_rad_s=[0, 0, math.inf]), dict(euler_ref_rad=[0, 0]),
    dict(thrust_ref_n=math.nan), dict(omega_net_rad_s=math.inf), dict(euler_rad="abc"),
])
def test_non_finite_or_malformed_input_is_rejected(bad):
    args = dict(euler_rad=[0, 0, 0], rates_rad_s=[0, 0, 0], euler_ref_rad=[0, 0, 0],
                thrust_ref_n=HOVER_F_N, omega_net_rad_s=0.0)
    args.update(bad)
    with pytest.raises(ValueError, match="AttitudeMpc.solve"):
        AttitudeMpc(P).solve(**args)


@pytest.mark.parametrize("bad", [dict(sample_s=0.01), dict(sample_s=-0.04), dict(horizon=0),
                                 dict(r_torque=(1.0, 0.0, 1.0)), dict(q_angle=(1.0, -1.0, 1.0)),
                                 dict(thrust_headroom=0.6), dict(max_iter=0), dict(schedule_tol=-1.0)])
def test_config_is_validated(bad):
    with pytest.raises(ValueError, match="AttitudeMpcConfig"):
        AttitudeMpcConfig(**bad)


def test_presets():
    paper = AttitudeMpcConfig.paper()
    assert (paper.sample_s, paper.horizon, paper.r_torque, paper.q_rate) == (0.1, 3, (1.0,) * 3, (0.0,) * 3)
    assert paper.hold_steps(PHYS_DT_S) == 25
    assert AttitudeMpcConfig().hold_steps(PHYS_DT_S) == 10


def test_body_rates_to_euler_rates_match_quaternion_kinematics():
    rng = np.random.default_rng(3)
    for _ in range(20):
        e, w = rng.uniform(-1.0, 1.0, 3), rng.normal(size=3)
        q = frames.euler_to_quat(*e)
        h = 1e-6
        q2 = frames.quat_normalize(q + h * 0.5 * frames.quat_multiply(q, [0.0, *w]))
        numeric = (np.array(frames.quat_to_euler(q2)) - e) / h
        rates = frames.body_rates_to_euler_rates(e[0], e[1], w)
        assert np.allclose(rates, numeric, atol=1e-5)
        assert np.allclose(frames.euler_rates_to_body_rates(e[0], e[1], rates), w, atol=1e-12)


# --- closed loops on both plants -----------------------------------------------------------

@pytest.mark.parametrize("model", list(DynamicsModel))
@pytest.mark.parametrize("axis", [0, 1])
def test_ten_degree_steps_settle_and_tilt_the_right_way(model, axis):
    ref = [0.0, 0.0, 0.0]
    ref[axis] = 10.0
    t, eul, rot, vel, results = closed_loop(model, AttitudeMpcConfig(), ref, 2.0)
    assert settling_time_s(t, eul, ref) <= SETTLE_BOUND_S
    assert np.all(rot >= P.omega_min_rad_s) and np.all(rot <= P.omega_max_rad_s)
    assert all(r.fallback is None for r in results)
    if axis == 1:  # positive ENU pitch tilts the thrust toward +x
        assert vel[-1, 0] > 0.5 and abs(vel[-1, 1]) < 0.05 * vel[-1, 0]
    else:  # positive roll (about the forward axis) tilts it toward -y
        assert vel[-1, 1] < -0.5 and abs(vel[-1, 0]) < 0.05 * abs(vel[-1, 1])


@pytest.mark.parametrize("model", list(DynamicsModel))
def test_paper_preset_settles_small_steps_but_overshoots_a_yaw_turn(model):
    """The record behind the default: Tbar = 0.1 s, Nbar = 3 handles a 10 deg roll step,
    but a 0.3 s horizon cannot see the braking of a torque-limited 90 deg yaw turn."""
    t, eul, rot, _, _ = closed_loop(model, AttitudeMpcConfig.paper(), (10, 0, 0), 2.0)
    assert settling_time_s(t, eul, (10, 0, 0)) <= SETTLE_BOUND_S
    t, eul, _, _, _ = closed_loop(model, AttitudeMpcConfig.paper(), (0, 0, 90), 3.0)
    assert np.degrees(eul[:, 2]).max() > 110.0
    t, eul, rot, _, _ = closed_loop(model, AttitudeMpcConfig(), (0, 0, 90), 3.0)
    assert np.degrees(eul[:, 2]).max() < 100.0  # measured: 90.6 (paper model), 96.5 (rigid body)
    assert settling_time_s(t, eul, (0, 0, 90)) <= 3.0
    assert np.all(rot >= P.omega_min_rad_s) and np.all(rot <= P.omega_max_rad_s)
