"""One MAVLink request to every vehicle at once, within one deadline, and sampling waits
that give way to a stop request.

A request (LAND, HOLD, a parameter) waits for its answer with retries: 1.5 s per vehicle
when one does not answer. Asked one vehicle after the other, a swarm of a hundred on an
overloaded machine took minutes to land and ignored Ctrl-C meanwhile; asked all at once
(one short-lived thread each) it takes one request's time, and the caller's deadline bounds
it whatever the vehicles do.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping

from gcs.links.mavlink.link import MavlinkLink
from gcs.links.mavlink.telemetry import VehicleTelemetry
from gcs.links.mavlink.types import LinkTimeout
from gcs.service.failsafe import LINK_ERRORS

__all__ = ["each_link", "Stopped", "sample_after", "SHUTDOWN_REQUEST_S"]

log = logging.getLogger(__name__)

SHUTDOWN_REQUEST_S = 4.0  # wall: each request to every vehicle at exit (LAND, COM_OF_TIMED) ends within this


def each_link(links: Mapping[int, MavlinkLink], request: Callable[[int, MavlinkLink], object], deadline_s: float,
              what: str) -> dict[int, str]:
    """``request(sysid, link)`` for every link at once; waits at most ``deadline_s`` (wall) for
    all of them. Returns sysid -> the error of each that failed or had not answered in time
    (logged), so the caller knows who did not get it."""
    errors: dict[int, str] = {}
    lock = threading.Lock()

    def one(s: int, link: MavlinkLink) -> None:
        try:
            request(s, link)
        except LINK_ERRORS as e:
            with lock:
                errors[s] = str(e) or type(e).__name__

    threads = {s: threading.Thread(target=one, args=(s, link), name=f"{what}-{s}", daemon=True)
               for s, link in links.items()}
    for t in threads.values():
        t.start()
    end = time.monotonic() + deadline_s
    for t in threads.values():
        t.join(max(0.0, end - time.monotonic()))
    with lock:
        for s, t in threads.items():
            if t.is_alive():
                errors.setdefault(s, f"no answer within {deadline_s:g} s")
        out = dict(errors)
    for s, e in sorted(out.items()):
        log.error("vehicle %d: %s failed: %s", s, what, e)
    return out


class Stopped(Exception):
    """A stop was requested while the service waited for a sample."""


def sample_after(link: MavlinkLink, t_sim_s: float, stop: threading.Event, slice_s: float = 0.2) -> VehicleTelemetry:
    """The vehicle's first sample newer than ``t_sim_s``, however long its (possibly starved)
    host takes: no wall-clock limit, only ``LinkLost`` (the link's own verdict, in the swarm's
    sim time: :mod:`gcs.links.mavlink.liveness`) or ``Stopped`` ends the wait."""
    while True:
        try:
            return link.wait_telemetry_after(t_sim_s, slice_s)
        except LinkTimeout:
            if stop.is_set():
                raise Stopped from None
