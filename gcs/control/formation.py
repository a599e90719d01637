"""The formation: who follows whom, and at which offset (the paper's d_ij and N_i), as data.

SIGN CONVENTION (read this before you set an offset)
----------------------------------------------------
An edge ``(i, j, d_ij)`` means: follower ``i`` keeps ``p_i = p_j + d_ij`` in world ENU metres,
i.e. ``d_ij`` is where ``i`` sits *as seen from its neighbour j*. The paper's eq. (15) prints
``y_i - y_j + d_ij``, which would put its followers 2 m *below* a leader that starts on the
ground (infeasible with z >= 0); docs/paper.md ('decisions') reads it as ``y_i - y_j - d_ij``.
So in Example One ``d_21 = [2, 0, 2]`` puts follower 2 at +2 m east and 2 m *above* the leader.

Agents are MAVLink system ids. The leader (default sysid 1) runs P1 only and has no edges;
followers run P2/P3 against their neighbours, which may be the leader or other followers.
Each follower's slot relative to the leader, ``d_i``, is the sum of the offsets along any
path to the leader; all paths must agree (within ``tolerance_m``) or the formation is
contradictory and rejected. The formation error docs/metrics.md measures is
``|p_i - (p_leader + d_i)|``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from vehicles.checks import is_real

__all__ = ["FormationEdge", "Formation", "paper_formation", "formation_from_slots", "v_formation"]

_MAX_SYSID = 255


def _vec3(value: Sequence[float] | np.ndarray, what: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"{what} must be a 3-vector (ENU metres), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite, got {arr.tolist()}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True, slots=True)
class FormationEdge:
    """Follower ``follower`` keeps ``p_follower = p_neighbour + offset_enu_m`` (see module doc)."""

    follower: int
    neighbour: int
    offset_enu_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        for name in ("follower", "neighbour"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= int(v) <= _MAX_SYSID:
                raise ValueError(f"FormationEdge.{name} must be a MAVLink sysid in 1..255, got {v!r}")
        if self.follower == self.neighbour:
            raise ValueError(f"FormationEdge: self-loop on agent {self.follower}")
        object.__setattr__(self, "offset_enu_m",
                           _vec3(self.offset_enu_m, f"offset d_{self.follower}{self.neighbour}"))

    @property
    def offset(self) -> np.ndarray:
        return np.array(self.offset_enu_m)


@dataclass(frozen=True)
class Formation:
    """A validated neighbour graph with offsets; slots ``d_i`` are derived when built.

    Raises ValueError on unknown agents, self-loops, duplicate edges, edges out of the
    leader, non-finite offsets, a follower with no path to the leader, or offsets that
    disagree along different paths by more than ``tolerance_m``.
    """

    agents: tuple[int, ...]
    edges: tuple[FormationEdge, ...]
    leader: int = 1
    tolerance_m: float = 1e-6
    _slots: dict[int, tuple[float, float, float]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        agents = tuple(int(a) for a in self.agents)
        edges = tuple(e if isinstance(e, FormationEdge) else FormationEdge(*e) for e in self.edges)
        object.__setattr__(self, "agents", agents)
        object.__setattr__(self, "edges", edges)
        if not (isinstance(self.tolerance_m, (int, float)) and math.isfinite(self.tolerance_m)
                and self.tolerance_m >= 0.0):
            raise ValueError(f"Formation.tolerance_m must be finite and >= 0, got {self.tolerance_m!r}")
        if len(set(agents)) != len(agents):
            raise ValueError(f"Formation: duplicate agent ids in {agents}")
        for a in agents:
            if not 1 <= a <= _MAX_SYSID:
                raise ValueError(f"Formation: agent id {a} is not a MAVLink sysid in 1..255")
        if self.leader not in agents:
            raise ValueError(f"Formation: leader {self.leader} is not among the agents {agents}")
        seen: set[tuple[int, int]] = set()
        for e in edges:
            for who in (e.follower, e.neighbour):
                if who not in agents:
                    raise ValueError(f"Formation: edge {e.follower}->{e.neighbour} names unknown agent {who}")
            if e.follower == self.leader:
                raise ValueError(f"Formation: the leader {self.leader} runs P1 only and keeps no offset "
                                 f"(edge {e.follower}->{e.neighbour})")
            if (e.follower, e.neighbour) in seen:
                raise ValueError(f"Formation: duplicate edge {e.follower}->{e.neighbour}")
            seen.add((e.follower, e.neighbour))
        object.__setattr__(self, "_slots", self._derive_slots(agents, edges))

    def _derive_slots(self, agents: tuple[int, ...],
                      edges: tuple[FormationEdge, ...]) -> dict[int, tuple[float, float, float]]:
        # Breadth-first from the leader over reversed edges: i is reached through j once j is.
        dependants: dict[int, list[FormationEdge]] = {a: [] for a in agents}
        for e in edges:
            dependants[e.neighbour].append(e)
        slots: dict[int, np.ndarray] = {self.leader: np.zeros(3)}
        queue = deque([self.leader])
        while queue:
            j = queue.popleft()
            for e in dependants[j]:
                if e.follower not in slots:
                    slots[e.follower] = slots[j] + e.offset
                    queue.append(e.follower)
        missing = [a for a in agents if a not in slots]
        if missing:
            raise ValueError(f"Formation: follower(s) {missing} have no path of edges to the leader "
                             f"{self.leader} (disconnected)")
        for e in edges:
            err = float(np.linalg.norm(slots[e.follower] - (slots[e.neighbour] + e.offset)))
            if err > self.tolerance_m:
                raise ValueError(
                    f"Formation: conflicting offsets: edge {e.follower}->{e.neighbour} "
                    f"d={list(e.offset_enu_m)} disagrees by {err:.3g} m with the slot of {e.follower} "
                    f"({slots[e.follower].tolist()}) derived along another path")
        return {a: _vec3(s, f"slot of {a}") for a, s in slots.items()}

    @property
    def followers(self) -> tuple[int, ...]:
        return tuple(a for a in self.agents if a != self.leader)

    def neighbours(self, follower: int) -> tuple[int, ...]:
        """N_i: the agents whose plans follower ``follower`` needs (in edge order)."""
        self._check_follower(follower)
        return tuple(e.neighbour for e in self.edges if e.follower == follower)

    def offsets(self, follower: int) -> dict[int, np.ndarray]:
        """``{neighbour sysid: d_ij}``: what :class:`FollowerMpc` takes."""
        self._check_follower(follower)
        return {e.neighbour: e.offset for e in self.edges if e.follower == follower}

    def slot(self, agent: int) -> np.ndarray:
        """``d_i``: the agent's target position relative to the leader (zero for the leader)."""
        if agent not in self._slots:
            raise ValueError(f"Formation: unknown agent {agent}")
        return np.array(self._slots[agent])

    def slots(self) -> dict[int, np.ndarray]:
        return {a: np.array(s) for a, s in self._slots.items()}

    def dependants(self, agent: int) -> tuple[int, ...]:
        """The followers that need ``agent``'s state (who ``agent`` must publish to)."""
        if agent not in self._slots:
            raise ValueError(f"Formation: unknown agent {agent}")
        return tuple(e.follower for e in self.edges if e.neighbour == agent)

    def with_offsets(self, follower: int, offsets: Mapping[int, Sequence[float] | np.ndarray]) -> Formation:
        """A new formation where ``follower``'s edges are replaced (validated like a new one)."""
        self._check_follower(follower)
        kept = tuple(e for e in self.edges if e.follower != follower)
        new = tuple(FormationEdge(follower, int(j), _vec3(d, f"offset d_{follower}{j}"))
                    for j, d in offsets.items())
        return Formation(self.agents, kept + new, self.leader, self.tolerance_m)

    def without(self, lost: Iterable[int]) -> Formation:
        """The formation once the agents in ``lost`` are gone (docs/faults.md, "Orphans"): each
        edge to a lost agent is re-targeted to the nearest agents up the graph that are not lost
        (found through lost ones only), with the offset that keeps every slot where it was
        (``d_ik = d_i - d_k``); a follower left with no such agent follows the leader directly.
        The leader cannot be lost (nothing is up the graph from it)."""
        gone = {int(a) for a in lost}
        if self.leader in gone:
            raise ValueError(f"Formation.without: the leader {self.leader} cannot be re-targeted around")
        unknown = gone - set(self.agents)
        if unknown:
            raise ValueError(f"Formation.without: unknown agent(s) {sorted(unknown)}")
        if not gone:
            return self
        ups: dict[int, list[int]] = {a: [] for a in self.agents}
        for e in self.edges:
            ups[e.follower].append(e.neighbour)
        slots = {a: np.array(s) for a, s in self._slots.items()}
        edges: list[FormationEdge] = []
        have: set[tuple[int, int]] = set()

        def add(i: int, k: int) -> None:
            if (i, k) not in have and i != k:
                have.add((i, k))
                edges.append(FormationEdge(i, k, _vec3(slots[i] - slots[k], f"offset d_{i}{k}")))

        for e in self.edges:
            if e.neighbour not in gone:
                add(e.follower, e.neighbour)
                continue
            seen, frontier, found = {e.neighbour}, [e.neighbour], list[int]()
            while frontier:
                nxt: list[int] = []
                for j in frontier:
                    for k in ups[j]:
                        if k in seen or k == e.follower:
                            continue
                        seen.add(k)
                        (nxt if k in gone else found).append(k)
                frontier = nxt
            for k in found or [self.leader]:
                add(e.follower, k)
        return Formation(self.agents, tuple(edges), self.leader, self.tolerance_m)

    def _check_follower(self, follower: int) -> None:
        if follower not in self._slots or follower == self.leader:
            raise ValueError(f"Formation: {follower} is not a follower of this formation "
                             f"(followers: {self.followers})")


def paper_formation() -> Formation:
    """Example One/Two: N2 = N3 = {1}; d_21 = [2, 0, 2], d_31 = [-2, 0, 2] (followers above)."""
    return Formation(agents=(1, 2, 3), edges=(
        FormationEdge(2, 1, (2.0, 0.0, 2.0)),
        FormationEdge(3, 1, (-2.0, 0.0, 2.0)),
    ))


def formation_from_slots(slots: Mapping[int, Sequence[float] | np.ndarray], links: Iterable[tuple[int, int]],
                         leader: int = 1) -> Formation:
    """Build a formation from target slots relative to the leader and a list of (i, j) links.

    The offsets follow from the slots, ``d_ij = d_i - d_j``, so the result is consistent
    by construction. ``slots`` must hold every agent; the leader's slot must be zero.
    """
    full = {int(a): np.array(_vec3(s, f"slot of {a}")) for a, s in slots.items()}
    if leader not in full:
        full[leader] = np.zeros(3)
    if np.linalg.norm(full[leader]) > 0.0:
        raise ValueError(f"formation_from_slots: the leader's slot must be zero, got {full[leader].tolist()}")
    edges = []
    for i, j in links:
        for who in (i, j):
            if who not in full:
                raise ValueError(f"formation_from_slots: link ({i}, {j}) names unknown agent {who}")
        edges.append(FormationEdge(int(i), int(j), tuple(full[i] - full[j])))
    return Formation(agents=tuple(sorted(full)), edges=tuple(edges), leader=leader)


def v_formation(n_followers: int = 10, spacing_m: float = 2.0, height_m: float = 2.0,
                cross_links: bool = True, leader: int = 1, stride: int = 1) -> Formation:
    """A V of followers trailing the leader (toward -y) and above it, with follower chains.

    Followers get sysids leader+1 .. leader+n, alternating right/left arms. The r-th follower
    of an arm (r = 1, 2, ...) sits at ``[side * r * spacing, -r * spacing, height]`` from the
    leader (side = +1 east arm, -1 west arm; the V opens toward -y). Rank 1 links to the
    leader, rank r to rank r-1 of its arm (a follower nearer the leader); with ``stride`` s,
    ranks 1..s link to the leader and rank r to rank r-s (long arms, fewer hops). With
    ``cross_links`` the two followers of the same rank also link to each other (extra
    follower-follower edges, both ways), so the graph is not a tree.
    """
    if isinstance(n_followers, bool) or not isinstance(n_followers, int) or not 1 <= n_followers <= _MAX_SYSID - leader:
        raise ValueError(f"v_formation: n_followers must be an int in 1..{_MAX_SYSID - leader}, got {n_followers!r}")
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"v_formation: stride must be an int >= 1, got {stride!r}")
    if not (is_real(spacing_m) and is_real(height_m) and spacing_m > 0.0):
        raise ValueError(f"v_formation: need a finite spacing_m > 0 and a finite height_m, got {spacing_m!r}, "
                         f"{height_m!r}")
    slots: dict[int, tuple[float, float, float]] = {leader: (0.0, 0.0, 0.0)}
    links: list[tuple[int, int]] = []
    arms: dict[int, list[int]] = {+1: [], -1: []}  # each arm's followers, rank 1 first
    rank_members: dict[int, list[int]] = {}
    for k in range(n_followers):
        sysid = leader + 1 + k
        side = +1 if k % 2 == 0 else -1
        rank = k // 2 + 1
        slots[sysid] = (side * rank * spacing_m, -rank * spacing_m, height_m)
        arm = arms[side]
        links.append((sysid, arm[rank - 1 - stride] if rank > stride else leader))
        arm.append(sysid)
        rank_members.setdefault(rank, []).append(sysid)
    if cross_links:
        for members in rank_members.values():
            if len(members) == 2:
                a, b = members
                links += [(a, b), (b, a)]
    return formation_from_slots(slots, links, leader=leader)
