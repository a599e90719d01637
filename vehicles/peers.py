"""A vehicle's peers: who gets its telemetry, and how much work each may cause it.

The bounds (docs/mavlink.md, "Bounded work"):

- every address that sent a datagram in the last ``PEER_TIMEOUT_S`` (wall) is a peer and is
  streamed to; there are at most ``MAX_PEERS``. A new address when the table is full evicts
  the peer heard from least recently, but never one that sent a validly signed message in
  the last ``PEER_TIMEOUT_S`` (the signed ground station); if every peer is such, the
  newcomer is refused and its datagram dropped. ``--out`` endpoints are always served and
  never evicted (they are not counted against the cap);
- every sender has a token bucket: ``PEER_RATE_MSGS_S`` messages a second, at most
  ``PEER_BURST_MSGS`` at once; messages beyond it are dropped without being parsed;
- every sender has at most one parameter list in progress (its cursor lives here), starts
  one at most every ``PARAM_LIST_INTERVAL_S``, and at most ``MAX_LISTS`` lists are in
  progress at once over all senders (one sender with many source ports gets no more).

No MAVLink here: addresses, wall times and counts.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

__all__ = ["Addr", "Peer", "PeerTable", "MAX_PEERS", "PEER_TIMEOUT_S", "PEER_RATE_MSGS_S", "PEER_BURST_MSGS",
           "MAX_LISTS", "PARAM_LIST_INTERVAL_S"]

Addr = tuple[str, int]

MAX_PEERS = 32
PEER_TIMEOUT_S = 10.0  # wall seconds of silence after which a peer is no longer served
PEER_RATE_MSGS_S = 500.0  # messages a second each sender may have handled (wall)
PEER_BURST_MSGS = 500.0  # ... and at once
MAX_LISTS = 4  # parameter lists in progress at once, over all senders
PARAM_LIST_INTERVAL_S = 1.0  # wall seconds between two lists a sender may start


@dataclass(slots=True)
class Peer:
    """One sender: when it was heard, its message budget, its parameter list in progress."""

    addr: Addr
    last_wall_s: float
    tokens: float
    refill_wall_s: float
    pinned: bool = False  # an --out endpoint: always served, never evicted
    signed_wall_s: float = -math.inf  # when it last sent a validly signed message
    param_next: int | None = None  # index of the next PARAM_VALUE of a list in progress
    param_due_wall_s: float = 0.0  # when the next values of that list may go
    list_wall_s: float = -math.inf  # when it last started a list


class PeerTable:
    """The peers of one vehicle (plus its ``--out`` endpoints), bounded as the module says."""

    def __init__(self, outs: Sequence[Addr] = (), *, max_peers: int = MAX_PEERS,
                 timeout_s: float = PEER_TIMEOUT_S, rate_msgs_s: float = PEER_RATE_MSGS_S,
                 burst_msgs: float = PEER_BURST_MSGS) -> None:
        if max_peers < 1 or not (timeout_s > 0.0 and rate_msgs_s > 0.0 and burst_msgs >= 1.0):
            raise ValueError("a peer table needs max_peers >= 1, timeout > 0, rate > 0 and burst >= 1")
        self.max_peers, self.timeout_s = int(max_peers), float(timeout_s)
        self.rate_msgs_s, self.burst_msgs = float(rate_msgs_s), float(burst_msgs)
        self._pinned = {a: Peer(a, -math.inf, self.burst_msgs, -math.inf, pinned=True) for a in outs}
        self._peers: OrderedDict[Addr, Peer] = OrderedDict()  # least recently heard first
        self.targets: list[Addr] = list(self._pinned)
        self.evicted = 0  # peers evicted for a newcomer, and newcomers refused
        self.lists = 0  # parameter lists in progress

    def __len__(self) -> int:
        """Peers in the table (``--out`` endpoints not counted)."""
        return len(self._peers)

    def __iter__(self) -> Iterator[Peer]:
        yield from self._pinned.values()
        yield from self._peers.values()

    def admit(self, addr: Addr, now: float) -> Peer | None:
        """The sender of a datagram at wall time ``now``: its entry (added if new), or None if
        refused (the table is full of peers that signed recently)."""
        p = self._pinned.get(addr)
        if p is not None:
            p.last_wall_s = now
            return p
        p = self._peers.get(addr)
        if p is not None:
            p.last_wall_s = now
            self._peers.move_to_end(addr)
            return p
        if len(self._peers) >= self.max_peers:
            victim = next((q for q in self._peers.values() if now - q.signed_wall_s > self.timeout_s), None)
            self.evicted += 1
            if victim is None:
                return None
            self._drop(victim.addr)
        p = self._peers[addr] = Peer(addr, now, self.burst_msgs, now)
        self.targets.append(addr)
        return p

    def allowance(self, p: Peer, now: float) -> int:
        """Messages ``p`` may have handled now (its bucket refilled to ``now``)."""
        if now > p.refill_wall_s:
            p.tokens = min(self.burst_msgs, p.tokens + (now - p.refill_wall_s) * self.rate_msgs_s)
            p.refill_wall_s = now
        return int(p.tokens)

    @staticmethod
    def spend(p: Peer, n: int) -> None:
        p.tokens = max(0.0, p.tokens - n)

    @staticmethod
    def signed(p: Peer, now: float) -> None:
        """``p`` just sent a validly signed message: it is not evicted for the next timeout."""
        p.signed_wall_s = now

    def start_list(self, p: Peer, now: float) -> bool:
        """A PARAM_REQUEST_LIST from ``p`` at wall time ``now``: True if it starts one (False:
        one is in progress, ``p`` started one too recently, or ``MAX_LISTS`` are in progress)."""
        if p.param_next is not None or now - p.list_wall_s < PARAM_LIST_INTERVAL_S or self.lists >= MAX_LISTS:
            return False
        p.param_next, p.param_due_wall_s, p.list_wall_s = 0, 0.0, now
        self.lists += 1
        return True

    def end_list(self, p: Peer) -> None:
        if p.param_next is not None:
            p.param_next = None
            self.lists -= 1

    def prune(self, now: float) -> list[Addr]:
        """Forget the peers silent for longer than the timeout; returns their addresses."""
        stale = [a for a, p in self._peers.items() if now - p.last_wall_s > self.timeout_s]
        for a in stale:
            self._drop(a)
        return stale

    def _drop(self, addr: Addr) -> None:
        p = self._peers.pop(addr)
        self.end_list(p)
        self.targets.remove(addr)
