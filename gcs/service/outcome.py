"""How a run ended: its exit code and the events that decided it (docs/faults.md, "Exit codes").

:class:`RunOutcome` collects what the service noticed and did (a vehicle lost, landed or
taken over by someone else, an onboard failsafe, an agent gone, the orphans re-targeted or
held, the faults carried out) with the time it happened; its :attr:`RunOutcome.exit_code`
is the most severe one's. Thread-safe: the control thread and the Zenoh threads add events.
"""

from __future__ import annotations

import enum
import logging
import threading
from dataclasses import dataclass
from typing import Any

from gcs.faults import FaultRecord

__all__ = ["ExitCode", "EventKind", "RunEvent", "RunOutcome"]

log = logging.getLogger(__name__)


class ExitCode(enum.IntEnum):
    """The exit codes of ``mavswarm formation`` / ``demo`` (``mavswarm sitl``'s own are 3-5)."""

    OK = 0  # every vehicle flew the scenario to its end (or the operator landed it)
    ERROR = 1  # the run could not start or go on: no vehicle, START refused, no data of the leader
    # 2: bad arguments or input (mavswarm.cli)
    AGENT_LOST = 10  # an agent's process went away (its orphans re-targeted; the followers held for the leader)
    FAILSAFE = 11  # a vehicle's onboard failsafe fired (setpoints lost -> HOLD, ground station lost -> LAND)
    TAKEN_OVER = 12  # someone else landed, disarmed or moved a vehicle out of OFFBOARD
    VEHICLE_LOST = 13  # nothing came from a vehicle for LinkConfig.lost_after_s (its process died)
    SERVICE_KILLED = 14  # a [[fault]] killed the service (``mavswarm demo``)


class EventKind(enum.Enum):
    VEHICLE_LOST = "vehicle_lost"
    VEHICLE_BACK = "vehicle_back"
    DISARMED = "disarmed_by_other"
    LANDED = "landed_by_other"
    MODE_CHANGED = "mode_changed_by_other"
    FAILSAFE_HOLD = "failsafe_hold"
    FAILSAFE_LAND = "failsafe_land"
    AGENT_LOST = "agent_lost"
    RETARGETED = "retargeted"
    FOLLOWERS_HELD = "followers_held"
    FAULT = "fault"


_CODE = {
    EventKind.VEHICLE_LOST: ExitCode.VEHICLE_LOST,
    EventKind.DISARMED: ExitCode.TAKEN_OVER, EventKind.LANDED: ExitCode.TAKEN_OVER,
    EventKind.MODE_CHANGED: ExitCode.TAKEN_OVER,
    EventKind.FAILSAFE_HOLD: ExitCode.FAILSAFE, EventKind.FAILSAFE_LAND: ExitCode.FAILSAFE,
    EventKind.AGENT_LOST: ExitCode.AGENT_LOST,
}


@dataclass(frozen=True)
class RunEvent:
    kind: EventKind
    t_s: float  # scenario time (run.csv's t_s) when it was noticed
    sysid: int | None
    text: str

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind.value, "t_s": round(self.t_s, 3), "sysid": self.sysid, "text": self.text}


class RunOutcome:
    """The run's events, its fault records, and the exit code they make."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.events: list[RunEvent] = []
        self.faults: list[FaultRecord] = []

    def add(self, kind: EventKind, t_s: float, sysid: int | None, text: str) -> RunEvent:
        ev = RunEvent(kind, t_s, sysid, text)
        with self._lock:
            self.events.append(ev)
            for f in self.faults:  # a fault's effect: what then happened to what it concerns
                if f.t_s <= t_s + 1e-9 and f.concerns(sysid):
                    f.effect.append(f"t = {t_s:.2f} s: {text}")
        level = logging.ERROR if kind in _CODE and _CODE[kind] >= ExitCode.TAKEN_OVER else logging.WARNING
        log.log(level, "t = %.2f s: %s", t_s, text)
        return ev

    def fault(self, record: FaultRecord) -> FaultRecord:
        with self._lock:
            self.faults.append(record)
        log.warning("fault at t = %.2f s: %s (by %s)", record.t_s, record.what, record.by)
        return record

    def count(self, kind: EventKind) -> int:
        with self._lock:
            return sum(1 for e in self.events if e.kind is kind)

    def exit_code(self, base: int = 0) -> int:
        """The most severe of ``base`` (the service's own: 0, or 1 when it could not run) and the
        events' codes (the higher, the worse)."""
        with self._lock:
            worst = max((_CODE[e.kind] for e in self.events if e.kind in _CODE), default=ExitCode.OK)
        return max(int(base), int(worst))

    def to_json(self) -> dict[str, Any]:
        with self._lock:
            return {"events": [e.to_json() for e in self.events], "faults": [f.to_json() for f in self.faults]}

