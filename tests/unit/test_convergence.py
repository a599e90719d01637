"""The one convergence metric (gcs.control.convergence): its edge cases."""

import math

import numpy as np
import pytest

from gcs import metrics
from gcs.control import leader_nmpc
from gcs.control.convergence import CONVERGED_BELOW_M, time_to_converge

T = np.arange(5.0) * 0.3 + 1.2  # a run log need not start at 0


def test_the_first_sample_after_the_last_one_not_below():
    assert time_to_converge(T, [1.0, 0.05, 0.2, 0.05, 0.01]) == pytest.approx(T[3])


def test_below_from_the_start_is_the_first_sample_time():
    assert time_to_converge(T, np.full(5, 0.01)) == pytest.approx(T[0])


def test_not_below_at_the_end_never_converged():
    assert time_to_converge(T, [0.0, 0.0, 0.0, 0.0, 0.2]) is None
    assert time_to_converge(T, np.full(5, 1.0)) is None


def test_no_samples_never_converged():
    assert time_to_converge([], []) is None


def test_the_threshold_is_strict():
    assert time_to_converge(T, np.full(5, CONVERGED_BELOW_M)) is None
    assert time_to_converge(T, [0.2, 0.1, 0.05, 0.05, 0.05]) == pytest.approx(T[2])


def test_a_nan_error_is_not_below():
    assert time_to_converge(T, [0.0, math.nan, 0.0, 0.0, 0.0]) == pytest.approx(T[2])
    assert time_to_converge(T, [0.0, 0.0, 0.0, 0.0, math.nan]) is None


def test_rounded_to_the_microsecond():
    assert time_to_converge([0.1 + 0.2, 0.6], [0.0, 0.0]) == 0.3


def test_mismatched_lengths_are_refused():
    with pytest.raises(ValueError, match="one length"):
        time_to_converge(T, [0.0])


def test_one_definition_behind_every_name():
    assert metrics.time_to_converge is time_to_converge
    assert leader_nmpc.time_to_track is time_to_converge
