"""Which message of a sender is the latest: the bus's acceptance rule (docs/zenoh.md,
"Receiving rules"), a pure function so that every case is a unit test.

A message is newer than the one held when its (t_sim_s, seq) is larger, stamp first: the
stamp is the swarm's shared simulated time, so a sender that restarts (seq from 0 again)
is newer at once, and a forged jump in seq wins only against messages of the same stamp.
A receiver with its own clock of the swarm's sim time (the formation service: its vehicles')
refuses a stamp more than ``limit_s`` ahead of it, and lets any message within the limit
displace a held one that is beyond it (taken before the clock was known): so no message
can hold a sender's place for longer than that, whatever it claims. A receiver without a
clock (a viewer) orders by (stamp, seq) alone: a bound anchored on the stamps it accepted
would refuse every message after a pause longer than the bound.
"""

from __future__ import annotations

from enum import Enum
from typing import Protocol

__all__ = ["Verdict", "Stamped", "judge", "STAMP_AHEAD_LIMIT_S"]

# A sender stamps at most a step's lead (0.4 s) plus one period T (0.3 s) ahead of the
# vehicles' clock; a second is about three control periods.
STAMP_AHEAD_LIMIT_S = 1.0


class Verdict(Enum):
    NEWER = "newer"  # take it
    STALE = "stale"  # not newer than what is held: drop, count
    AHEAD = "ahead"  # stamped too far ahead of the receiver's clock: drop, count


class Stamped(Protocol):
    @property
    def t_sim_s(self) -> float: ...
    @property
    def seq(self) -> int: ...


def judge(held: Stamped | None, t_sim_s: float, seq: int, anchor_s: float | None,
          limit_s: float = STAMP_AHEAD_LIMIT_S) -> Verdict:
    """The verdict on a message stamped ``t_sim_s`` with ``seq`` when ``held`` is the sender's
    latest (None: nothing yet) and ``anchor_s`` the receiver's sim time (None: unknown)."""
    if anchor_s is not None:
        if t_sim_s > anchor_s + limit_s:
            return Verdict.AHEAD
        if held is not None and held.t_sim_s > anchor_s + limit_s:
            return Verdict.NEWER  # the held one is beyond the limit: void
    if held is None or (t_sim_s, seq) > (held.t_sim_s, held.seq):
        return Verdict.NEWER
    return Verdict.STALE
