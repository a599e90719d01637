"""The lean telemetry a big swarm is asked for (gcs.service.streams) and the step timing on
its grid: every lead and every t_k stays on the vehicles' telemetry grid."""

from __future__ import annotations

import pytest

from gcs.service.streams import LEAN_FROM_VEHICLES, lean, lean_period_s, lean_rates_hz
from gcs.service.timing import StepTiming
from vehicles.endpoint import DEFAULT_INTERVALS_S, HOT_STREAMS
from vehicles.mavlink_io import mav
from vehicles.timebase import DT_S


def test_auto_is_lean_only_for_big_swarms_and_the_choice_is_checked():
    assert not lean("auto", LEAN_FROM_VEHICLES) and lean("auto", LEAN_FROM_VEHICLES + 1)
    assert lean("lean", 1) and not lean("full", 250)
    with pytest.raises(ValueError):
        lean("fast", 3)


@pytest.mark.parametrize(("sample_s", "period_s"), [(0.3, 0.06), (0.2, 0.04), (0.1, 0.1), (0.02, 0.02)])
def test_the_lean_period_divides_the_control_period_and_is_whole_physics_steps(sample_s, period_s):
    got = lean_period_s(sample_s)
    assert got == pytest.approx(period_s)
    assert round(sample_s / got, 9) == round(sample_s / got) and round(got / DT_S, 9) == round(got / DT_S)


def test_lean_rates_are_only_what_the_service_reads_and_fewer_messages():
    rates = lean_rates_hz(0.06)
    assert rates[mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == rates[mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION] == \
        pytest.approx(1 / 0.06)
    assert rates[mav.MAVLINK_MSG_ID_ATTITUDE] == 0.0  # the quaternion's repeat: off
    assert set(rates) <= set(DEFAULT_INTERVALS_S) and set(rates) >= HOT_STREAMS
    full = sum(1.0 / s for s in DEFAULT_INTERVALS_S.values())
    lean_total = sum(rates.get(m, 1.0 / s) for m, s in DEFAULT_INTERVALS_S.items())
    assert lean_total < full / 3


@pytest.mark.parametrize("now", [0.0, 1.2345, 7.99])
def test_on_the_lean_grid_the_lead_and_every_t_k_are_whole_telemetry_periods(now):
    tm = StepTiming(0.3, telemetry_period_s=0.06)
    assert tm.lead_s(1.0, 0.0005) == pytest.approx(0.06)  # one period covers a small transport
    for _ in range(10):
        tm.note(1.0, 0.94, 1.01, timed=True)  # 70 ms: two periods
    assert tm.lead_s(1.0, None) == pytest.approx(0.12)
    assert tm.lead_s(1.0, None, first=True) == pytest.approx(0.12)  # whole periods up to T/2
    tm.cold_solve_wall_s = 0.3
    assert tm.lead_s(1.0, None, first=True) == pytest.approx(0.36)  # capped below 0.4 s, on the grid
    t0 = tm.first_step_at(now, 0.12, 1.0)
    for k in range(5):
        t_k = t0 + k * 0.3
        assert round(t_k / 0.06, 6) == round(t_k / 0.06) and round((t_k - 0.12) / 0.06, 6) == round((t_k - 0.12) / 0.06)
