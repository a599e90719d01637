"""The physics time base, defined once: every vehicle steps its plant at 250 Hz (4 ms).

Why 250 Hz: 4 ms is 0.13 of the 30 ms rotor lag of the rigid-body model (the fastest
dynamics either model has), where RK4's local error (~ (dt/tau)^5 / 120) is negligible; and
250 Hz divides into the 50 Hz telemetry streams (every 5th step) and the attitude MPC's 20 ms
sample (also 5 steps), so every stream and every controller sample falls on a physics step.
"""

from __future__ import annotations

import math

__all__ = ["PHYSICS_HZ", "DT_S", "steps_in"]

PHYSICS_HZ = 250
DT_S = 1.0 / PHYSICS_HZ


def steps_in(duration_s: float, step_s: float = DT_S) -> int:
    """How many steps of ``step_s`` make ``duration_s`` (nearest whole number; ValueError if
    either is not finite or the step is not > 0)."""
    if not (math.isfinite(duration_s) and math.isfinite(step_s) and step_s > 0):
        raise ValueError(f"need a finite duration and a step > 0, got {duration_s!r} / {step_s!r}")
    return int(round(duration_s / step_s))
