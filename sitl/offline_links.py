"""Simulated link faults in the offline runner (``mavswarm simulate --link-* --neighbour-*``).

The same schedule and seeded draws as live (:mod:`gcs.links.impair`), on the offline run's
two kinds of link (docs/faults.md, "Offline"):

- **neighbour links**: each state an agent publishes at t_k reaches each other agent
  ``delay`` later, or never (per receiver, as the live neighbour inbox draws it); a follower
  solves on the latest state that has arrived by its t_k;
- **MAVLink links, setpoint direction**: each setpoint goes out ``SETPOINT_COPIES`` times as
  live; when every copy is lost the vehicle gets the service's next keep-alive re-send
  (``RESEND_S`` later, drawn again), or nothing until the next step. Delays cost nothing
  here: live setpoints are timed and sent ahead by the measured transport, so they act at
  t_k if they arrive at all. The telemetry direction is not modelled offline (the 50 Hz
  stream makes a lost sample one 20 ms older sample).
"""

from __future__ import annotations

from gcs.control.follower_mpc import NeighbourData
from gcs.links.impair import DelayLine, FaultSchedule, Impairer
from gcs.service.setpoints import SETPOINT_COPIES

__all__ = ["OfflineLinks", "RESEND_S"]

RESEND_S = 0.12  # sim s: the live keep-alive re-sends an unanswered setpoint about this often


class OfflineLinks:
    """Per receiver, what arrived of the neighbours' states; per vehicle, setpoint fates."""

    def __init__(self, schedule: FaultSchedule, agents: list[int]) -> None:
        self.schedule = schedule
        self._agents = list(agents)
        self._lines = {r: DelayLine() for r in agents}
        self.heard: dict[int, dict[int, NeighbourData]] = {r: {} for r in agents}
        self._nb: dict[tuple[int, int], Impairer] = {}
        self._sp: dict[int, Impairer] = {}
        self.setpoints_lost = 0
        self.neighbour_lost = 0

    @property
    def neighbour_active(self) -> bool:
        return self.schedule.neighbour_active

    def publish(self, data: NeighbourData, t_s: float) -> None:
        """Agent ``data.sysid`` published at scenario time ``t_s``: queue it for each receiver."""
        for r in self._agents:
            if r == data.sysid:
                continue
            imp = self.schedule.neighbour_at(t_s, data.sysid, r)
            key = (data.sysid, r)
            if key not in self._nb:
                self._nb[key] = Impairer(f"{self.schedule.seed}:neighbour:{data.sysid}->{r}")
            delay = None if imp is None else self._nb[key].fate(imp)
            if delay is None:
                self.neighbour_lost += 1
                continue
            self._lines[r].put(t_s + delay, data)

    def heard_by(self, r: int, t_s: float, start: dict[int, NeighbourData]) -> dict[int, NeighbourData]:
        """What receiver ``r`` has of every agent at ``t_s`` (``start``: the states at rest)."""
        h = self.heard[r]
        for d in self._lines[r].pop_due(t_s + 1e-9):
            assert isinstance(d, NeighbourData)
            if d.sysid not in h or d.t_s >= h[d.sysid].t_s:
                h[d.sysid] = d
        return {**start, **h}

    def setpoint_delay_s(self, sysid: int, t_s: float, period_s: float) -> float | None:
        """When vehicle ``sysid``'s setpoint of t_k arrives after t_k (0: on time), or None: not
        before the next step."""
        imp = self.schedule.mavlink_at(t_s, sysid)
        if sysid not in self._sp:
            self._sp[sysid] = Impairer(f"{self.schedule.seed}:mavlink:{sysid}:to_vehicle")
        imp_draw = self._sp[sysid]
        late = 0.0
        while late < period_s - 1e-9:
            if any(imp_draw.fate(imp) is not None for _ in range(SETPOINT_COPIES)):
                return late
            late += RESEND_S
        self.setpoints_lost += 1
        return None
