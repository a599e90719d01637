"""Identify the follower's closed attitude loop as the lag the lag-aware P2/P3 predicts with.

A vehicle (plant + onboard autopilot + P4, as ``mavswarm vehicle`` runs it) hovers in
OFFBOARD; at t = 0 its attitude + thrust setpoint switches to eq. (21) of a horizontal u_tr
step. The realised acceleration (finite differences of the velocity at 250 Hz) divided by
the step is fitted with ``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` by least squares. On the
paper's quad with the default P4 this gives wn 6.74 rad/s and zeta 0.84 with a residual of
1e-4 of the step (paper model; rigid body: 6.66, 0.79), which is
:data:`~gcs.control.follower_model.DEFAULT_ATTITUDE_LAG`.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from gcs.control.follower_model import AttitudeLag, attitude_setpoint_from_u_tr, lag_step_response
from vehicles.autopilot import Arm, AttitudeSetpoint, Autopilot, AutopilotConfig, FlightMode, SetMode
from vehicles.dynamics import DynamicsModel
from vehicles.params import QuadParams
from vehicles.plant import Plant
from vehicles.timebase import DT_S

__all__ = ["acceleration_step_response", "fit_attitude_lag"]


def acceleration_step_response(params: QuadParams, model: DynamicsModel, u_step_m_s2: tuple[float, float, float],
                               config: AutopilotConfig = AutopilotConfig(),
                               duration_s: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, acceleration (n, 3)) after a u_tr step from hover, the vehicle in OFFBOARD."""
    plant = Plant.at_rest(params, model, (0.0, 0.0, 50.0))
    if model is DynamicsModel.RIGID_BODY:
        plant.x[13:17] = params.hover_omega_rad_s
    plant.on_ground = False
    ap = Autopilot(params, config)
    view = plant.view()
    hover = AttitudeSetpoint(*attitude_setpoint_from_u_tr((0.0, 0.0, 0.0), 0.0, params)[1::-1])
    step = AttitudeSetpoint(*attitude_setpoint_from_u_tr(u_step_m_s2, 0.0, params)[1::-1])
    ap.handle(0.0, Arm(True))
    ap.handle(0.0, hover)
    ap.handle(0.0, SetMode(FlightMode.OFFBOARD))
    t = 0.0
    ts, acc = [], []
    settle = int(round(1.0 / DT_S))
    for k in range(settle + int(round(duration_s / DT_S))):
        sp = hover if k < settle else step
        ap.handle(t, sp)  # a stream, as an offboard controller sends (keeps the failsafe quiet)
        v0 = view.v_enu_m_s
        plant.step(ap.update(t, view, plant.on_ground, plant.rotor_rad_s), DT_S)
        view = plant.view()
        t += DT_S
        if k >= settle:
            ts.append((k - settle) * DT_S + DT_S / 2)
            acc.append((view.v_enu_m_s - v0) / DT_S)
    return np.array(ts), np.array(acc)


def fit_attitude_lag(t_s: np.ndarray, response: np.ndarray) -> tuple[AttitudeLag, float]:
    """The second-order lag closest to a unit step ``response``, and the fit's rms residual."""
    t, y = np.asarray(t_s, float), np.asarray(response, float)

    def residual(p: np.ndarray) -> np.ndarray:
        return lag_step_response(AttitudeLag(float(p[0]), float(p[1])), t) - y

    fit = least_squares(residual, [7.0, 0.8], bounds=([0.5, 0.2], [100.0, 5.0]))
    return AttitudeLag(float(fit.x[0]), float(fit.x[1])), float(np.sqrt(np.mean(fit.fun ** 2)))
