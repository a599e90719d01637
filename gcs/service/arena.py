"""The arena of a scenario: the box a command may send the swarm into (docs/architecture.md,
"Phases and commands").

The box around everything the scenario itself flies: the reference's path over the run
(sampled every control period) and every follower's slot along it, grown by
``ARENA_MARGIN_M`` on every side, its floor the ground (z = 0). It is fixed when the
scenario is set (at start or by SET_SCENARIO), so offsets moved by SET_OFFSET never widen
it. A slot d_i is inside when the follower stays within the box's sides and under its top
wherever the leader is on its path (the floor is judged where the leader is now: SET_OFFSET's
ground check); TAKEOFF goes no higher than the box's top.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gcs.control.formation import Formation
from gcs.control.references import Reference
from gcs.control.steps import run_steps

__all__ = ["Arena", "ARENA_MARGIN_M"]

ARENA_MARGIN_M = 10.0


def _fmt(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.1f}" for x in v) + ")"


@dataclass(frozen=True, slots=True)
class Arena:
    """An axis-aligned ENU box (m) and the reference path's own box inside it."""

    lo_enu_m: tuple[float, float, float]
    hi_enu_m: tuple[float, float, float]
    path_lo_enu_m: tuple[float, float, float]
    path_hi_enu_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        for name in ("lo_enu_m", "hi_enu_m", "path_lo_enu_m", "path_hi_enu_m"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                raise ValueError(f"Arena.{name} must be 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        lo, hi = np.array(self.lo_enu_m), np.array(self.hi_enu_m)
        if not (np.all(lo <= np.array(self.path_lo_enu_m)) and np.all(np.array(self.path_hi_enu_m) <= hi)):
            raise ValueError("Arena: the path's box must lie inside the arena")

    @classmethod
    def of(cls, reference: Reference, formation: Formation, duration_s: float, sample_s: float,
           margin_m: float = ARENA_MARGIN_M) -> Arena:
        """The arena of a scenario flown for ``duration_s`` at control period ``sample_s``."""
        if not (math.isfinite(margin_m) and margin_m >= 0):
            raise ValueError(f"margin_m must be a finite number >= 0, got {margin_m!r}")
        t = np.arange(run_steps(duration_s, sample_s)) * sample_s
        path = np.asarray(reference.sample(t).p_enu_m, dtype=float).reshape(-1, 3)
        slots = [path + s for a, s in formation.slots().items() if a != formation.leader]
        pts = np.vstack([path, *slots])
        lo, hi = pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m
        lo[2] = 0.0
        hi[2] = max(hi[2], margin_m)
        p_lo, p_hi = path.min(axis=0), path.max(axis=0)
        lo, hi = np.minimum(lo, p_lo), np.maximum(hi, p_hi)
        return cls(tuple(lo), tuple(hi), tuple(p_lo), tuple(p_hi))

    def offset_range(self) -> tuple[np.ndarray, np.ndarray]:
        """The slots d_i (from the leader) that keep a follower inside the sides and under the
        top wherever the leader is on its path (no lower bound on d_z: see the module)."""
        lo = np.array(self.lo_enu_m) - np.array(self.path_lo_enu_m)
        lo[2] = -np.inf
        return lo, np.array(self.hi_enu_m) - np.array(self.path_hi_enu_m)

    def offset_problem(self, d_enu_m: np.ndarray) -> str | None:
        """None if slot ``d_enu_m`` stays inside; else why not, in one line."""
        lo, hi = self.offset_range()
        d = np.asarray(d_enu_m, dtype=float)
        if np.all(d >= lo - 1e-9) and np.all(d <= hi + 1e-9):
            return None
        return (f"slot {_fmt(d)} m leaves the arena {_fmt(np.array(self.lo_enu_m))}..{_fmt(np.array(self.hi_enu_m))} m "
                f"along the reference: d must be within {_fmt(lo)}..{_fmt(hi)} m")

    @property
    def ceiling_m(self) -> float:
        return self.hi_enu_m[2]
