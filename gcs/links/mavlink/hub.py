"""One receive thread for many vehicle links: a selector over their sockets and a timer heap.

A :class:`~gcs.links.mavlink.link.MavlinkLink` made with ``hub=`` starts no thread of its
own: the hub's thread reads its socket when it is readable and runs its timers (HEARTBEAT,
TIMESYNC, liveness) when they are due. Every link keeps its own socket (so a vehicle sees
each link as a peer of its own, as before). Why: a hundred threads each waking for every
datagram of their vehicle cost more in GIL hand-overs than the decoding itself; one thread
serves them all in turn (docs/mavlink.md, "The ground side").

The hub also keeps the **swarm clock**: the latest simulated time any of its vehicles has
stamped a sample with. A link judges its vehicle lost by that clock as well as by wall time
(:func:`gcs.links.mavlink.liveness.is_lost`), so a vehicle whose host was starved of CPU
while the swarm waited for it (lockstep) is not called lost.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import selectors
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from gcs.links.mavlink.link import MavlinkLink

__all__ = ["LinkHub"]

log = logging.getLogger(__name__)

_MAX_SLEEP_S = 0.05  # the thread looks at its timers (and new links) at least this often


class LinkHub:
    """The shared receive thread of many links. Use as a context manager, or ``close()``."""

    def __init__(self, name: str = "mavlink-hub") -> None:
        self._sel = selectors.DefaultSelector()
        self._lock = threading.Lock()
        self._links: dict[int, MavlinkLink] = {}  # id(link) -> link
        self._timers: list[tuple[float, int, int]] = []  # (wake, tie-break, id(link))
        self._seq = itertools.count()
        self._stop = threading.Event()
        self._swarm_sim_s = -math.inf
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # ----- links -----

    def add(self, link: MavlinkLink) -> None:
        with self._lock:
            if self._stop.is_set():
                raise RuntimeError("the link hub is closed")
            self._links[id(link)] = link
            self._sel.register(link._sock, selectors.EVENT_READ, link)
            heapq.heappush(self._timers, (time.monotonic(), next(self._seq), id(link)))

    def remove(self, link: MavlinkLink) -> None:
        """Stop serving ``link`` (its socket is the caller's to close)."""
        with self._lock:
            if self._links.pop(id(link), None) is not None:
                try:
                    self._sel.unregister(link._sock)
                except (KeyError, ValueError, OSError):
                    pass

    @property
    def links(self) -> int:
        with self._lock:
            return len(self._links)

    # ----- the swarm clock -----

    def note_sim_time(self, t_sim_s: float) -> None:
        """A vehicle's sample stamped ``t_sim_s`` came in (called by the links, on this thread)."""
        if t_sim_s > self._swarm_sim_s:
            self._swarm_sim_s = t_sim_s

    @property
    def swarm_sim_s(self) -> float:
        """The latest sim time any vehicle of the hub has stamped (-inf before any)."""
        return self._swarm_sim_s

    # ----- the thread -----

    def close(self) -> None:
        """Stop the thread (the links stay open: close them first). Idempotent."""
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        with self._lock:
            self._sel.close()

    def __enter__(self) -> LinkHub:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            self._service_due(now)
            with self._lock:
                top = self._timers[0][0] if self._timers else now + _MAX_SLEEP_S
            timeout = min(max(0.0, top - now), _MAX_SLEEP_S)
            try:
                ready = self._sel.select(timeout)
            except (OSError, ValueError):  # closed under us
                if self._stop.is_set():
                    return
                time.sleep(0.01)
                continue
            for key, _ in ready:
                link = key.data
                try:
                    link._drain()
                except Exception:  # a bug in one link's handling must not stop the others
                    log.exception("vehicle %d: receive failed", link.sysid)

    def _service_due(self, now: float) -> None:
        due: list[MavlinkLink] = []
        with self._lock:
            while self._timers and self._timers[0][0] <= now:
                _, _, key = heapq.heappop(self._timers)
                link = self._links.get(key)
                if link is not None:
                    due.append(link)
        for link in due:
            try:
                wake = link._service_timers(now)
            except Exception:
                log.exception("vehicle %d: timers failed", link.sysid)
                wake = now + 1.0
            with self._lock:
                if id(link) in self._links:
                    heapq.heappush(self._timers, (min(wake, now + 0.5), next(self._seq), id(link)))
