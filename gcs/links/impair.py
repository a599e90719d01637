"""Simulated link faults: loss, delay and jitter of datagrams, loss windows and partitions.

Pure and clock-free: :class:`Impairment` is one link's settings, :class:`Impairer` draws
each datagram's fate from a seeded generator (so a seed gives the same losses and delays
every time), and :class:`FaultSchedule` says which impairment holds on which link at a
simulated time (the base flags, the scenario's loss windows and partitions). Used by the
MAVLink link proxy (``sitl.linkproxy``), the service's neighbour inbox
(``gcs.service.neighbours``) and the offline runner. Delays are simulated seconds: the
same run at another speed-up sees the same network. docs/faults.md.
"""

from __future__ import annotations

import heapq
import math
import random
from dataclasses import dataclass, field

from vehicles.checks import check_numbers

__all__ = ["Impairment", "Impairer", "LossWindow", "Partition", "FaultSchedule", "NO_IMPAIRMENT",
           "DelayLine", "MAX_DELAY_S"]

MAX_DELAY_S = 5.0  # a delay (plus jitter) beyond this is refused: nothing here models a satellite


@dataclass(frozen=True)
class Impairment:
    """What one direction of a link does to each datagram: lost with probability ``loss``
    (a fraction: 0.2 is 20 %), else delivered ``delay_s`` +- ``jitter_s`` later (uniform;
    never negative), in simulated seconds."""

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self) -> None:
        check_numbers(self, "loss", at_least=0.0, at_most=1.0)
        check_numbers(self, "delay_s", "jitter_s", at_least=0.0, at_most=MAX_DELAY_S)
        if self.jitter_s > self.delay_s:
            raise ValueError(f"jitter {self.jitter_s * 1e3:g} ms exceeds the delay {self.delay_s * 1e3:g} ms "
                             f"(a datagram cannot arrive before it was sent)")
        if self.delay_s + self.jitter_s > MAX_DELAY_S:
            raise ValueError(f"delay + jitter beyond {MAX_DELAY_S:g} s")

    @property
    def active(self) -> bool:
        return self.loss > 0.0 or self.delay_s > 0.0

    def describe(self) -> str:
        return f"loss {100 * self.loss:g} %, delay {1e3 * self.delay_s:g} +- {1e3 * self.jitter_s:g} ms"


NO_IMPAIRMENT = Impairment()


class Impairer:
    """One direction of one link: :meth:`fate` of each datagram, from its own seeded stream."""

    def __init__(self, seed: int | str) -> None:
        self._rng = random.Random(str(seed))
        self.sent = 0
        self.dropped = 0

    def fate(self, imp: Impairment) -> float | None:
        """None: the datagram is lost; else its delay in simulated seconds. Two draws per
        datagram whatever the settings, so a seed's sequence does not depend on them."""
        u_loss, u_delay = self._rng.random(), self._rng.random()
        self.sent += 1
        if u_loss < imp.loss:
            self.dropped += 1
            return None
        return max(0.0, imp.delay_s + (2.0 * u_delay - 1.0) * imp.jitter_s)


@dataclass(frozen=True)
class LossWindow:
    """From ``t0_s`` to ``t1_s`` (scenario time) links touching ``agents`` (all if empty) get
    ``impairment`` instead of the base one: on the MAVLink links (``mavlink``) and/or the
    neighbour links (``neighbour``)."""

    t0_s: float
    t1_s: float
    impairment: Impairment
    agents: frozenset[int] = frozenset()
    mavlink: bool = True
    neighbour: bool = True

    def __post_init__(self) -> None:
        check_numbers(self, "t0_s", at_least=0.0)
        check_numbers(self, "t1_s", above=self.t0_s)

    def covers(self, t_s: float, *ids: int) -> bool:
        return self.t0_s <= t_s < self.t1_s and (not self.agents or any(i in self.agents for i in ids))

    def describe(self) -> str:
        links = "every" if self.mavlink and self.neighbour else "MAVLink" if self.mavlink else "neighbour"
        who = f" touching agents {sorted(self.agents)}" if self.agents else ""
        i = self.impairment
        delay = f", {i.delay_s * 1e3:g} +- {i.jitter_s * 1e3:g} ms" if i.delay_s else ""
        return (f"loss {i.loss * 100:g} %{delay} on {links} link{who} "
                f"from t = {self.t0_s:g} s to {self.t1_s:g} s")


@dataclass(frozen=True)
class Partition:
    """From ``t0_s`` to ``t1_s`` agents in different ``groups`` hear nothing of each other on
    the neighbour links (agents in no group hear everyone)."""

    t0_s: float
    t1_s: float
    groups: tuple[frozenset[int], ...]

    def __post_init__(self) -> None:
        check_numbers(self, "t0_s", at_least=0.0)
        check_numbers(self, "t1_s", above=self.t0_s)
        seen: set[int] = set()
        for g in self.groups:
            if seen & g:
                raise ValueError(f"partition groups overlap in agents {sorted(seen & g)}")
            seen |= g
        if len(self.groups) < 2:
            raise ValueError("a partition needs at least two groups of agents")

    def describe(self) -> str:
        groups = " | ".join(str(sorted(g)) for g in self.groups)
        return f"partition {groups} of the neighbour links from t = {self.t0_s:g} s to {self.t1_s:g} s"

    def separates(self, t_s: float, a: int, b: int) -> bool:
        if not self.t0_s <= t_s < self.t1_s:
            return False
        ga = next((g for g in self.groups if a in g), None)
        gb = next((g for g in self.groups if b in g), None)
        return ga is not None and gb is not None and ga is not gb


@dataclass(frozen=True)
class FaultSchedule:
    """Every link's impairment at a scenario time: the base settings (``--link-*`` for the
    MAVLink links, ``--neighbour-*`` for the neighbour links), loss windows and partitions."""

    mavlink: Impairment = NO_IMPAIRMENT
    neighbour: Impairment = NO_IMPAIRMENT
    windows: tuple[LossWindow, ...] = ()
    partitions: tuple[Partition, ...] = ()
    seed: int = 0

    @property
    def active(self) -> bool:
        return bool(self.mavlink.active or self.neighbour.active or self.windows or self.partitions)

    @property
    def mavlink_active(self) -> bool:
        return self.mavlink.active or any(w.mavlink for w in self.windows)

    @property
    def neighbour_active(self) -> bool:
        return self.neighbour.active or any(w.neighbour for w in self.windows) or bool(self.partitions)

    def mavlink_at(self, t_s: float, sysid: int) -> Impairment:
        """Vehicle ``sysid``'s MAVLink link (both directions) at scenario time ``t_s``."""
        for w in self.windows:
            if w.mavlink and w.covers(t_s, sysid):
                return w.impairment
        return self.mavlink

    def neighbour_at(self, t_s: float, sender: int, receiver: int) -> Impairment | None:
        """The neighbour link sender -> receiver at ``t_s``; None: cut by a partition."""
        if any(p.separates(t_s, sender, receiver) for p in self.partitions):
            return None
        for w in self.windows:
            if w.neighbour and w.covers(t_s, sender, receiver):
                return w.impairment
        return self.neighbour

    def with_base(self, mavlink: Impairment, neighbour: Impairment, seed: int | None = None) -> FaultSchedule:
        return FaultSchedule(mavlink, neighbour, self.windows, self.partitions, self.seed if seed is None else seed)


@dataclass
class DelayLine:
    """Datagrams in flight, in delivery order: ``put(due, item)``, ``due(now)`` pops the
    delivered ones (a FIFO per equal due time; not thread-safe)."""

    _items: list[tuple[float, int, object]] = field(default_factory=list)
    _n: int = 0

    def put(self, due: float, item: object) -> None:
        heapq.heappush(self._items, (due, self._n, item))
        self._n += 1

    def pop_due(self, now: float) -> list[object]:
        out = []
        while self._items and self._items[0][0] <= now:
            out.append(heapq.heappop(self._items)[2])
        return out

    @property
    def next_due(self) -> float:
        return self._items[0][0] if self._items else math.inf

    def __len__(self) -> int:
        return len(self._items)

