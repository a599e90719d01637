"""The follower's translational input u_tr and its inverse (the paper's eq. (5) and (21)).

u_tr is the acceleration the thrust produces beyond gravity, in world ENU:
``u_tr = R(phi, theta, psi) e3 F / m - g e3`` (eq. (5)). Eq. (21) inverts it: given u_tr
and a chosen yaw psi_r it gives the thrust F_r and the roll and pitch references. Both the
onboard position hold (vehicles/) and the formation controllers (gcs/) use these.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vehicles.params import QuadParams

__all__ = ["accel_from_attitude_thrust", "attitude_thrust_from_accel", "AccelBox", "feasible_accel_box"]


def accel_from_attitude_thrust(roll_rad: float, pitch_rad: float, yaw_rad: float,
                               thrust_n: float, p: QuadParams) -> np.ndarray:
    """Eq. (5): u_tr = [u_px, u_py, u_pz] in m/s^2 (ENU)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    f_m = thrust_n / p.mass_kg
    return np.array([
        (cr * sp * cy + sr * sy) * f_m,
        (cr * sp * sy - sr * cy) * f_m,
        cr * cp * f_m - p.g_m_s2,
    ])


def attitude_thrust_from_accel(u_tr_m_s2: Sequence[float] | np.ndarray, yaw_rad: float,
                               p: QuadParams) -> tuple[float, float, float]:
    """Eq. (21) (errata 5): (F_r in N, roll_r, pitch_r) from u_tr and the yaw reference.

    Needs u_pz > -g (the thrust must point up); the caller's input set guarantees it.
    """
    ux, uy, uz = (float(c) for c in u_tr_m_s2)
    az = uz + p.g_m_s2
    if not az > 0.0:
        raise ValueError(f"u_pz = {uz:.3f} m/s^2 needs thrust pointing down; not flyable")
    thrust = p.mass_kg * math.sqrt(ux * ux + uy * uy + az * az)
    sy, cy = math.sin(yaw_rad), math.cos(yaw_rad)
    roll = math.asin(max(-1.0, min(1.0, p.mass_kg / thrust * (ux * sy - uy * cy))))
    pitch = math.atan((ux * cy + uy * sy) / az)
    return thrust, roll, pitch


@dataclass(frozen=True, slots=True)
class AccelBox:
    """A box of translational inputs u_tr (m/s^2, ENU) that every vehicle can fly.

    Every u in the box maps through eq. (21) to a thrust F <= thrust_fraction * F_max and a
    tilt <= tilt_max_rad, so the rotors stay inside [0, Omega_max] with torque to spare for
    the attitude loop (docs/paper.md, item 7: u_e is 86 % of the limit).
    """

    horizontal_max_m_s2: float  # |u_px|, |u_py| <= this
    up_max_m_s2: float  # u_pz <= this
    down_max_m_s2: float  # u_pz >= -this

    @property
    def lower(self) -> np.ndarray:
        return np.array([-self.horizontal_max_m_s2, -self.horizontal_max_m_s2, -self.down_max_m_s2])

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.horizontal_max_m_s2, self.horizontal_max_m_s2, self.up_max_m_s2])

    def clip(self, u_tr_m_s2: Sequence[float] | np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(u_tr_m_s2, dtype=float), self.lower, self.upper)


def feasible_accel_box(p: QuadParams, *, thrust_fraction: float = 0.97,
                       up_max_m_s2: float = 0.8, down_max_m_s2: float = 4.0,
                       tilt_max_rad: float = math.radians(30.0)) -> AccelBox:
    """Derive U_tr from the rotor limits (docs/paper.md, 'decisions'): the largest horizontal
    bound such that the corner (a_h, a_h, up_max) needs at most ``thrust_fraction`` of F_max
    and the corner (a_h, a_h, -down_max) tilts at most ``tilt_max_rad``.

    The remaining (1 - thrust_fraction) of F_max is headroom for attitude torques.
    """
    if not (0.0 < thrust_fraction <= 1.0 and up_max_m_s2 >= 0.0
            and 0.0 <= down_max_m_s2 < p.g_m_s2 and 0.0 < tilt_max_rad < math.pi / 2):
        raise ValueError("feasible_accel_box: arguments out of range")
    a_max = thrust_fraction * p.thrust_max_n / p.mass_kg
    az_hi = up_max_m_s2 + p.g_m_s2
    if az_hi >= a_max:
        raise ValueError(f"up_max_m_s2 = {up_max_m_s2} needs more than {thrust_fraction:.0%} of F_max")
    h_thrust = math.sqrt((a_max**2 - az_hi**2) / 2.0)
    # Tilt of the corner: atan(sqrt(2) a_h / az) <= tilt_max at the lowest az.
    h_tilt = math.tan(tilt_max_rad) * (p.g_m_s2 - down_max_m_s2) / math.sqrt(2.0)
    return AccelBox(min(h_thrust, h_tilt), up_max_m_s2, down_max_m_s2)
