"""Physics: hover, free fall, mixer, the translational map (eq. (5) and (21)), parameters."""

import math

import numpy as np
import pytest

from vehicles import dynamics
from vehicles.dynamics import DynamicsModel
from vehicles.params import PAPER_QUAD, QuadParams
from vehicles.plant import Plant
from vehicles.translational import accel_from_attitude_thrust, attitude_thrust_from_accel, feasible_accel_box

P = PAPER_QUAD
DT = 0.004


def test_table1_hover_speed():
    assert P.hover_omega_rad_s == pytest.approx(557.142, abs=1e-3)


@pytest.mark.parametrize("model", list(DynamicsModel))
def test_hover_at_u_e_holds_altitude(model):
    plant = Plant.at_rest(P, model, (0.0, 0.0, 5.0))
    if model is DynamicsModel.RIGID_BODY:
        plant.x[13:17] = P.hover_omega_rad_s  # rotors already spun up
    for _ in range(int(10.0 / DT)):
        plant.step(np.full(4, P.hover_omega_rad_s), DT)
    v = plant.view()
    assert np.allclose(v.p_enu_m, [0.0, 0.0, 5.0], atol=1e-6)
    assert np.allclose(v.euler_rad, 0.0, atol=1e-9)


@pytest.mark.parametrize("model", list(DynamicsModel))
def test_free_fall_is_minus_g(model):
    plant = Plant.at_rest(P, model, (0.0, 0.0, 100.0))
    t = 2.0
    for _ in range(int(t / DT)):
        plant.step(np.zeros(4), DT)
    v = plant.view()
    assert v.v_enu_m_s[2] == pytest.approx(-P.g_m_s2 * t, rel=1e-6)
    assert v.p_enu_m[2] == pytest.approx(100.0 - 0.5 * P.g_m_s2 * t * t, rel=1e-6)


def test_mixer_and_inverse_agree():
    rng = np.random.default_rng(1)
    for _ in range(100):
        omega = rng.uniform(100.0, 600.0, 4)
        f, tx, ty, tz = dynamics.wrench_from_rotor_speeds(omega, P)
        back, saturated = dynamics.rotor_speeds_from_wrench(f, (tx, ty, tz), P)
        assert not saturated
        assert np.allclose(back, omega, rtol=1e-9)
    assert np.allclose(dynamics.mixer_matrix(P) @ (omega**2), dynamics.wrench_from_rotor_speeds(omega, P))


def test_inverse_mixer_clips_to_rotor_limits():
    omega, saturated = dynamics.rotor_speeds_from_wrench(2 * P.thrust_max_n, (0.0, 0.0, 0.0), P)
    assert saturated and np.all(omega <= P.omega_max_rad_s)


def test_torque_signs_follow_rotor_numbering():
    # Rotor 4 (left) faster -> positive roll torque (right side down is negative in FLU: left up).
    base = np.full(4, 500.0)
    _, tx, ty, tz = dynamics.wrench_from_rotor_speeds(base + [0, 0, 0, 10.0], P)
    assert tx > 0 and ty == 0
    _, tx, ty, _ = dynamics.wrench_from_rotor_speeds(base + [0, 0, 10.0, 0], P)
    assert ty > 0  # back rotor faster -> nose down -> positive pitch -> thrust toward +x
    _, _, _, tz = dynamics.wrench_from_rotor_speeds(base + [0, 10.0, 0, 10.0], P)
    assert tz > 0


@pytest.mark.parametrize("model", list(DynamicsModel))
def test_positive_pitch_accelerates_toward_plus_x(model):
    plant = Plant.at_rest(P, model, (0.0, 0.0, 10.0))
    if model is DynamicsModel.PAPER:
        plant.x[4] = 0.1
    else:
        plant.x[3:7] = [math.cos(0.05), 0.0, math.sin(0.05), 0.0]
        plant.x[13:17] = P.hover_omega_rad_s
    for _ in range(50):
        plant.step(np.full(4, P.hover_omega_rad_s), DT)
    v = plant.view()
    assert v.v_enu_m_s[0] > 0.0 and abs(v.v_enu_m_s[1]) < 1e-9


def test_ground_contact_holds_a_vehicle_with_idle_rotors():
    plant = Plant.at_rest(P, DynamicsModel.PAPER, (1.0, 2.0, 0.0))
    for _ in range(100):
        plant.step(np.full(4, 300.0), DT)
    assert plant.on_ground and plant.view().p_enu_m[2] == 0.0


def test_eq21_inverts_eq5_both_ways():
    rng = np.random.default_rng(3)
    box = feasible_accel_box(P)
    for _ in range(200):
        u = rng.uniform(box.lower, box.upper)
        yaw = rng.uniform(-math.pi, math.pi)
        f, roll, pitch = attitude_thrust_from_accel(u, yaw, P)
        assert np.allclose(accel_from_attitude_thrust(roll, pitch, yaw, f, P), u, atol=1e-9)
        assert f <= 0.97 * P.thrust_max_n + 1e-9
        back = attitude_thrust_from_accel(accel_from_attitude_thrust(roll, pitch, yaw, f, P), yaw, P)
        assert np.allclose(back, (f, roll, pitch), atol=1e-9)


def test_params_are_validated():
    with pytest.raises(ValueError):
        QuadParams(mass_kg=-1.0)
    with pytest.raises(ValueError):
        QuadParams(b_thrust=float("nan"))
    with pytest.raises(ValueError, match="cannot hover"):
        QuadParams(omega_max_rad_s=500.0)
    with pytest.raises(Exception):
        P.mass_kg = 2.0  # frozen
