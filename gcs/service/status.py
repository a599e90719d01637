"""What the formation service tells viewers: its :class:`ServiceStatus` (phase, info pattern,
speed-up, scenario, formation; docs/zenoh.md kind 6) and each vehicle's :class:`Telemetry`.

Pure (no I/O, no clock): the service publishes a status when it differs from the last one
it put (``same_status``), and at 1 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from gcs.control.formation import Formation
from gcs.control.info import InfoPattern
from gcs.links.mavlink.telemetry import FlightMode, LandedState, VehicleTelemetry
from gcs.links.wire import Failsafe, Role, Telemetry, WireMode
from gcs.links.wire.status import MAX_SCENARIO_BYTES, ServicePhase, ServiceStatus
from gcs.service.commands import Phase
from vehicles import frames

__all__ = ["build_status", "same_status", "WIRE_PHASE", "ViewerNote", "viewer_telemetry", "wire_mode",
           "viewer_decimation", "VIEWER_RATE_HZ", "VIEWER_BUDGET_PER_S"]

VIEWER_RATE_HZ = 10.0  # each vehicle's viewer telemetry (wall), up to ...
VIEWER_BUDGET_PER_S = 400.0  # ... this many messages a second for the whole swarm (then each less often)

WIRE_PHASE = {p: ServicePhase[p.name] for p in Phase}  # same names, wire numbers


def build_status(phase: Phase, info: InfoPattern, speedup: float, scenario: str,
                 formation: Formation, t_sim_s: float = 0.0) -> ServiceStatus:
    """The status of a service in ``phase`` flying ``formation``; a scenario name longer
    than the wire's 64 bytes is cut (at a character boundary)."""
    name = scenario.encode("utf-8")[:MAX_SCENARIO_BYTES].decode("utf-8", errors="ignore")
    slots = tuple((f, _xyz(formation.slot(f))) for f in formation.followers)
    edges = tuple((e.follower, e.neighbour) for e in formation.edges)
    return ServiceStatus(WIRE_PHASE[phase], InfoPattern(info), speedup, name,
                         formation.leader, slots, edges, t_sim_s=t_sim_s)


def viewer_decimation(n_vehicles: int) -> int:
    """Publish each vehicle's viewer telemetry every this many 10 Hz ticks: 10 Hz each up to
    40 vehicles, then the swarm's VIEWER_BUDGET_PER_S shared (5 Hz each at 80, 2 Hz at 200)."""
    return max(1, math.ceil(n_vehicles * VIEWER_RATE_HZ / VIEWER_BUDGET_PER_S - 1e-9))


def same_status(a: ServiceStatus | None, b: ServiceStatus | None) -> bool:
    """Equal but for seq and time: no change worth an immediate put."""
    if a is None or b is None:
        return a is b
    return replace(a, seq=0, t_sim_s=0.0) == replace(b, seq=0, t_sim_s=0.0)


@dataclass(frozen=True)
class ViewerNote:
    """What viewers are told of one agent besides its telemetry (None: not known yet)."""

    solve_s: float | None = None  # the agent's last solve (wall s)
    error_m: float | None = None  # leader: tracking error; follower: formation error (last logged row)
    target_enu_m: np.ndarray | None = None  # leader: reference; follower: slot


def wire_mode(snap: VehicleTelemetry) -> WireMode:
    if snap.mode is FlightMode.OFFBOARD:
        return WireMode.OFFBOARD
    if snap.mode is FlightMode.TAKEOFF:
        return WireMode.TAKEOFF
    if snap.mode is FlightMode.LAND:
        return WireMode.LAND
    if snap.mode is FlightMode.HOLD:
        return WireMode.ON_GROUND if snap.landed_state is LandedState.ON_GROUND else WireMode.HOLD
    return WireMode.UNKNOWN


def viewer_telemetry(snap: VehicleTelemetry, role: Role, failsafe: Failsafe, solve_s: float | None,
                     error_m: float | None, target_enu_m: np.ndarray | None) -> Telemetry:
    q = frames.quat_normalize(np.asarray(snap.q_wxyz, dtype=float))
    rotors = snap.rotor_rad_s if snap.rotor_rad_s is not None else np.zeros(4)
    w = [max(0.0, float(x)) for x in rotors]
    return Telemetry(snap.sysid, 0, snap.t_sim_s, role, wire_mode(snap), bool(snap.armed), failsafe,
                     _xyz(snap.p_enu_m), (float(q[0]), float(q[1]), float(q[2]), float(q[3])), _xyz(snap.v_enu_m_s),
                     (w[0], w[1], w[2], w[3]),
                     solve_s if solve_s is None or math.isfinite(solve_s) else None,
                     error_m if error_m is None or math.isfinite(error_m) else None,
                     None if target_enu_m is None else _xyz(target_enu_m))


def _xyz(v: ArrayLike) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float)
    return float(a[0]), float(a[1]), float(a[2])
