"""What the formation service tells viewers about itself: a :class:`ServiceStatus` built from
its phase, info pattern, speed-up, scenario name and formation (docs/zenoh.md, kind 6).

Pure (no I/O, no clock): the service calls :func:`build_status` and publishes the result
when it differs from the last one it put (``same_status``), and at 1 Hz.
"""

from __future__ import annotations

from dataclasses import replace

from gcs.control.follower_mpc import InfoPattern
from gcs.control.formation import Formation
from gcs.links.codec import InfoPattern as WireInfo
from gcs.links.status_codec import MAX_SCENARIO_BYTES, ServicePhase, ServiceStatus
from gcs.service_commands import Phase

__all__ = ["build_status", "same_status", "WIRE_PHASE"]

WIRE_PHASE = {p: ServicePhase[p.name] for p in Phase}  # same names, wire numbers
_WIRE_INFO = {InfoPattern.FULL: WireInfo.FULL, InfoPattern.LIMITED: WireInfo.LIMITED}


def build_status(phase: Phase, info: InfoPattern, speedup: float, scenario: str,
                 formation: Formation, t_sim_s: float = 0.0) -> ServiceStatus:
    """The status of a service in ``phase`` flying ``formation``; a scenario name longer
    than the wire's 64 bytes is cut (at a character boundary)."""
    name = scenario.encode("utf-8")[:MAX_SCENARIO_BYTES].decode("utf-8", errors="ignore")
    slots = tuple((f, tuple(float(v) for v in formation.slot(f))) for f in formation.followers)
    edges = tuple((e.follower, e.neighbour) for e in formation.edges)
    return ServiceStatus(WIRE_PHASE[phase], _WIRE_INFO[InfoPattern(info)], speedup, name,
                         formation.leader, slots, edges, t_sim_s=t_sim_s)


def same_status(a: ServiceStatus | None, b: ServiceStatus | None) -> bool:
    """Equal but for seq and time: no change worth an immediate put."""
    if a is None or b is None:
        return a is b
    return replace(a, seq=0, t_sim_s=0.0) == replace(b, seq=0, t_sim_s=0.0)
