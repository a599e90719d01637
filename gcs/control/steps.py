"""The control steps of a run, counted once (the offline runner and the live service agree)."""

from __future__ import annotations

import math

__all__ = ["run_steps"]


def run_steps(duration_s: float, sample_s: float) -> int:
    """How many steps a run of ``duration_s`` flies: t_k = k T for k = 0 .. floor(duration / T),
    both ends included (ValueError unless both are finite, the duration >= 0 and T > 0)."""
    if not (math.isfinite(duration_s) and math.isfinite(sample_s) and duration_s >= 0 and sample_s > 0):
        raise ValueError(f"need a finite duration >= 0 and a sample > 0, got {duration_s!r} / {sample_s!r}")
    return int(math.floor(duration_s / sample_s + 1e-9)) + 1
