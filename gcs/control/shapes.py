"""Big formations: N followers in a V, a grid or a ring, with a neighbour graph of bounded depth.

In a chain every hop adds one sample of delay and its own tracking error, so a V of 100
followers linked rank to rank (50 hops) piles errors up along its arms. Every shape here
keeps the graph's depth (the most edges between a follower and the leader) at about
sqrt(N) (:func:`depth_bound`), whatever N. docs/formations.md draws them.

- ``V``: the V of :func:`gcs.control.formation.v_formation`, rank r linked to rank r - s of
  its arm (s = 1 while the arms are short enough, more for long ones);
- ``GRID``: rows behind the leader, ceil(sqrt(N)) followers to a row; row 0 linked to the
  leader, row r to the follower ahead of it in row r - 1;
- ``RING``: one circle around the leader (arc spacing at least ``spacing_m``); ceil(sqrt(N))
  evenly spread "spokes" linked to the leader, each other follower to its neighbour before
  it on the circle.
"""

from __future__ import annotations

import enum
import math
from collections import deque

from gcs.control.formation import Formation, formation_from_slots, v_formation
from vehicles.checks import is_real

__all__ = ["FormationShape", "shaped_formation", "graph_depth", "depth_bound", "MAX_FOLLOWERS"]

MAX_FOLLOWERS = 249  # with the leader, every MAVLink system id a vehicle may take (1..250)


class FormationShape(enum.Enum):
    V = "v"
    GRID = "grid"
    RING = "ring"


def depth_bound(n_followers: int) -> int:
    """The most hops any shape here puts between a follower and the leader: ceil(sqrt(N)) + 2."""
    return math.ceil(math.sqrt(n_followers)) + 2


def graph_depth(formation: Formation) -> int:
    """The most edges on a follower's shortest path to the leader (1: all linked to it)."""
    dependants: dict[int, list[int]] = {a: [] for a in formation.agents}
    for e in formation.edges:
        dependants[e.neighbour].append(e.follower)
    hops = {formation.leader: 0}
    queue = deque([formation.leader])
    while queue:
        j = queue.popleft()
        for i in dependants[j]:
            if i not in hops:
                hops[i] = hops[j] + 1
                queue.append(i)
    return max(hops.values())


def _check(n_followers: int, spacing_m: float, height_m: float, leader: int) -> None:
    if isinstance(n_followers, bool) or not isinstance(n_followers, int) \
            or not 1 <= n_followers <= MAX_FOLLOWERS + 1 - leader:
        raise ValueError(f"{n_followers!r} followers: only system ids {leader + 1}..{MAX_FOLLOWERS + 1} are free "
                         f"for followers (at most {MAX_FOLLOWERS + 1 - leader}; 251..255 are kept for ground stations)")
    if not (is_real(spacing_m) and is_real(height_m) and spacing_m > 0.0):
        raise ValueError(f"need a finite spacing_m > 0 and a finite height_m, got {spacing_m!r}, {height_m!r}")


def _grid(n: int, spacing_m: float, height_m: float, leader: int) -> Formation:
    cols = math.ceil(math.sqrt(n))
    slots: dict[int, tuple[float, float, float]] = {leader: (0.0, 0.0, 0.0)}
    links: list[tuple[int, int]] = []
    for k in range(n):
        sysid = leader + 1 + k
        row, col = divmod(k, cols)
        slots[sysid] = ((col - (cols - 1) / 2) * spacing_m, -(row + 1) * spacing_m, height_m)
        links.append((sysid, leader if row == 0 else sysid - cols))
    return formation_from_slots(slots, links, leader=leader)


def _ring(n: int, spacing_m: float, height_m: float, leader: int) -> Formation:
    radius = max(spacing_m, n * spacing_m / (2.0 * math.pi))
    spokes = math.ceil(math.sqrt(n))
    hubs = {round(m * n / spokes) for m in range(spokes)}
    slots: dict[int, tuple[float, float, float]] = {leader: (0.0, 0.0, 0.0)}
    links: list[tuple[int, int]] = []
    for k in range(n):
        sysid = leader + 1 + k
        a = -math.pi / 2 + 2.0 * math.pi * k / n  # the first one behind the leader (-y), then anticlockwise
        slots[sysid] = (radius * math.cos(a), radius * math.sin(a), height_m)
        links.append((sysid, leader if k in hubs else sysid - 1))
    return formation_from_slots(slots, links, leader=leader)


def shaped_formation(shape: FormationShape, n_followers: int, spacing_m: float = 2.0, height_m: float = 2.0,
                     leader: int = 1) -> Formation:
    """``n_followers`` (sysids leader+1 ..) in ``shape``, ``spacing_m`` apart, ``height_m``
    above the leader; the graph's depth is at most :func:`depth_bound`."""
    shape = FormationShape(shape)
    _check(n_followers, spacing_m, height_m, leader)
    if shape is FormationShape.GRID:
        return _grid(n_followers, spacing_m, height_m, leader)
    if shape is FormationShape.RING:
        return _ring(n_followers, spacing_m, height_m, leader)
    ranks = math.ceil(n_followers / 2)
    stride = max(1, math.ceil(ranks / depth_bound(n_followers)))
    return v_formation(n_followers, spacing_m=spacing_m, height_m=height_m, cross_links=False, leader=leader,
                       stride=stride)
