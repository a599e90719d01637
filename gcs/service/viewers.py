"""What the formation service puts for viewers: each vehicle's telemetry (only while a viewer
subscribes to it, and less often per vehicle in a big swarm) and the service status."""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

from gcs.links.wire import Failsafe, Role
from gcs.service.outcome import EventKind
from gcs.service.status import ViewerNote, build_status, same_status, viewer_decimation, viewer_telemetry

if TYPE_CHECKING:
    from gcs.service.service import FormationService

__all__ = ["viewer_failsafe", "publish_telemetry", "publish_status", "publish_last"]

log = logging.getLogger(__name__)


def viewer_failsafe(kind: EventKind) -> Failsafe:
    """What the viewers' status table shows for a withdrawn vehicle."""
    if kind in (EventKind.VEHICLE_LOST, EventKind.FAILSAFE_LAND):
        return Failsafe.LINK_LOST
    return Failsafe.OTHER


def publish_telemetry(svc: FormationService, tick: int, all_due: bool = False) -> None:
    """The 10 Hz tick ``tick``: the vehicles due (all of them up to 40, then a share each tick);
    ``all_due``: every vehicle now (the last word before the service exits)."""
    every = 1 if all_due else viewer_decimation(len(svc.all_links))
    for s, link in list(svc.all_links.items()):
        port = svc._ports.get(s)
        if port is None or (tick + s) % every or not port.telemetry_wanted():
            continue  # not due, or no viewer listens: build nothing
        snap = link.telemetry()
        if snap is None:
            continue
        note = svc._notes.get(s, ViewerNote())
        fs = Failsafe.NEIGHBOUR_STALE if svc.failsafes.flagged(s) else Failsafe.NONE
        if s in svc.withdrawn:
            fs = viewer_failsafe(svc.withdrawn[s][1])
        try:
            port.publish_telemetry(viewer_telemetry(snap, Role.LEADER if s == svc.leader_id else Role.FOLLOWER, fs,
                                                    note.solve_s, note.error_m, note.target_enu_m))
        except (RuntimeError, ValueError) as e:
            log.debug("telemetry of %d not sent: %s", s, e)


def publish_status(svc: FormationService, force: bool = False) -> None:
    """The leader's process (the one viewers command) puts its ServiceStatus when it changed,
    and at 1 Hz (docs/zenoh.md)."""
    if svc.leader_id not in svc.hosted:
        return
    st = svc.state
    link = svc.links.get(svc.leader_id)
    snap = link.telemetry() if link is not None else None
    status = build_status(st.phase, st.info, svc.config.speedup_hint, svc.config.scenario_name,
                          st.formation, snap.t_sim_s if snap is not None else 0.0)
    now = time.monotonic()
    if force or not same_status(status, svc._status_sent) or now - svc._status_wall_s >= 1.0:
        try:
            svc.bus.publish_service_status(status)
        except (RuntimeError, ValueError) as e:  # e.g. the bus closed at shutdown: viewers lose a status
            log.debug("service status not sent: %s", e)
            return
        svc._status_sent, svc._status_wall_s = status, now


def publish_last(svc: FormationService) -> None:
    """Before the bus closes: the status and every vehicle's telemetry as they are now, so a
    viewer's last picture is the end (landed and disarmed), not the tick before it."""
    publish_telemetry(svc, 0, all_due=True)
    publish_status(svc, force=True)  # after: a viewer redraws its phase line on a status
