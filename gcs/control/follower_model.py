"""The followers' prediction model in P2/P3: the paper's double integrator, or one that knows
the onboard attitude loop's lag.

- :attr:`FollowerFormulation.PAPER`: eq. (6)/(14), x = [p, v], the input u_tr is the
  acceleration at once.
- :attr:`FollowerFormulation.LAG_AWARE`: the realised horizontal acceleration follows u_tr
  through the closed attitude loop (eq. (21) -> P4 -> tilt), a second-order lag identified
  from that closed loop: ``a'' = wn^2 (u - a) - 2 zeta wn a'`` per horizontal axis; the
  vertical axis has no lag (thrust acts through the rotor speeds at once). x = [p, v,
  a_x, a_x', a_y, a_y'] (10). The initial lag state is measured: eq. (5) at the vehicle's
  attitude and thrust, and its time derivative from the Euler rates.

Both are linear and time-invariant, discretised exactly for u held over each sample
(zero-order hold) or, for the paper formulation only, by explicit Euler (eq. (14)).
Why and how much it matters: ``docs/follower-control.md``.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from vehicles import frames
from vehicles.dynamics import KinematicView, wrench_from_rotor_speeds
from vehicles.frames import euler_to_quat
from vehicles.params import QuadParams
from vehicles.translational import accel_from_attitude_thrust, attitude_thrust_from_accel

__all__ = ["FollowerFormulation", "AttitudeLag", "DEFAULT_ATTITUDE_LAG", "prediction_model", "state_size",
           "stacked_prediction", "neighbour_path_map", "lag_state", "propagate_lag", "lag_step_response",
           "leader_translational_plan",
           "attitude_setpoint_from_u_tr"]


class FollowerFormulation(enum.Enum):
    PAPER = "paper"  # the double integrator (6)
    LAG_AWARE = "lag-aware"  # the closed attitude loop as a second-order lag state


@dataclass(frozen=True, slots=True)
class AttitudeLag:
    """u_tr -> realised horizontal acceleration: ``wn^2 / (s^2 + 2 zeta wn s + wn^2)``."""

    wn_rad_s: float
    zeta: float

    def __post_init__(self) -> None:
        for name in ("wn_rad_s", "zeta"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0.0:
                raise ValueError(f"AttitudeLag.{name} must be a finite number > 0, got {v!r}")


# Identified from the default onboard P4 (25 Hz, 0.4 s horizon) on the paper's quad, paper model:
# step responses of u_x and u_y, 1 and 2 m/s^2 from hover (sitl.lag_identification, rms residual
# 1e-4 of the step); the rigid-body model gives wn 6.66, zeta 0.79.
DEFAULT_ATTITUDE_LAG = AttitudeLag(wn_rad_s=6.74, zeta=0.84)


def state_size(formulation: FollowerFormulation) -> int:
    return 6 if formulation is FollowerFormulation.PAPER else 10


def _continuous(formulation: FollowerFormulation, lag: AttitudeLag) -> tuple[np.ndarray, np.ndarray]:
    nx = state_size(formulation)
    a, b = np.zeros((nx, nx)), np.zeros((nx, 3))
    a[0:3, 3:6] = np.eye(3)
    if formulation is FollowerFormulation.PAPER:
        b[3:6] = np.eye(3)
        return a, b
    w2, d = lag.wn_rad_s ** 2, 2.0 * lag.zeta * lag.wn_rad_s
    for axis in (0, 1):
        i = 6 + 2 * axis  # [a, a'] of this axis
        a[3 + axis, i] = 1.0  # v' = a
        a[i, i + 1] = 1.0
        a[i + 1, i], a[i + 1, i + 1] = -w2, -d
        b[i + 1, axis] = w2
    b[5, 2] = 1.0  # vertical: no lag
    return a, b


def prediction_model(formulation: FollowerFormulation, lag: AttitudeLag, sample_s: float,
                     euler: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of x+ = A x + B u over one sample with u held (exact), or eq. (14)'s Euler."""
    ac, bc = _continuous(formulation, lag)
    nx = ac.shape[0]
    if euler:
        if formulation is not FollowerFormulation.PAPER:
            raise ValueError("the Euler discretisation is eq. (14): the paper formulation only")
        return np.eye(nx) + sample_s * ac, sample_s * bc
    m = np.zeros((nx + 3, nx + 3))
    m[:nx, :nx], m[:nx, nx:] = ac, bc
    e = expm(sample_s * m)
    return e[:nx, :nx], e[:nx, nx:]


def lag_state(view: KinematicView, thrust_n: float, params: QuadParams) -> np.ndarray:
    """[a_x, a_x', a_y, a_y'] now: eq. (5) at the measured attitude and ``thrust_n`` (the
    rotor speeds' thrust when the view has them), its rate from the Euler rates."""
    if view.rotor_rad_s is not None:
        b = params.b_thrust
        thrust_n = b * float(np.sum(np.square(view.rotor_rad_s)))
        w = view.w_flu_rad_s
        rates = frames.body_rates_to_euler_rates(view.euler_rad[0], view.euler_rad[1], (w[0], w[1], w[2]))
    else:
        rates = view.w_flu_rad_s  # the paper model reports Euler rates
    phi, theta, psi = (float(c) for c in view.euler_rad)
    acc = accel_from_attitude_thrust(phi, theta, psi, thrust_n, params)
    f = thrust_n / params.mass_kg
    cr, sr, cp, sp = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    cy, sy = math.cos(psi), math.sin(psi)
    jac = f * np.array([
        [-sr * sp * cy + cr * sy, cr * cp * cy, -cr * sp * sy + sr * cy],
        [-sr * sp * sy - cr * cy, cr * cp * sy, cr * sp * cy + sr * sy],
    ])
    da = jac @ np.asarray(rates, float)
    return np.array([acc[0], da[0], acc[1], da[1]])


@functools.lru_cache(maxsize=64)
def _lag_block(lag: AttitudeLag, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    a, b = prediction_model(FollowerFormulation.LAG_AWARE, lag, dt_s)
    return a[6:, 6:].copy(), b[6:, :].copy()


def propagate_lag(xi: np.ndarray, u_tr: np.ndarray, dt_s: float, lag: AttitudeLag) -> np.ndarray:
    """The lag state ``dt_s`` later with ``u_tr`` held (exact): for a measurement that is
    ``dt_s`` old when the step it serves is due."""
    if dt_s <= 0.0:
        return xi
    a, b = _lag_block(lag, round(float(dt_s), 6))
    return a @ xi + b @ np.asarray(u_tr, dtype=float)


def lag_step_response(lag: AttitudeLag, t_s: np.ndarray) -> np.ndarray:
    """The lag's unit step response at times ``t_s`` (0 before t = 0), in closed form."""
    t = np.maximum(np.asarray(t_s, float), 0.0)
    w, z = lag.wn_rad_s, lag.zeta
    if abs(z - 1.0) < 1e-6:
        return 1.0 - (1.0 + w * t) * np.exp(-w * t)
    if z < 1.0:
        wd = w * math.sqrt(1.0 - z * z)
        return 1.0 - np.exp(-z * w * t) * (np.cos(wd * t) + z / math.sqrt(1.0 - z * z) * np.sin(wd * t))
    r = math.sqrt(z * z - 1.0)
    s1, s2 = -w * (z - r), -w * (z + r)
    return 1.0 - (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s2 - s1)


def stacked_prediction(a: np.ndarray, b: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Phi (N+1, nx, nx) and Gamma (N+1, nx, 3N) with x_h = Phi_h x0 + Gamma_h U."""
    nx = a.shape[0]
    phi, gamma = np.zeros((n + 1, nx, nx)), np.zeros((n + 1, nx, 3 * n))
    phi[0] = np.eye(nx)
    for h in range(n):
        phi[h + 1] = a @ phi[h]
        gamma[h + 1] = a @ gamma[h]
        gamma[h + 1][:, 3 * h:3 * h + 3] = b
    return phi, gamma


def neighbour_path_map(a: np.ndarray, b: np.ndarray, n: int, age: int, plan_len: int, full_plan: bool,
                       hold_first: bool) -> np.ndarray:
    """(3N + 3, 6 + 3 plan_len): [x_j, plan_j] -> neighbour j's assumed positions at h = 0..N,
    published ``age`` samples ago, under the model (a, b) (eq. (16)-(17) with the double
    integrator, 6 states; with the lag-aware model, 10 states, a follower's plan is realised
    through its attitude loop's lag, taken at rest when published: its horizontal
    acceleration and its rate 0, as the state [p, v] it publishes does not say).

    ``full_plan`` (P2): the plan, the last stage repeated; else (P3) its first input, then
    that input held (``hold_first``) or zero.
    """
    nx = a.shape[0]
    count = age + n
    sel = np.zeros((3 * count, 3 * plan_len))  # the assumed inputs, picked from the plan
    for k in range(count):
        row = min(k, plan_len - 1) if full_plan else (0 if k == 0 or hold_first else -1)
        if row >= 0:
            sel[3 * k:3 * k + 3, 3 * row:3 * row + 3] = np.eye(3)
    x_age, u_age = np.eye(nx, 6), np.zeros((nx, 3 * count))  # the state when published (lag at rest), then
    for k in range(age):  # ``age`` steps on
        x_age, u_age = a @ x_age, a @ u_age
        u_age[:, 3 * k:3 * k + 3] += b
    phi, gamma = stacked_prediction(a, b, n)
    sx0, su0 = phi[:, 0:3, :].reshape(3 * n + 3, nx), gamma[:, 0:3, :].reshape(3 * n + 3, 3 * n)
    return np.hstack([sx0 @ x_age, (sx0 @ u_age + np.hstack([np.zeros((3 * n + 3, 3 * age)), su0])) @ sel])


def leader_translational_plan(plan_x: np.ndarray, plan_u: np.ndarray,
                              params: QuadParams) -> tuple[np.ndarray, np.ndarray]:
    """The leader's P1 plan in the followers' currency: (x_tr (6,), U_tr (N, 3)).

    ``plan_x`` (N+1, 12) is the paper-model state [p, euler, v, rates] over the horizon and
    ``plan_u`` (N, 4) the rotor speeds; stage h's acceleration is eq. (5) at the attitude of
    x_h with the thrust of u_h.
    """
    px, pu = np.asarray(plan_x, dtype=float), np.asarray(plan_u, dtype=float)
    if px.ndim != 2 or px.shape[1] != 12 or pu.ndim != 2 or pu.shape[1] != 4 or px.shape[0] != pu.shape[0] + 1:
        raise ValueError(f"leader_translational_plan needs plan_x (N+1, 12) and plan_u (N, 4), "
                         f"got {px.shape} and {pu.shape}")
    if not (np.all(np.isfinite(px)) and np.all(np.isfinite(pu))):
        raise ValueError("leader_translational_plan: the plan is not finite")
    u_tr = np.array([accel_from_attitude_thrust(px[h, 3], px[h, 4], px[h, 5],
                                                float(wrench_from_rotor_speeds(pu[h], params)[0]), params)
                     for h in range(pu.shape[0])])
    return np.concatenate([px[0, 0:3], px[0, 6:9]]), u_tr


def attitude_setpoint_from_u_tr(u_tr: Sequence[float] | np.ndarray, yaw_r: float,
                                params: QuadParams) -> tuple[float, np.ndarray, np.ndarray]:
    """Eq. (21): (thrust F_r in N, attitude quaternion wxyz ENU/FLU, euler [roll, pitch, yaw])."""
    u = np.array(u_tr, dtype=float)
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        raise ValueError(f"u_tr must be 3 finite numbers, got {u_tr!r}")
    if not math.isfinite(yaw_r):
        raise ValueError(f"yaw_r must be finite, got {yaw_r!r}")
    thrust, roll, pitch = attitude_thrust_from_accel((u[0], u[1], u[2]), yaw_r, params)
    return thrust, euler_to_quat(roll, pitch, yaw_r), np.array([roll, pitch, yaw_r])
