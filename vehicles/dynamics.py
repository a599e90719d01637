"""Pure quadrotor dynamics: state derivatives f(x, u, params), the mixer, and views.

Two models, chosen per vehicle (:class:`DynamicsModel`):

``paper``
    Eq. (1)-(4) of the paper exactly (errata applied): 12 states
    ``x = [p_enu (3), euler (phi, theta, psi), v_enu (3), euler rates (3)]`` and the rotor
    speeds as inputs, acting instantly. The paper treats the Euler-angle rates as the body
    angular velocity (a small-angle model); so does this module when it reports rates.
``rigid-body``
    Full 6-DoF Newton-Euler: 17 states
    ``x = [p_enu (3), q_wxyz body->world (4), v_enu (3), w_flu body rates (3), Omega (4)]``,
    quaternion kinematics, gyroscopic rotor torque, a first-order lag from commanded to actual
    rotor speed (``rotor_tau_s``) and linear translational drag (``drag_lin_n_s_m``).

The paper-model derivative is written against a tiny math namespace (:data:`NUMPY_OPS` by
default) so the controllers can pass casadi's and reuse the very same equations: one model
feeds both the MPC's prediction and the plant.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from vehicles.params import QuadParams

__all__ = [
    "DynamicsModel", "NUMPY_OPS", "STATE_SIZE", "paper_derivative", "rigid_body_derivative",
    "mixer_matrix", "wrench_from_rotor_speeds", "rotor_speeds_from_wrench", "gyro_omega",
    "clip_rotor_speeds", "KinematicView", "view", "initial_state", "ground_contact", "apply_ground_contact",
]


class DynamicsModel(enum.Enum):
    PAPER = "paper"
    RIGID_BODY = "rigid-body"


STATE_SIZE = {DynamicsModel.PAPER: 12, DynamicsModel.RIGID_BODY: 17}

NUMPY_OPS = SimpleNamespace(sin=math.sin, cos=math.cos, atan2=math.atan2,
                            stack=lambda xs: np.array(xs, dtype=float),
                            if_else=lambda c, a, b: a if c else b)


def mixer_matrix(p: QuadParams) -> np.ndarray:
    """M with [F, tau_x, tau_y, tau_z] = M @ Omega^2 (eq. (4); rotors 1 front .. 4 left)."""
    b, lb, d = p.b_thrust, p.arm_m * p.b_thrust, p.d_drag
    return np.array([
        [b, b, b, b],
        [0.0, -lb, 0.0, lb],
        [-lb, 0.0, lb, 0.0],
        [-d, d, -d, d],
    ])


def gyro_omega(omega: Any) -> Any:
    """Eq. (3): the net rotor speed Omega = Omega2 + Omega4 - Omega1 - Omega3."""
    return omega[1] + omega[3] - omega[0] - omega[2]


def _square(v: Any) -> Any:
    return v ** 2


def wrench_from_rotor_speeds(omega: Any, p: QuadParams, ops: Any = None) -> tuple[Any, Any, Any, Any]:
    """Eq. (4): thrust F and body torques (tau_x, tau_y, tau_z) from the rotor speeds.

    ``ops.square`` (if given) squares: Python's ``v ** 2`` calls libm's ``pow``, which is not
    always ``v * v`` rounded, so compiled code that must match it bit for bit squares with
    ``pow`` too (:mod:`vehicles.batch`)."""
    sq = getattr(ops, "square", _square)
    w1, w2, w3, w4 = sq(omega[0]), sq(omega[1]), sq(omega[2]), sq(omega[3])
    lb = p.arm_m * p.b_thrust
    return (p.b_thrust * (w1 + w2 + w3 + w4), lb * (w4 - w2), lb * (w3 - w1),
            p.d_drag * (w2 + w4 - w1 - w3))


def clip_rotor_speeds(omega: np.ndarray, p: QuadParams) -> np.ndarray:
    """Rotor limits [omega_min, omega_max] (eq. (26)), always enforced at the motors."""
    return np.clip(np.asarray(omega, dtype=float), p.omega_min_rad_s, p.omega_max_rad_s)


# Keyed by id() with the params kept alive beside it: hashing a 13-field dataclass on every
# call of the attitude loop cost ~10 us, more than the inverse itself.
_MIXER_INV_CACHE: dict[int, tuple[QuadParams, np.ndarray]] = {}


def rotor_speeds_from_wrench(thrust_n: float, tau_flu_nm: Any, p: QuadParams) -> tuple[np.ndarray, bool]:
    """Inverse mixer: rotor speeds that produce (F, tau), clipped to the rotor limits.

    Returns the speeds and whether any rotor saturated (so the wrench is not exact).
    """
    entry = _MIXER_INV_CACHE.get(id(p))
    if entry is None or entry[0] is not p:
        entry = _MIXER_INV_CACHE[id(p)] = (p, np.linalg.inv(mixer_matrix(p)))
    minv = entry[1]
    sq = minv @ np.array([thrust_n, tau_flu_nm[0], tau_flu_nm[1], tau_flu_nm[2]], dtype=float)
    lo, hi = p.omega_min_rad_s**2, p.omega_max_rad_s**2
    saturated = bool(np.any(sq < lo - 1e-9) or np.any(sq > hi + 1e-9))
    return np.sqrt(np.clip(sq, lo, hi)), saturated


def paper_derivative(x: Any, omega: Any, p: QuadParams, ops: Any = NUMPY_OPS) -> Any:
    """Eq. (1)-(4): dx/dt of the 12-state paper model for rotor speeds ``omega``."""
    sin, cos = ops.sin, ops.cos
    phi, theta, psi = x[3], x[4], x[5]
    dphi, dtheta, dpsi = x[9], x[10], x[11]
    f, tx, ty, tz = wrench_from_rotor_speeds(omega, p, ops)
    om = gyro_omega(omega)
    f_m = f / p.mass_kg
    ix, iy, iz, jr = p.ix_kg_m2, p.iy_kg_m2, p.iz_kg_m2, p.jr_kg_m2
    return ops.stack([
        x[6], x[7], x[8],
        dphi, dtheta, dpsi,
        (cos(phi) * sin(theta) * cos(psi) + sin(phi) * sin(psi)) * f_m,
        (cos(phi) * sin(theta) * sin(psi) - sin(phi) * cos(psi)) * f_m,
        cos(phi) * cos(theta) * f_m - p.g_m_s2,
        dtheta * dpsi * (iy - iz) / ix - jr / ix * dtheta * om + tx / ix,
        dphi * dpsi * (iz - ix) / iy + jr / iy * dphi * om + ty / iy,
        dtheta * dphi * (ix - iy) / iz + tz / iz,
    ])


def rigid_body_derivative(x: Any, omega_cmd: Any, p: QuadParams, ops: Any = NUMPY_OPS) -> Any:
    """dx/dt of the 17-state rigid-body model for commanded rotor speeds ``omega_cmd``.

    Written element by element against ``ops`` (as :func:`paper_derivative`), so the batched
    plant (:mod:`vehicles.batch`) integrates these very equations in compiled code.
    """
    qw, qx, qy, qz = x[3], x[4], x[5], x[6]
    vx, vy, vz = x[7], x[8], x[9]
    wx, wy, wz = x[10], x[11], x[12]
    omega = (x[13], x[14], x[15], x[16])
    f, tx, ty, tz = wrench_from_rotor_speeds(omega, p, ops)
    om = gyro_omega(omega)
    # Thrust axis = third column of R(q).
    bx = 2.0 * (qx * qz + qw * qy)
    by = 2.0 * (qy * qz - qw * qx)
    bz = 1.0 - 2.0 * (qx * qx + qy * qy)
    f_m = f / p.mass_kg
    k = p.drag_lin_n_s_m / p.mass_kg
    ix, iy, iz, jr = p.ix_kg_m2, p.iy_kg_m2, p.iz_kg_m2, p.jr_kg_m2
    tau = p.rotor_tau_s
    return ops.stack([
        vx, vy, vz,
        # quaternion kinematics: dq = q * (0, w) / 2
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx + qy * wz - qz * wy),
        0.5 * (qw * wy - qx * wz + qz * wx),
        0.5 * (qw * wz + qx * wy - qy * wx),
        bx * f_m - k * vx,
        by * f_m - k * vy,
        bz * f_m - p.g_m_s2 - k * vz,
        # I dw = tau - w x (I w) - w x (0, 0, Jr Omega)
        (tx - (iz - iy) * wy * wz - jr * wy * om) / ix,
        (ty - (ix - iz) * wz * wx + jr * wx * om) / iy,
        (tz - (iy - ix) * wx * wy) / iz,
        (omega_cmd[0] - omega[0]) / tau,
        (omega_cmd[1] - omega[1]) / tau,
        (omega_cmd[2] - omega[2]) / tau,
        (omega_cmd[3] - omega[3]) / tau,
    ])


@dataclass(frozen=True, slots=True)
class KinematicView:
    """What telemetry needs from a state, whatever the model (ENU/FLU, SI)."""

    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    euler_rad: np.ndarray  # roll, pitch, yaw (ZYX, ENU/FLU)
    q_wxyz: np.ndarray  # body FLU -> world ENU
    w_flu_rad_s: np.ndarray  # body rates (the paper model reports its Euler rates)
    rotor_rad_s: np.ndarray | None  # actual rotor speeds (rigid-body model only)


def view(model: DynamicsModel, x: np.ndarray) -> KinematicView:
    """A model-independent view of the state vector."""
    from vehicles import frames  # frames is the one place for attitude conversions

    if model is DynamicsModel.PAPER:
        eul = x[3:6].copy()
        return KinematicView(x[0:3].copy(), x[6:9].copy(), eul,
                             frames.euler_to_quat(*eul), x[9:12].copy(), None)
    q = frames.quat_normalize(x[3:7])
    return KinematicView(x[0:3].copy(), x[7:10].copy(), np.array(frames.quat_to_euler(q)), q,
                         x[10:13].copy(), x[13:17].copy())


def initial_state(model: DynamicsModel, p_enu_m: Any = (0.0, 0.0, 0.0), yaw_rad: float = 0.0,
                  rotor_rad_s: float = 0.0) -> np.ndarray:
    """A state at rest at ``p_enu_m`` with heading ``yaw_rad`` (ENU)."""
    x = np.zeros(STATE_SIZE[model])
    x[0:3] = np.asarray(p_enu_m, dtype=float)
    if model is DynamicsModel.PAPER:
        x[5] = yaw_rad
    else:
        x[3] = math.cos(yaw_rad / 2.0)
        x[6] = math.sin(yaw_rad / 2.0)
        x[13:17] = rotor_rad_s
    return x


def ground_contact(model: DynamicsModel, x: Any, ops: Any = NUMPY_OPS,
                   ground_z_m: float = 0.0) -> tuple[list[Any], Any]:
    """The state after the ground contact of :func:`apply_ground_contact`, element by element
    against ``ops`` (so the batched plant compiles the same rule): (new elements, on ground)."""
    n = STATE_SIZE[model]
    low = x[2] <= ground_z_m
    vz_i = 8 if model is DynamicsModel.PAPER else 9
    lifting = x[vz_i] > 0.0
    if model is DynamicsModel.PAPER:
        level = {3: 0.0, 4: 0.0, **{i: 0.0 for i in range(6, 12)}}
    else:
        sq = getattr(ops, "square", _square)
        yaw = ops.atan2(2.0 * (x[3] * x[6] + x[4] * x[5]), 1.0 - 2.0 * (sq(x[5]) + sq(x[6])))
        level = {3: ops.cos(yaw / 2.0), 4: 0.0, 5: 0.0, 6: ops.sin(yaw / 2.0), **{i: 0.0 for i in range(7, 13)}}
    out = []
    for i in range(n):
        if i == 2:
            out.append(ops.if_else(low, ground_z_m, x[i]))
        elif i in (vz_i - 2, vz_i - 1):  # horizontal velocity: zero whether lifting off or not
            out.append(ops.if_else(low, 0.0, x[i]))
        elif i in level:  # resting: levelled (yaw kept) and still; lifting off: untouched
            out.append(ops.if_else(low, ops.if_else(lifting, x[i], level[i]), x[i]))
        else:
            out.append(x[i])
    return out, low


def apply_ground_contact(model: DynamicsModel, x: np.ndarray, ground_z_m: float = 0.0) -> bool:
    """Keep the vehicle on or above the ground plane; returns True when it rests on it.

    An inelastic contact: below the ground the vehicle is put back on it, downward velocity
    and all angular motion are removed, and the attitude is levelled (keeping yaw); lifting
    off, only the vertical motion survives. Applied after each integration step; the
    derivatives themselves stay contact-free. The rule itself is :func:`ground_contact`.
    """
    if x[2] > ground_z_m:
        return False
    new, _ = ground_contact(model, x, NUMPY_OPS, ground_z_m)
    x[:] = new
    return True
