"""Axis ticks a person reads: where they go and how they are written.

uPlot writes numeric tick labels with at most three decimals, so a formation error of
0.0002 m shows as "0 0 0 0" and one near 2.0003 m as "2 2 2 2". The viewer therefore
places the y ticks itself (``linear_ticks``, ``log_ticks``) and writes each label with just
enough significant digits for the tick step; ``StickyAxis`` keeps an axis unchanged while
the data stay inside it (each change rebuilds the chart in the browser).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["AxisTicks", "linear_ticks", "log_ticks", "format_ticks", "StickyAxis"]

_STEPS = (1.0, 2.0, 2.5, 5.0, 10.0)


@dataclass(frozen=True, slots=True)
class AxisTicks:
    """A y axis: its range [lo, hi], tick positions and their labels."""

    lo: float
    hi: float
    splits: tuple[float, ...]
    labels: tuple[str, ...]
    log: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo < self.hi):
            raise ValueError(f"axis range must be finite with lo < hi, got [{self.lo}, {self.hi}]")
        if self.log and self.lo <= 0:
            raise ValueError(f"a log axis needs lo > 0, got {self.lo}")
        if len(self.splits) != len(self.labels):
            raise ValueError("one label per tick")

    @property
    def decades(self) -> float:
        return math.log10(self.hi / self.lo) if self.log else math.nan


def _nice_step(raw: float) -> float:
    e = math.floor(math.log10(raw))
    for m in _STEPS:
        if m * 10.0 ** e >= raw * (1 - 1e-9):
            return m * 10.0 ** e
    return 10.0 ** (e + 1)  # pragma: no cover (10 is in _STEPS)


def format_ticks(values: tuple[float, ...] | list[float], step: float) -> tuple[str, ...]:
    """Labels for ticks ``step`` apart: as many digits as tell neighbours apart, no more.
    Plain decimals for |v| in [1e-3, 1e6), else scientific ("2.5e-4")."""
    if not step > 0:
        raise ValueError(f"step must be > 0, got {step!r}")
    big = max((abs(v) for v in values), default=0.0)
    # decimals needed for the step (2.5 needs one more than 2 or 5)
    exp = math.floor(math.log10(step) + 1e-9)
    mant = step / 10.0 ** exp
    dec = max(0, -exp + (1 if abs(mant - round(mant)) > 1e-6 else 0))
    if big == 0.0 or (1e-3 <= big < 1e6 and step >= 1e-4):
        out = tuple(f"{v:.{dec}f}" for v in values)
    else:
        digits = max(0, math.floor(math.log10(big)) - exp + (1 if abs(mant - round(mant)) > 1e-6 else 0))
        out = tuple(_sci(v, digits) for v in values)
    return tuple("0" if s.strip("-0.") == "" and "e" not in s else s for s in out)


def _sci(v: float, digits: int) -> str:
    if v == 0.0:
        return "0"
    m, _, e = f"{v:.{digits}e}".partition("e")
    if "." in m:
        m = m.rstrip("0").rstrip(".")
    return f"{m}e{int(e)}"


def linear_ticks(lo: float, hi: float, *, max_ticks: int = 6) -> AxisTicks:
    """A linear axis covering [lo, hi] with at most ``max_ticks`` round ticks (1, 2, 2.5, 5
    x 10^k apart); a range of zero width is widened around its value."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"range must be finite, got [{lo}, {hi}]")
    if max_ticks < 2:
        raise ValueError(f"max_ticks must be >= 2, got {max_ticks}")
    lo, hi = min(lo, hi), max(lo, hi)
    if hi - lo < 1e-12 * max(1.0, abs(lo)):
        pad = max(abs(lo) * 0.05, 1e-3)
        lo, hi = lo - pad, hi + pad
    step = _nice_step((hi - lo) / (max_ticks - 1))
    while True:
        a, b = math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9)
        if b - a + 1 <= max_ticks:
            break
        step = _nice_step(step * 1.01)
    splits = tuple(float(f"{k * step:.12g}") for k in range(a, b + 1))
    return AxisTicks(splits[0], splits[-1], splits, format_ticks(splits, step))


def _fmt_log(v: float) -> str:
    return f"{v:g}" if 1e-3 <= v < 1e5 else _sci(v, 0)


def log_ticks(lo: float, hi: float, *, floor: float = 1e-4) -> AxisTicks:
    """A log10 axis from the decade at or below ``lo`` to the one at or above ``hi``
    (values below ``floor`` count as ``floor``); over two decades or less it also ticks 2
    and 5 times each decade, over eight every other decade."""
    if not floor > 0:
        raise ValueError(f"floor must be > 0, got {floor!r}")
    lo = max(lo, floor) if math.isfinite(lo) else floor
    hi = max(hi, lo) if math.isfinite(hi) else lo
    e0, e1 = math.floor(math.log10(lo) + 1e-9), math.ceil(math.log10(hi) - 1e-9)
    if e1 <= e0:
        e1 = e0 + 1
    every = 2 if e1 - e0 > 8 else 1
    splits: list[float] = []
    for e in range(e0, e1 + 1):
        if (e - e0) % every == 0:
            splits.append(10.0 ** e)
        if e1 - e0 <= 2 and e < e1:
            splits += [2 * 10.0 ** e, 5 * 10.0 ** e]
    splits.sort()
    values = tuple(float(f"{v:.12g}") for v in splits)
    return AxisTicks(10.0 ** e0, 10.0 ** e1, values, tuple(_fmt_log(v) for v in values), log=True)


class StickyAxis:
    """An axis that follows the data but changes only when it must: when data leave it, or
    when they fill much less of it than a fresh axis would (linear: under half the span;
    log: more than one decade of slack)."""

    def __init__(self, *, log: bool, floor: float = 1e-4, include: tuple[float, ...] = ()) -> None:
        self.log, self.floor, self.include = log, floor, include
        self.current: AxisTicks | None = None

    def update(self, lo: float, hi: float) -> AxisTicks | None:
        """The axis for data in [lo, hi]: a new AxisTicks when it changed, else None."""
        if not (math.isfinite(lo) and math.isfinite(hi)):
            return None
        for v in self.include:
            lo, hi = min(lo, v), max(hi, v)
        fresh = log_ticks(lo, hi, floor=self.floor) if self.log else linear_ticks(lo, hi)
        cur = self.current
        if cur is not None:
            inside = cur.lo <= max(lo, self.floor if self.log else lo) and hi <= cur.hi
            slack_ok = (cur.decades - fresh.decades <= 1.0 + 1e-9) if self.log \
                else (fresh.hi - fresh.lo >= 0.5 * (cur.hi - cur.lo))
            if inside and slack_ok:
                return None
        self.current = fresh
        return fresh
