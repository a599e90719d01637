"""Checks of settings fields, written once: every frozen settings record of every room
validates its numbers with :func:`check_numbers` when it is built."""

from __future__ import annotations

import math
import numbers

__all__ = ["is_real", "check_numbers"]


def is_real(x: object) -> bool:
    """A finite real number (not a bool)."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(float(x))


def check_numbers(obj: object, *names: str, above: float | None = None, at_least: float | None = None,
                  at_most: float | None = None, integer: bool = False, allow_inf: bool = False) -> None:
    """ValueError naming ``Type.field`` unless each field of ``obj`` in ``names`` is a number
    (an ``int`` if ``integer``; finite unless ``allow_inf`` lets +inf through) with
    ``> above``, ``>= at_least`` and ``<= at_most`` as given."""
    for name in names:
        v = getattr(obj, name)
        if integer:
            ok = isinstance(v, int) and not isinstance(v, bool)
            kind = "an integer"
        else:
            ok = is_real(v) or (allow_inf and isinstance(v, float) and v == math.inf)
            kind = "a finite number" if not allow_inf else "a number (or inf)"
        bounds = []
        if above is not None:
            bounds.append(f"> {above:g}")
            ok = ok and v > above
        if at_least is not None:
            bounds.append(f">= {at_least:g}")
            ok = ok and v >= at_least
        if at_most is not None:
            bounds.append(f"<= {at_most:g}")
            ok = ok and v <= at_most
        if not ok:
            raise ValueError(f"{type(obj).__name__}.{name} must be {kind}{' ' if bounds else ''}"
                             f"{' and '.join(bounds)}, got {v!r}")
