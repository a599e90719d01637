"""What the viewer shows of a vehicle and of the service, derived from telemetry and status.

One place for the rules every view (the status table, the plots, the scene's labels) uses,
so they never disagree:

- a vehicle is *on the ground* when it reports ON_GROUND (the autopilot disarmed after
  touch-down and idles), or is disarmed below ``GROUND_Z_M``;
- its controller's figures (solve time, tracking or formation error) are *current* only
  while the formation service flies it: it is in OFFBOARD and the service's phase is
  RUNNING (or no status has come). Otherwise they are the last values of a run that has
  ended or paused, and are not shown;
- a failsafe is not shown for a vehicle disarmed on the ground (e.g. NEIGHBOUR_STALE, which
  the service keeps reporting for a follower it stopped flying);
- the phase shown is the service's, except that LANDING reads *landed* once every vehicle
  is on the ground (the service's status may lag the vehicles).
"""

from __future__ import annotations

from collections.abc import Mapping

from gcs.links.wire import Failsafe, Telemetry, WireMode
from gcs.links.wire.status import ServicePhase, ServiceStatus

__all__ = ["GROUND_Z_M", "on_ground", "controlled", "shown_failsafe", "phase_text"]

GROUND_Z_M = 0.3  # below this a disarmed vehicle is on the ground (ENU z, the ground is 0)


def on_ground(t: Telemetry) -> bool:
    """Landed: ON_GROUND, or disarmed below GROUND_Z_M."""
    return t.mode is WireMode.ON_GROUND or (not t.armed and t.p_enu_m[2] < GROUND_Z_M)


def controlled(t: Telemetry, status: ServiceStatus | None) -> bool:
    """True while the service's controller flies ``t`` (so its solve time and error are live)."""
    if t.mode is not WireMode.OFFBOARD or not t.armed:
        return False
    return status is None or status.phase is ServicePhase.RUNNING


def shown_failsafe(t: Telemetry) -> Failsafe:
    """The failsafe to show: NONE for a vehicle disarmed on the ground."""
    return Failsafe.NONE if on_ground(t) and not t.armed else t.failsafe


def phase_text(status: ServiceStatus, telem: Mapping[int, Telemetry]) -> str:
    """The service's phase in lower case; LANDING becomes "landed" once every vehicle that
    sends telemetry is on the ground."""
    if status.phase is ServicePhase.LANDING and telem and all(on_ground(t) for t in telem.values()):
        return "landed"
    return status.phase.name.lower()
