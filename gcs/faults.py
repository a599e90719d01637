"""Faults as data: what a scenario's ``[[fault]]`` table asks for, and what a run records of them.

A :class:`FaultPlan` is the process faults (:class:`ProcessFault`: kill or stop an agent, a
vehicle or the service at scenario time t) and the link faults (a
:class:`~gcs.links.impair.FaultSchedule`: the ``--link-*`` / ``--neighbour-*`` flags, loss
windows, partitions). Each part is carried out by whoever owns the target (the launcher
for vehicles, the service for its agents and itself, the link proxy and the neighbour
inbox for links) and written to ``metrics.json`` as a :class:`FaultRecord` (what, when,
effect). Parsing and validation of the table: ``sitl.scenarios``; docs/faults.md.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

from gcs.links.impair import FaultSchedule
from vehicles.checks import check_numbers

__all__ = ["FaultKind", "FaultTarget", "ProcessFault", "FaultPlan", "FaultRecord", "NO_FAULTS"]


class FaultKind(enum.Enum):
    KILL = "kill"  # SIGKILL (or, for an agent inside a process, its dead stop)
    STOP = "stop"  # SIGSTOP for duration_s, then SIGCONT
    LOSS = "loss"  # a loss window (link faults: FaultSchedule.windows)
    PARTITION = "partition"  # agents in different groups hear nothing of each other


class FaultTarget(enum.Enum):
    AGENT = "agent"
    VEHICLE = "vehicle"
    SERVICE = "service"


@dataclass(frozen=True)
class ProcessFault:
    """Kill or stop ``target`` (``sysid`` for an agent or a vehicle) at scenario time ``t_s``."""

    kind: FaultKind
    target: FaultTarget
    t_s: float
    sysid: int | None = None
    duration_s: float | None = None  # STOP only: how long (simulated s) until SIGCONT

    def __post_init__(self) -> None:
        if self.kind not in (FaultKind.KILL, FaultKind.STOP):
            raise ValueError(f"a process fault kills or stops, not {self.kind.value}")
        check_numbers(self, "t_s", at_least=0.0)
        if (self.target is FaultTarget.SERVICE) != (self.sysid is None):
            raise ValueError("an agent or vehicle fault names its sysid; a service fault names none")
        if self.kind is FaultKind.STOP:
            if self.duration_s is None:
                raise ValueError("a stop needs duration_s (how long until SIGCONT)")
            check_numbers(self, "duration_s", above=0.0)
        elif self.duration_s is not None:
            raise ValueError("a kill takes no duration_s")

    def describe(self) -> str:
        who = self.target.value if self.sysid is None else f"{self.target.value} {self.sysid}"
        how = "kill" if self.kind is FaultKind.KILL else f"stop for {self.duration_s:g} s"
        return f"{how} {who} at t = {self.t_s:g} s"


@dataclass(frozen=True)
class FaultPlan:
    """A scenario's faults: process faults in time order, and the link schedule."""

    process: tuple[ProcessFault, ...] = ()
    links: FaultSchedule = field(default_factory=FaultSchedule)

    def __post_init__(self) -> None:
        object.__setattr__(self, "process", tuple(sorted(self.process, key=lambda f: f.t_s)))

    @property
    def empty(self) -> bool:
        return not self.process and not self.links.active

    def of(self, target: FaultTarget, sysids: frozenset[int] | None = None) -> tuple[ProcessFault, ...]:
        """The process faults on ``target`` (of these sysids, if given)."""
        return tuple(f for f in self.process if f.target is target
                     and (sysids is None or f.sysid is None or f.sysid in sysids))

    @property
    def solo_vehicles(self) -> frozenset[int]:
        """Vehicles a fault kills or stops: each needs a host process of its own."""
        return frozenset(f.sysid for f in self.of(FaultTarget.VEHICLE) if f.sysid is not None)


NO_FAULTS = FaultPlan()


@dataclass
class FaultRecord:
    """One fault as metrics.json records it: what, when (scenario time; ``at_sim_s`` the
    vehicles' clock), by whom, and its effect (free text, filled as it is seen)."""

    what: str
    t_s: float
    by: str
    at_sim_s: float | None = None
    about: frozenset[int] = frozenset()  # the agents/vehicles whose later events are its effect (empty: all)
    effect: list[str] = field(default_factory=list)

    def concerns(self, sysid: int | None) -> bool:
        return not self.about or (sysid is not None and sysid in self.about)

    def to_json(self) -> dict[str, Any]:
        return {"what": self.what, "t_s": round(self.t_s, 3), "by": self.by,
                "at_sim_s": None if self.at_sim_s is None or not math.isfinite(self.at_sim_s)
                else round(self.at_sim_s, 3), "effect": list(self.effect)}
