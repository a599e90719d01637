"""Freshness of neighbour data, and what the service does about it: report, HOLD, resume.

:func:`freshness` is pure (ages in sim time, passed in); :class:`Failsafes` carries out its
verdicts over MAVLink and counts them (docs/architecture.md, "Staleness").
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field

from gcs.control.follower_mpc import NeighbourData
from gcs.links.mavlink.link import MavlinkLink
from gcs.links.mavlink.telemetry import FlightMode
from gcs.links.mavlink.types import LinkError

__all__ = ["FreshVerdict", "Freshness", "freshness", "Failsafes", "LINK_ERRORS"]

log = logging.getLogger(__name__)

# What a MAVLink request can fail with: named link errors, a closed link, a refused value.
LINK_ERRORS = (LinkError, RuntimeError, ValueError, OSError)


class FreshVerdict(enum.Enum):
    """What a follower does with its neighbours' data at one step."""

    STEP = "step"  # solve and send (stale neighbours, if any, are extrapolated)
    WAIT = "wait"  # a neighbour never heard: no solve, no setpoint (before the start only)
    HOLD = "hold"  # flying, data older than the hold age: put the vehicle in HOLD
    STAY_HELD = "stay_held"  # held and still not fresh: keep holding
    RESUME = "resume"  # held and fresh again: solve, stream the setpoint, then OFFBOARD


@dataclass(frozen=True)
class Freshness:
    verdict: FreshVerdict
    stale: frozenset[int]  # neighbours older than the stale age (reported, extrapolated)
    worst_age_s: float  # the oldest neighbour's age (inf: one never heard)

    @property
    def solves(self) -> bool:
        return self.verdict in (FreshVerdict.STEP, FreshVerdict.RESUME)


def freshness(neighbours: Collection[int], stamps_s: Mapping[int, float], t_now_s: float, stale_s: float,
              hold_s: float, *, held: bool, starting: bool) -> Freshness:
    """One follower's staleness decision at sim time ``t_now_s``. ``starting``: the step
    solved before the OFFBOARD switch, which never holds. A held follower resumes only once
    every neighbour is younger than the STALE age (a hysteresis against mode toggling)."""
    if not 0 < stale_s < hold_s:
        raise ValueError(f"need 0 < stale_s < hold_s, got {stale_s}, {hold_s}")
    ages = {j: (t_now_s - stamps_s[j]) if j in stamps_s else math.inf for j in neighbours}
    worst = max(ages.values(), default=0.0)
    stale = frozenset(j for j, a in ages.items() if a > stale_s + 1e-9)
    if held:
        return Freshness(FreshVerdict.RESUME if not stale else FreshVerdict.STAY_HELD, stale, worst)
    if math.isinf(worst) and starting:
        return Freshness(FreshVerdict.WAIT, stale, worst)
    if worst > hold_s + 1e-9 and not starting:
        return Freshness(FreshVerdict.HOLD, stale, worst)
    return Freshness(FreshVerdict.STEP, stale, worst)


@dataclass
class Failsafes:
    """The followers held on stale data, who is stale, and what was done about it."""

    stale_s: float
    hold_s: float
    held: set[int] = field(default_factory=set)
    stale: dict[int, frozenset[int]] = field(default_factory=dict)
    stale_events: list[tuple[float, int, int]] = field(default_factory=list)  # (t_sim, follower, neighbour)
    holds: int = 0  # follower HOLDs on stale data
    resumes: int = 0  # ... and recoveries from them
    reengaged: int = 0  # OFFBOARD re-entries after an onboard failsafe (gcs.service.lifecycle)

    def note(self, i: int, f: Freshness, heard: Mapping[int, NeighbourData], t_now_s: float,
             link: MavlinkLink) -> None:
        """Report newly stale neighbours of follower i; carry out a HOLD verdict."""
        for j in f.stale - self.stale.get(i, frozenset()):
            log.warning("follower %d: neighbour %d stale (age %.2f s sim > %.2f s): extrapolating its plan",
                        i, j, t_now_s - heard[j].t_s if j in heard else math.inf, self.stale_s)
            self.stale_events.append((t_now_s, i, j))
        self.stale[i] = f.stale
        if f.verdict is FreshVerdict.HOLD:
            log.error("follower %d: neighbour data %.2f s old (> %.2f s): HOLD until it is fresh again", i,
                      f.worst_age_s, self.hold_s)
            self.held.add(i)
            self.holds += 1
            try:
                link.set_mode(FlightMode.HOLD)
            except LINK_ERRORS as e:
                log.error("follower %d: HOLD failed: %s", i, e)

    def flagged(self, s: int) -> bool:
        """Vehicle s is held, or has a stale neighbour (the viewers' NEIGHBOUR_STALE)."""
        return bool(self.stale.get(s)) or s in self.held

    def resumed(self, i: int, t_k: float) -> None:
        self.held.discard(i)
        self.resumes += 1
