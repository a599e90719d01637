"""Frames: round trips and sign checks (docs/mavlink.md, "Frames")."""

import math

import numpy as np
import pytest

from vehicles import frames

rng = np.random.default_rng(7)


def random_euler(n=200):
    return np.column_stack([rng.uniform(-1.2, 1.2, n), rng.uniform(-1.2, 1.2, n), rng.uniform(-math.pi, math.pi, n)])


def test_enu_ned_position_round_trip_and_layout():
    p = np.array([1.0, 2.0, 3.0])
    assert np.allclose(frames.enu_to_ned(p), [2.0, 1.0, -3.0])
    assert np.allclose(frames.ned_to_enu(frames.enu_to_ned(p)), p)


def test_flu_frd_round_trip_and_layout():
    w = np.array([0.1, 0.2, 0.3])
    assert np.allclose(frames.flu_to_frd(w), [0.1, -0.2, -0.3])
    assert np.allclose(frames.frd_to_flu(frames.flu_to_frd(w)), w)


@pytest.mark.parametrize("e", random_euler(50))
def test_euler_quat_matrix_round_trips(e):
    q = frames.euler_to_quat(*e)
    assert np.allclose(frames.quat_to_matrix(q), frames.euler_to_matrix(*e))
    assert np.allclose(frames.quat_to_euler(q), e)
    assert np.allclose(frames.matrix_to_quat(frames.euler_to_matrix(*e)), q)


@pytest.mark.parametrize("e", random_euler(50))
def test_quaternion_enu_ned_round_trip(e):
    q = frames.euler_to_quat(*e)
    back = frames.quat_ned_frd_to_enu_flu(frames.quat_enu_flu_to_ned_frd(q))
    assert np.allclose(back, q)
    # Rotating a body vector gives the same physical vector in both conventions.
    v_flu = np.array([0.3, -0.5, 0.8])
    v_enu = frames.quat_to_matrix(q) @ v_flu
    v_ned = frames.quat_to_matrix(frames.quat_enu_flu_to_ned_frd(q)) @ frames.flu_to_frd(v_flu)
    assert np.allclose(frames.ned_to_enu(v_ned), v_enu)


def test_euler_sign_rules_roll_stays_pitch_flips_yaw_mirrors():
    roll, pitch, yaw = 0.1, 0.2, 0.3
    r_ned, p_ned, y_ned = frames.euler_enu_to_ned(roll, pitch, yaw)
    assert r_ned == pytest.approx(roll)
    assert p_ned == pytest.approx(-pitch)
    assert y_ned == pytest.approx(math.pi / 2 - yaw)
    assert frames.euler_ned_to_enu(r_ned, p_ned, y_ned) == pytest.approx((roll, pitch, yaw))


def test_positive_enu_pitch_tilts_thrust_toward_plus_x_enu_which_is_plus_y_ned():
    thrust_axis_enu = frames.euler_to_matrix(0.0, 0.2, 0.0) @ np.array([0.0, 0.0, 1.0])
    assert thrust_axis_enu[0] > 0.1 and abs(thrust_axis_enu[1]) < 1e-12
    assert frames.enu_to_ned(thrust_axis_enu)[1] > 0.1  # NED y is ENU x


def test_yaw_facing_east_is_ned_heading_90_deg():
    assert frames.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)
    assert frames.yaw_ned_to_enu(0.0) == pytest.approx(math.pi / 2)  # facing north


def test_geodetic_round_trip():
    home = (47.397742, 8.545594, 488.0)
    for p in ([0.0, 0.0, 0.0], [120.0, -35.0, -10.0], [-400.0, 250.0, 3.0]):
        lat, lon, alt = frames.local_ned_to_geodetic(p, *home)
        assert np.allclose(frames.geodetic_to_local_ned(lat, lon, alt, *home), p, atol=1e-6)
    lat, _, alt = frames.local_ned_to_geodetic([111.2, 0.0, -5.0], *home)
    assert lat > home[0] and alt == pytest.approx(493.0)  # north is +lat, up is +alt


def test_bad_quaternion_is_rejected():
    with pytest.raises(ValueError):
        frames.quat_normalize([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        frames.quat_normalize([float("nan"), 0.0, 0.0, 1.0])


def test_row_conversions_equal_the_single_ones():
    """The (N, k) forms used for the telemetry of many vehicles at once."""
    rng = np.random.default_rng(7)
    eul = np.column_stack([rng.uniform(-1.4, 1.4, 200), rng.uniform(-1.4, 1.4, 200), rng.uniform(-4, 4, 200)])
    q = frames.rows_euler_to_quat(eul)
    for e, qr in zip(eul, q):
        assert np.allclose(qr, frames.euler_to_quat(*e), atol=1e-12)
    back = frames.rows_quat_to_euler(q)
    ned_q = frames.rows_quat_enu_flu_to_ned_frd(q)
    ned_e = frames.rows_euler_enu_to_ned(eul)
    for e, qr, b, nq, ne in zip(eul, q, back, ned_q, ned_e):
        assert np.allclose(b, frames.quat_to_euler(qr), atol=1e-9)
        assert np.allclose(nq, frames.quat_enu_flu_to_ned_frd(qr), atol=1e-12)
        assert np.allclose(ne, frames.euler_enu_to_ned(*e), atol=1e-9)
    v = rng.normal(size=(5, 3))
    assert np.allclose(frames.rows_enu_to_ned(v), [frames.enu_to_ned(r) for r in v])
    assert np.allclose(frames.rows_flu_to_frd(v), [frames.flu_to_frd(r) for r in v])


def test_closed_form_frame_change_is_the_matrix_one():
    """quat_*_to_* (a fixed quaternion product) and quat_to_euler (five matrix entries) equal
    their definitions through the rotation matrices."""
    rng = np.random.default_rng(2)
    for _ in range(500):
        q = frames.quat_normalize(rng.normal(size=4))
        by_matrix = frames.matrix_to_quat(frames.T_NED_ENU @ frames.quat_to_matrix(q) @ frames.T_FLU_FRD)
        np.testing.assert_allclose(frames.quat_ned_frd_to_enu_flu(q), by_matrix, atol=1e-14)
        np.testing.assert_allclose(frames.quat_enu_flu_to_ned_frd(q), by_matrix, atol=1e-14)
        assert frames.quat_to_euler(q) == frames.matrix_to_euler(frames.quat_to_matrix(q))
