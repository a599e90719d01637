"""Reference trajectories: the paper's formulas, vectorisation, and v = dp/dt."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.references import (
    FigureEightReference,
    HoverReference,
    LineReference,
    SpiralReference,
    WaypointReference,
)

WAYPOINTS = WaypointReference(times_s=(0.0, 2.0, 5.0, 9.0),
                              points_enu_m=((0, 0, 0), (2, 0, 1), (2, 3, 1), (-1, 3, 4)))
ALL = [LineReference(), SpiralReference(), HoverReference(), FigureEightReference(), WAYPOINTS]


def test_line_is_eq_27() -> None:
    s = LineReference().sample(np.array([0.0, 5.0]))
    np.testing.assert_allclose(s.p_enu_m, [[0, 0, 0], [1, 1, 1]])
    np.testing.assert_allclose(s.euler_rad, 0.0)


def test_spiral_is_eq_28() -> None:
    t = 7.0
    s = SpiralReference().sample(t)
    np.testing.assert_allclose(s.p_enu_m, [10 * math.cos(t / 16), 10 * math.sin(t / 16), 0.1 * t])
    np.testing.assert_allclose(s.euler_rad, [0.0, 0.0, math.pi / 2 + 0.001 * t])


@pytest.mark.parametrize("ref", ALL, ids=lambda r: type(r).__name__)
def test_velocity_is_the_derivative_of_position(ref) -> None:
    # Avoid the waypoint knots, where the piecewise-linear position has no derivative.
    t = np.array([0.3, 1.1, 3.7, 6.2, 8.4, 12.0])
    h = 1e-5
    fd = (ref.sample(t + h).p_enu_m - ref.sample(t - h).p_enu_m) / (2 * h)
    np.testing.assert_allclose(ref.sample(t).v_enu_m_s, fd, atol=1e-6)


@pytest.mark.parametrize("ref", ALL, ids=lambda r: type(r).__name__)
def test_sample_is_vectorised_and_stacked_has_the_mpc_shape(ref) -> None:
    assert ref.sample(1.0).p_enu_m.shape == (3,)
    many = ref.sample(np.linspace(0, 3, 12).reshape(3, 4))
    assert many.p_enu_m.shape == many.v_enu_m_s.shape == many.euler_rad.shape == (3, 4, 3)
    np.testing.assert_allclose(many.p_enu_m[1, 2], ref.sample(float(np.linspace(0, 3, 12)[6])).p_enu_m)
    st = ref.stacked(2.0, 0.3, 10)
    assert st.shape == (11, 6)
    np.testing.assert_allclose(st[4, :3], ref.sample(2.0 + 4 * 0.3).p_enu_m)
    np.testing.assert_allclose(st[4, 3:], ref.sample(2.0 + 4 * 0.3).euler_rad)


def test_waypoints_hold_before_and_after_and_pass_through_points() -> None:
    s = WAYPOINTS.sample(np.array([-1.0, 0.0, 2.0, 5.0, 9.0, 20.0]))
    np.testing.assert_allclose(s.p_enu_m, [[0, 0, 0], [0, 0, 0], [2, 0, 1], [2, 3, 1], [-1, 3, 4], [-1, 3, 4]])
    np.testing.assert_allclose(s.v_enu_m_s[[0, -2, -1]], 0.0)
    np.testing.assert_allclose(s.v_enu_m_s[2], [0, 1, 0])  # the segment that starts at the knot


@pytest.mark.parametrize("build, message", [
    (lambda: LineReference(velocity_enu_m_s=(1, math.nan, 0)), "velocity"),
    (lambda: SpiralReference(radius_m=-1.0), "radius_m"),
    (lambda: FigureEightReference(period_s=0.0), "period_s"),
    (lambda: WaypointReference((0.0, 0.0), ((0, 0, 0), (1, 0, 0))), "increase strictly"),
    (lambda: WaypointReference((0.0, 1.0), ((0, 0, 0),)), "2 times but 1 points"),
    (lambda: HoverReference(p_enu_m=(0, 0)), "p_enu_m"),
])
def test_bad_parameters_are_rejected(build, message) -> None:
    with pytest.raises(ValueError, match=message):
        build()


def test_bad_time_and_horizon_are_rejected() -> None:
    with pytest.raises(ValueError, match="finite"):
        LineReference().sample(math.nan)
    with pytest.raises(ValueError, match="horizon"):
        LineReference().stacked(0.0, 0.3, 0)
    with pytest.raises(ValueError, match="sample_s"):
        LineReference().stacked(0.0, -0.3, 10)
