"""Pure helpers of the formation service (``gcs.service``): telemetry -> model views, the
latency-compensating state prediction, bus messages -> NeighbourData, viewer telemetry.

No sockets and no clocks here; the service passes times in.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Collection, Mapping

import numpy as np

from gcs.agents import leader_state
from gcs.control.follower_mpc import InfoPattern, NeighbourData
from gcs.links.codec import Failsafe, StateFull, StateLimited, Telemetry, WireMode
from gcs.links.keys import Role
from gcs.links.mavlink_telemetry import FlightMode, LandedState, VehicleTelemetry
from vehicles import frames
from vehicles.dynamics import DynamicsModel, KinematicView
from vehicles.plant import Plant
from vehicles.process import DT_S as PHYSICS_STEP_S
from vehicles.params import QuadParams
from vehicles.translational import accel_from_attitude_thrust

__all__ = ["view_of", "predict_leader_view", "predict_follower_view", "predict_translational_view", "neighbour_data", "advance_neighbour",
           "viewer_telemetry", "wire_mode", "Freshness", "FreshVerdict", "freshness"]


def view_of(snap: VehicleTelemetry, model: DynamicsModel) -> KinematicView:
    """The model's view of a telemetry snapshot. The PAPER model's vehicle reports its Euler
    rates as body rates (``KinematicView`` convention), so its view carries no rotor speeds
    (``leader_state`` then takes the rates as they are); the rigid-body one converts."""
    rotors = None if model is DynamicsModel.PAPER else \
        (np.array(snap.rotor_rad_s) if snap.rotor_rad_s is not None else np.zeros(4))
    return KinematicView(np.array(snap.p_enu_m), np.array(snap.v_enu_m_s), np.array(snap.euler_rad),
                         np.array(snap.q_wxyz), np.array(snap.w_flu_rad_s), rotors)


def predict_leader_view(v: KinematicView, omega_rad_s: np.ndarray, dt_s: float, p: QuadParams,
                        model: DynamicsModel) -> KinematicView:
    """The leader's state ``dt_s`` after ``v`` under the rotor speeds being applied: the
    vehicle's own :class:`~vehicles.plant.Plant` (eq. (1)-(4), RK4 in its 4 ms physics steps,
    rotor clip and ground contact), so a PAPER-model vehicle is predicted as it integrates
    itself. For the rigid-body model (rotor lag, quaternion) only position and velocity are
    extrapolated, at constant velocity."""
    if dt_s <= 0.0:
        return v
    if model is not DynamicsModel.PAPER:
        return predict_translational_view(v, np.zeros(3), dt_s)
    steps = max(1, int(math.ceil(dt_s / PHYSICS_STEP_S - 1e-6)))
    plant = Plant(p, DynamicsModel.PAPER, leader_state(v), on_ground=bool(v.p_enu_m[2] <= 0.0))
    w = np.asarray(omega_rad_s, dtype=float)
    for _ in range(steps):
        plant.step(w, dt_s / steps)
    return plant.view()


def predict_translational_view(v: KinematicView, u_tr_m_s2: np.ndarray, dt_s: float) -> KinematicView:
    """x_tr ``dt_s`` later under a constant acceleration (the follower's commanded u_tr)."""
    if dt_s <= 0.0:
        return v
    u = np.asarray(u_tr_m_s2, dtype=float)
    p = v.p_enu_m + v.v_enu_m_s * dt_s + 0.5 * u * dt_s * dt_s
    return KinematicView(p, v.v_enu_m_s + u * dt_s, v.euler_rad, v.q_wxyz, v.w_flu_rad_s, v.rotor_rad_s)


def predict_follower_view(v: KinematicView, thrust_n: float, dt_s: float, p: QuadParams) -> KinematicView:
    """x_tr ``dt_s`` later under the acceleration the follower has: eq. (5) at its attitude
    (extrapolated by its measured rates to the middle of ``dt_s``) and the thrust it was
    commanded (P4 applies F = F_r). Not the commanded u_tr, which the attitude is still
    turning towards (P4 needs ~0.5 s to reach 90 % of a step)."""
    if dt_s <= 0.0:
        return v
    x = leader_state(v)  # [p, euler, v, euler rates], whatever the model's rate convention
    roll, pitch, yaw = (float(a) for a in x[3:6] + 0.5 * dt_s * x[9:12])
    return predict_translational_view(v, accel_from_attitude_thrust(roll, pitch, yaw, float(thrust_n), p), dt_s)


def neighbour_data(msg: StateFull | StateLimited, info: InfoPattern) -> NeighbourData:
    """A decoded state message as the follower MPC takes it (a P2 plan or P3 first input)."""
    if isinstance(msg, StateFull):
        plan = np.array(msg.plan_tr_m_s2) if info is InfoPattern.FULL else np.array(msg.u_tr_first_m_s2)
    else:
        plan = np.array(msg.u_tr_first_m_s2)
    return NeighbourData(msg.sysid, np.array(msg.x_tr), plan, msg.t_sim_s)


def advance_neighbour(data: NeighbourData, dt_s: float) -> NeighbourData:
    """``data`` with its x_tr moved ``dt_s`` along its first planned input, stamp kept: when a
    follower predicts its own state by the latency L, its neighbours' predicted trajectories
    must move by L too, or it compares positions at different times."""
    if dt_s <= 0.0:
        return data
    u = np.asarray(data.u_plan, dtype=float).reshape(-1, 3)[0]
    x = np.asarray(data.x_tr, dtype=float)
    p = x[:3] + x[3:] * dt_s + 0.5 * u * dt_s * dt_s
    return NeighbourData(data.sysid, np.concatenate([p, x[3:] + u * dt_s]), data.u_plan, data.t_s)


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
                     error_m: float | None, target_enu_m) -> Telemetry:
    q = frames.quat_normalize(np.asarray(snap.q_wxyz, dtype=float))
    rotors = snap.rotor_rad_s if snap.rotor_rad_s is not None else np.zeros(4)
    return Telemetry(snap.sysid, 0, snap.t_sim_s, role, wire_mode(snap), bool(snap.armed), failsafe,
                     tuple(snap.p_enu_m), tuple(float(c) for c in q), tuple(snap.v_enu_m_s),
                     tuple(max(0.0, float(w)) for w in rotors),
                     solve_s if solve_s is None or math.isfinite(solve_s) else None,
                     error_m if error_m is None or math.isfinite(error_m) else None,
                     None if target_enu_m is None else tuple(float(c) for c in target_enu_m))


class FreshVerdict(enum.Enum):
    """What a follower does with its neighbours' data at one step."""

    STEP = "step"  # solve and send (stale neighbours, if any, are extrapolated)
    WAIT = "wait"  # a neighbour never heard: no solve, no setpoint (before the start only)
    HOLD = "hold"  # flying, data older than the hold age: put the vehicle in HOLD
    STAY_HELD = "stay_held"  # held and still not fresh: keep holding
    RESUME = "resume"  # held and fresh again: solve, stream the setpoint, then OFFBOARD


@dataclass(frozen=True)
class Freshness:
    verdict: FreshVerdict
    stale: frozenset[int]  # neighbours older than the stale age (reported, extrapolated)
    worst_age_s: float  # the oldest neighbour's age (inf: one never heard)


def freshness(neighbours: Collection[int], stamps_s: Mapping[int, float], t_now_s: float, stale_s: float,
              hold_s: float, *, held: bool, starting: bool) -> Freshness:
    """The staleness decision of one follower at sim time ``t_now_s`` (its own vehicle's clock;
    ``stamps_s``: each heard neighbour's message stamp, the sender's vehicle clock; one shared
    epoch makes them comparable). ``starting``: the step solved before the OFFBOARD switch,
    which never holds (the data was checked fresh before arming; a slow arm must not leave the
    vehicle without the setpoint OFFBOARD needs). A held follower resumes only once every
    neighbour is younger than the STALE age, not just the hold age: a hysteresis, so that data
    hovering around the hold age does not toggle the mode every step."""
    if not 0 < stale_s < hold_s:
        raise ValueError(f"need 0 < stale_s < hold_s, got {stale_s}, {hold_s}")
    ages = {j: (t_now_s - stamps_s[j]) if j in stamps_s else math.inf for j in neighbours}
    worst = max(ages.values(), default=0.0)
    stale = frozenset(j for j, a in ages.items() if a > stale_s + 1e-9)
    if held:
        return Freshness(FreshVerdict.RESUME if not stale else FreshVerdict.STAY_HELD, stale, worst)
    if math.isinf(worst) and starting:
        return Freshness(FreshVerdict.WAIT, stale, worst)
    if worst > hold_s + 1e-9 and not starting:
        return Freshness(FreshVerdict.HOLD, stale, worst)
    return Freshness(FreshVerdict.STEP, stale, worst)
