"""Latency compensation: telemetry -> model views, and a sample predicted to when its setpoint acts.

No sockets and no clocks here; the service passes times in (docs/architecture.md, "Threads and time").
"""

from __future__ import annotations

import math

import numpy as np

from gcs.agents import leader_state
from gcs.control.follower_mpc import NeighbourData
from gcs.links.mavlink.telemetry import LandedState, VehicleTelemetry
from vehicles.dynamics import DynamicsModel, KinematicView
from vehicles.params import QuadParams
from vehicles.plant import Plant
from vehicles.timebase import DT_S
from vehicles.translational import accel_from_attitude_thrust

__all__ = ["view_of", "predict_leader_view", "predict_follower_view", "predict_translational_view",
           "advance_neighbour", "at_rest"]


def view_of(snap: VehicleTelemetry, model: DynamicsModel) -> KinematicView:
    """The model's view of a telemetry snapshot. The PAPER model's vehicle reports its Euler
    rates as body rates (``KinematicView`` convention), so its view carries no rotor speeds
    (``leader_state`` then takes the rates as they are); the rigid-body one converts."""
    rotors = None if model is DynamicsModel.PAPER else \
        (np.array(snap.rotor_rad_s) if snap.rotor_rad_s is not None else np.zeros(4))
    return KinematicView(np.array(snap.p_enu_m), np.array(snap.v_enu_m_s), np.array(snap.euler_rad),
                         np.array(snap.q_wxyz), np.array(snap.w_flu_rad_s), rotors)


def at_rest(snap: VehicleTelemetry) -> bool:
    """On the ground and still: what the models (which know no ground) must not predict."""
    return snap.landed_state is LandedState.ON_GROUND and snap.p_enu_m[2] < 0.01 \
        and float(np.linalg.norm(snap.v_enu_m_s)) < 0.05


def predict_leader_view(v: KinematicView, omega_rad_s: np.ndarray, dt_s: float, p: QuadParams,
                        model: DynamicsModel) -> KinematicView:
    """The leader's state ``dt_s`` after ``v`` under the rotor speeds being applied: the
    vehicle's own :class:`~vehicles.plant.Plant` (RK4 in its physics steps, rotor clip and
    ground contact). For the rigid-body model only position and velocity are extrapolated,
    at constant velocity."""
    if dt_s <= 0.0:
        return v
    if model is not DynamicsModel.PAPER:
        return predict_translational_view(v, np.zeros(3), dt_s)
    steps = max(1, math.ceil(dt_s / DT_S - 1e-6))  # whole physics steps, as the vehicle integrates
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
    (extrapolated by its measured rates to the middle of ``dt_s``) and its commanded thrust
    (P4 applies F = F_r). Not the commanded u_tr, which the attitude is still turning towards."""
    if dt_s <= 0.0:
        return v
    x = leader_state(v)  # [p, euler, v, euler rates], whatever the model's rate convention
    roll, pitch, yaw = (float(a) for a in x[3:6] + 0.5 * dt_s * x[9:12])
    return predict_translational_view(v, accel_from_attitude_thrust(roll, pitch, yaw, float(thrust_n), p), dt_s)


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
