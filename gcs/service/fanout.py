"""One MAVLink request to every vehicle at once, within one deadline, and sampling waits
that give way to a stop request.

A request (LAND, HOLD, a parameter) waits for its answer with retries: 1.5 s per vehicle
when one does not answer. Asked one vehicle after the other, a swarm of a hundred on an
overloaded machine took minutes to land and ignored Ctrl-C meanwhile; asked all at once it
takes about one request's time, and the caller's deadline bounds it whatever the vehicles do.
"All at once" is at most ``REQUEST_THREADS`` short-lived threads taking the vehicles in turn:
with a thread per vehicle, 250 threads contending for the GIL starved the side thread that
keeps the setpoint streams alive (each thread gets the GIL about once per N switch
intervals), and vehicles already switched to OFFBOARD hit their offboard-loss failsafe
while the rest were being asked.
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
REQUEST_THREADS = 16  # threads asking the vehicles of one swarm-wide request (each waits on its answer)


def each_link(links: Mapping[int, MavlinkLink], request: Callable[[int, MavlinkLink], object], deadline_s: float,
              what: str) -> dict[int, str]:
    """``request(sysid, link)`` for every link, ``REQUEST_THREADS`` at a time; waits at most
    ``deadline_s`` (wall) for all of them (a vehicle not asked by then is not asked). Returns
    sysid -> the error of each that failed or had not answered in time (logged), so the
    caller knows who did not get it."""
    errors: dict[int, str] = {}
    done: set[int] = set()
    lock = threading.Lock()
    todo = iter(list(links.items()))
    end = time.monotonic() + deadline_s

    def work() -> None:
        while time.monotonic() < end:
            with lock:
                item = next(todo, None)
            if item is None:
                return
            s, link = item
            try:
                request(s, link)
            except LINK_ERRORS as e:
                with lock:
                    errors[s] = str(e) or type(e).__name__
            with lock:
                done.add(s)

    threads = [threading.Thread(target=work, name=f"{what}-{k}", daemon=True)
               for k in range(min(REQUEST_THREADS, len(links)))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(max(0.0, end - time.monotonic()))
    with lock:
        for s in links:
            if s not in done:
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
