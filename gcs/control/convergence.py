"""The convergence metric, defined once: when an error settles below a threshold for good
(metrics.json's ``time_to_track_s`` and ``time_to_formation_s``; docs/metrics.md)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["CONVERGED_BELOW_M", "time_to_converge"]

CONVERGED_BELOW_M = 0.1  # a leader tracks, a follower is in formation, below 0.1 m to the end of the run


def time_to_converge(t_s: ArrayLike, error: ArrayLike, below: float = CONVERGED_BELOW_M) -> float | None:
    """The first sample time after which ``error`` stays strictly below ``below`` to the end.

    - below from the first sample: ``t_s[0]``;
    - not below at the last sample, or no samples: None (it did not converge in the run);
    - a NaN error counts as not below (an unknown error is no convergence).
    The time is rounded to the microsecond, so logs read back from CSV give the same figure.
    """
    t, e = np.asarray(t_s, dtype=float), np.asarray(error, dtype=float)
    if t.shape != e.shape or t.ndim != 1:
        raise ValueError(f"t_s and error must be 1-D of one length, got {t.shape} and {e.shape}")
    if len(t) == 0 or not e[-1] < below:
        return None
    above = np.nonzero(~(e < below))[0]
    return round(float(t[0] if len(above) == 0 else t[above[-1] + 1]), 6)
