"""The viewer's y-axis ticks: labels a person reads (never "0 0 0 0" or "2 2 2 2"), round
positions that cover the data, log decades for errors, and an axis that stays put."""

from __future__ import annotations

import math

import pytest

from web.ticks import AxisTicks, StickyAxis, format_ticks, linear_ticks, log_ticks


@pytest.mark.parametrize("lo, hi", [
    (0.0, 0.0004), (2.0001, 2.0004), (0.0, 600.0), (557.0, 562.0), (0.5, 12.0),
    (1e-6, 3e-6), (-0.3, 0.7), (0.0, 1e6), (1234567.0, 1234570.0), (-2e-5, 1e-5),
])
def test_linear_ticks_cover_the_data_with_distinct_labels(lo, hi):
    ax = linear_ticks(lo, hi)
    assert ax.lo <= lo and hi <= ax.hi
    assert 2 <= len(ax.splits) <= 6
    assert len(set(ax.labels)) == len(ax.labels), ax.labels  # no "2 2 2 2"
    steps = {round(b - a, 15) for a, b in zip(ax.splits, ax.splits[1:])}
    assert max(steps) - min(steps) <= 1e-9 * max(1.0, abs(hi))  # evenly spaced
    for value, label in zip(ax.splits, ax.labels):  # each label reads as its tick
        assert float(label) == pytest.approx(value, rel=1e-6, abs=1e-12)


def test_the_cases_the_issue_shows():
    assert linear_ticks(2.0001, 2.0004).labels == ("2.0001", "2.0002", "2.0003", "2.0004")
    assert linear_ticks(0.0, 0.0004).labels == ("0", "1e-4", "2e-4", "3e-4", "4e-4")
    assert linear_ticks(0.0, 600.0).labels == ("0", "200", "400", "600")


def test_labels_have_as_few_digits_as_the_step_needs():
    assert format_ticks([0.0, 0.25, 0.5], 0.25) == ("0", "0.25", "0.50")
    assert format_ticks([540.0, 560.0, 580.0], 20.0) == ("540", "560", "580")
    assert format_ticks([-0.001, 0.0, 0.001], 0.001) == ("-0.001", "0", "0.001")
    with pytest.raises(ValueError):
        format_ticks([1.0], 0.0)


def test_a_flat_series_gets_a_range_around_its_value():
    ax = linear_ticks(557.14, 557.14)
    assert ax.lo < 557.14 < ax.hi
    assert len(set(ax.labels)) == len(ax.labels)


def test_log_ticks_are_decades_with_readable_labels():
    ax = log_ticks(2e-4, 6.0)
    assert ax.log and ax.lo == pytest.approx(1e-4) and ax.hi == pytest.approx(10.0)
    assert ax.labels == ("1e-4", "0.001", "0.01", "0.1", "1", "10")
    narrow = log_ticks(0.003, 0.02)  # two decades or less: 2 and 5 as well
    assert narrow.labels == ("0.001", "0.002", "0.005", "0.01", "0.02", "0.05", "0.1")
    wide = log_ticks(1e-4, 1e6)  # ten decades: every other one
    assert len(wide.splits) == 6 and wide.labels[0] == "1e-4" and wide.labels[-1] == "1e6"


def test_log_ticks_put_zero_and_nan_at_the_floor():
    assert log_ticks(0.0, 0.0, floor=1e-4).lo == pytest.approx(1e-4)
    assert log_ticks(math.nan, 0.5, floor=1e-3).lo == pytest.approx(1e-3)
    with pytest.raises(ValueError):
        log_ticks(1.0, 2.0, floor=0.0)


def test_axis_ticks_are_checked():
    with pytest.raises(ValueError):
        AxisTicks(1.0, 1.0, (1.0,), ("1",))
    with pytest.raises(ValueError):
        AxisTicks(0.0, 1.0, (0.0, 1.0), ("0", "1"), log=True)
    with pytest.raises(ValueError):
        AxisTicks(0.0, 1.0, (0.0, 1.0), ("0",))


def test_sticky_axis_changes_only_when_it_must():
    ax = StickyAxis(log=True)
    first = ax.update(0.002, 3.0)
    assert first is not None
    assert ax.update(0.003, 2.0) is None  # inside, same decades: unchanged
    assert ax.update(0.0005, 2.0) is not None  # below the axis: a new one
    assert ax.current is not None and ax.current.lo <= 0.0005
    assert ax.update(0.5, 0.6) is not None  # far too much slack: tighter
    lin = StickyAxis(log=False, include=(600.0,))
    a = lin.update(540.0, 560.0)
    assert a is not None and a.hi >= 600.0  # the limit always shows
    assert lin.update(545.0, 558.0) is None
    assert lin.update(math.nan, 1.0) is None  # nothing finite to go by: keep
