"""What a scenario's formation must satisfy, checked when the scenario is built (so a file
is refused at load, with one line naming the entry): slots apart by d_safe, no slot on the
leader, no two followers on one slot, no slot below the ground or off
the simulated map (``MAX_START_M`` of the origin) along the leader's reference.
(Where a *command* may send the swarm is the arena of the service, not this.) ``sitl.scenarios`` calls these:
one validation path for files, built-in scenarios and ``Scenario.with_followers``.
"""

from __future__ import annotations

import math

import numpy as np

from gcs.control.formation import Formation
from gcs.control.references import Reference
from vehicles.frames import MAP_RANGE_M

__all__ = ["MAX_START_M", "SAME_SLOT_M", "check_start_position", "check_slot_separation", "check_slots"]

MAX_START_M = MAP_RANGE_M  # a start this far from the origin (any axis) is refused: the simulated map's range
SAME_SLOT_M = 1e-3  # two slots closer than this are one slot
_SAMPLES_PER_S = 10.0  # the reference is sampled this densely to find where the slots go


def check_start_position(sysid: int, p_enu_m: tuple[float, float, float]) -> None:
    """A vehicle's start: finite, not below the ground, within MAX_START_M of the origin."""
    if not all(math.isfinite(v) for v in p_enu_m):
        raise ValueError(f"vehicle {sysid}: start position must be finite, got {list(p_enu_m)}")
    if p_enu_m[2] < 0.0:
        raise ValueError(f"vehicle {sysid} starts below the ground: z = {p_enu_m[2]} m < 0")
    if max(abs(v) for v in p_enu_m) > MAX_START_M:
        raise ValueError(f"vehicle {sysid}: start position {list(p_enu_m)} m is more than {MAX_START_M:g} m "
                         f"from the origin (the simulated map covers +-{MAX_START_M:g} m)")


def check_slot_separation(formation: Formation, d_safe_m: float) -> None:
    """Refuse a formation in which two slots (the leader's included) are closer than
    ``d_safe_m``: the followers could not keep their separation in formation."""
    slots = formation.slots()
    ids = sorted(slots)
    for k, a in enumerate(ids):
        for b in ids[k + 1:]:
            dist = math.dist(slots[a], slots[b])
            if dist < d_safe_m:
                raise ValueError(f"the slots of agents {a} and {b} are {dist:.2f} m apart, closer than "
                                 f"d_safe = {d_safe_m:.2f} m (move them apart, or set d_safe_m)")


def _edge_of(formation: Formation, follower: int) -> str:
    """``edge #k (i -> j)``: the first [[edge]] entry of ``follower`` (file order)."""
    k, e = next((k, e) for k, e in enumerate(formation.edges) if e.follower == follower)
    return f"edge #{k + 1} ({e.follower} -> {e.neighbour}, offset {list(e.offset_enu_m)})"


def reference_path(reference: Reference, duration_s: float) -> np.ndarray:
    """(n, 3): the reference's positions over [0, duration_s], sampled at 10 Hz (ends included)."""
    n = max(2, int(duration_s * _SAMPLES_PER_S) + 1)
    return np.asarray(reference.sample(np.linspace(0.0, duration_s, n)).p_enu_m, dtype=float)


def check_slots(formation: Formation, reference: Reference, duration_s: float) -> None:
    """Every follower's slot (p_leader_ref(t) + d_i over the run): not the leader's, not another
    follower's, never below the ground, always on the simulated map. ValueError naming the edge."""
    slots = formation.slots()
    leader = formation.leader
    seen: dict[tuple[float, ...], int] = {}
    for i in formation.followers:
        d = slots[i]
        if float(np.linalg.norm(d)) < SAME_SLOT_M:
            raise ValueError(f"{_edge_of(formation, i)}: follower {i}'s slot is the leader's own position "
                             f"(d_{i} = {np.round(d, 3).tolist()} from leader {leader})")
        for key, j in seen.items():
            if math.dist(key, d) < SAME_SLOT_M:
                raise ValueError(f"{_edge_of(formation, i)}: followers {j} and {i} are on one slot "
                                 f"{np.round(d, 3).tolist()} m from the leader")
        seen[tuple(d)] = i
    path = reference_path(reference, duration_s)
    ts = np.linspace(0.0, duration_s, len(path))
    for i in formation.followers:
        p = path + slots[i]
        k = int(np.argmin(p[:, 2]))
        if p[k, 2] < 0.0:
            raise ValueError(f"{_edge_of(formation, i)}: follower {i}'s slot is below the ground: z = "
                             f"{p[k, 2]:.2f} m at t = {ts[k]:.1f} s (the leader's reference at "
                             f"{path[k, 2]:.2f} m + d_z {slots[i][2]:g} m)")
        outside = np.flatnonzero(np.abs(p).max(axis=1) > MAX_START_M)
        if outside.size:
            n = int(outside[0])
            raise ValueError(f"{_edge_of(formation, i)}: follower {i}'s slot "
                             f"{np.round(p[n], 1).tolist()} m at t = {ts[n]:.1f} s is off the simulated map "
                             f"(+-{MAX_START_M:g} m of the origin)")
