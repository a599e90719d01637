"""Can the leader's vehicle follow a reference? Its demands against limits derived from the
vehicle's parameters (rotor limit, mass, drag factor) and the leader's tilt limit.

Following ``p_r(t)`` exactly needs the specific thrust ``f = a_r + (c/m) v_r + g e3`` (c the
linear drag, zero in the paper's model) at every t: a thrust ``m |f|`` and a tilt
``angle(f, e3)``, and a yaw acceleration from ``tau_z``. A reference is flyable when

- ``m |f| <= thrust_fraction * F_max`` (``F_max = 4 b Omega_max^2``; the rest is kept for
  correcting errors and for attitude torques: hover already takes 86 % of F_max),
- ``angle(f, e3) <= tilt_max_rad`` (P1's limit on the predicted roll and pitch),
- ``|yaw''| <=`` what the rotors' drag torque gives at hover thrust, and
- the leader, starting at rest, can catch up with it (position and speed) within the
  scenario: a reference too fast is one it would still be chasing at the end.

Accelerations are central differences of the reference's exact velocity over ``corner_s``
(1 s): a waypoint path's corners (velocity steps) then count as the acceleration that turns
them within that second, which P1 (3 s of horizon) smooths them into; on smooth references
the difference is the acceleration to within a few per cent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gcs.control.references import Reference
from vehicles.params import QuadParams

__all__ = ["FlightEnvelope", "catch_up_time_s", "reference_problem"]


@dataclass(frozen=True)
class FlightEnvelope:
    """The most a reference may ask of the vehicle (SI units)."""

    mass_kg: float
    g_m_s2: float
    drag_n_s_m: float
    thrust_max_n: float  # thrust_fraction * F_max
    tilt_max_rad: float
    yaw_accel_max_rad_s2: float
    thrust_fraction: float = 0.9
    rotor_max_rad_s: float = 600.0

    @classmethod
    def of(cls, p: QuadParams, *, tilt_max_rad: float = math.radians(25.0),
           thrust_fraction: float = 0.9) -> FlightEnvelope:
        if not (0.0 < thrust_fraction <= 1.0 and 0.0 < tilt_max_rad < math.pi / 2):
            raise ValueError("FlightEnvelope: thrust_fraction in (0, 1], tilt_max_rad in (0, pi/2)")
        # Yaw torque at hover thrust: two rotors at the limit, the other two carry the rest;
        # half of it is the reference's, half is kept for regulation.
        tau_z = 4.0 * p.d_drag * max(p.omega_max_rad_s ** 2 - p.hover_omega_rad_s ** 2, 0.0)
        return cls(p.mass_kg, p.g_m_s2, p.drag_lin_n_s_m, thrust_fraction * p.thrust_max_n, tilt_max_rad,
                   0.5 * tau_z / p.iz_kg_m2, thrust_fraction, p.omega_max_rad_s)

    @property
    def up_accel_max_m_s2(self) -> float:
        return max(self.thrust_max_n / self.mass_kg - self.g_m_s2, 0.0)

    @property
    def horizontal_accel_max_m_s2(self) -> float:
        """Level flight: the largest horizontal acceleration within both thrust and tilt."""
        by_thrust = math.sqrt(max((self.thrust_max_n / self.mass_kg) ** 2 - self.g_m_s2 ** 2, 0.0))
        return min(by_thrust, self.g_m_s2 * math.tan(self.tilt_max_rad))

    def thrust_tilt(self, a_m_s2: np.ndarray, v_m_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Thrust (N) and tilt (rad) that acceleration ``a`` at velocity ``v`` need, (..., 3) -> (...)."""
        f = np.asarray(a_m_s2, float) + (self.drag_n_s_m / self.mass_kg) * np.asarray(v_m_s, float)
        f[..., 2] += self.g_m_s2
        norm = np.linalg.norm(f, axis=-1)
        tilt = np.arccos(np.clip(f[..., 2] / np.maximum(norm, 1e-12), -1.0, 1.0))
        return self.mass_kg * norm, tilt


def catch_up_time_s(offset_m: float, closing_speed_m_s: float, accel_m_s2: float) -> float:
    """Least time for a double integrator (|u| <= accel) to cancel an ``offset_m`` ahead of it
    that recedes at ``closing_speed_m_s`` (start at rest relative to the ground: bang-bang)."""
    if accel_m_s2 <= 0.0:
        return math.inf if (offset_m or closing_speed_m_s) else 0.0
    # Relative coordinates e = target - vehicle: e(0) = offset, e'(0) = speed; drive to (0, 0).
    e, de = offset_m, closing_speed_m_s
    if e < 0.0 or (e == 0.0 and de < 0.0):
        e, de = -e, -de
    # Accelerate towards the target (e'' = -a) then brake (e'' = +a): the switching time t1
    # solves e + de t1 - a t1^2 / 2 = (de - a t1)^2 / (2 a) (the braking arc reaches (0, 0)).
    t1 = (de + math.sqrt(0.5 * de * de + accel_m_s2 * e)) / accel_m_s2
    return t1 + abs(de - accel_m_s2 * t1) / accel_m_s2


def reference_problem(reference: Reference, start_enu_m, duration_s: float, params: QuadParams, *,
                      corner_s: float = 1.0, envelope: FlightEnvelope | None = None) -> str | None:
    """Why the leader cannot follow ``reference`` from rest at ``start_enu_m`` over
    ``duration_s`` (one short sentence), or None when it can."""
    env = envelope or FlightEnvelope.of(params)
    h = 0.5 * corner_s
    t = np.arange(0.0, duration_s + 1e-9, 0.05)
    now, ahead, behind = reference.sample(t), reference.sample(t + h), reference.sample(t - h)
    a = (ahead.v_enu_m_s - behind.v_enu_m_s) / (2.0 * h)
    thrust, tilt = env.thrust_tilt(a, now.v_enu_m_s)
    k = int(np.argmax(thrust))
    if thrust[k] > env.thrust_max_n:
        return (f"needs {thrust[k]:.1f} N of thrust at t = {t[k]:.1f} s ({np.linalg.norm(a[k]):.2f} m/s^2), more "
                f"than the {env.thrust_max_n:.1f} N a reference may use ({env.thrust_fraction:.0%} of the "
                f"rotors' thrust at {env.rotor_max_rad_s:.0f} rad/s)")
    k = int(np.argmax(tilt))
    if tilt[k] > env.tilt_max_rad:
        return (f"needs a {math.degrees(tilt[k]):.0f} deg tilt at t = {t[k]:.1f} s "
                f"({np.linalg.norm(a[k]):.2f} m/s^2), beyond the leader's "
                f"{math.degrees(env.tilt_max_rad):.0f} deg limit")
    yaw_acc = (ahead.euler_rad[..., 2] - 2.0 * now.euler_rad[..., 2] + behind.euler_rad[..., 2]) / (h * h)
    k = int(np.argmax(np.abs(yaw_acc)))
    if abs(yaw_acc[k]) > env.yaw_accel_max_rad_s2:
        return (f"needs a yaw acceleration of {abs(yaw_acc[k]):.2f} rad/s^2 at t = {t[k]:.1f} s, more than "
                f"the {env.yaw_accel_max_rad_s2:.2f} rad/s^2 a reference may use")
    # Catching up from rest, per axis: x and y share the horizontal budget; z uses the upward
    # one either way (a climb starts with it, a descent ends braking with it).
    p0 = np.asarray(start_enu_m, float)
    r0 = reference.sample(0.0)
    a_h = env.horizontal_accel_max_m_s2 / math.sqrt(2.0)
    limits = (a_h, a_h, env.up_accel_max_m_s2)
    need = max(catch_up_time_s(float(r0.p_enu_m[i] - p0[i]), float(r0.v_enu_m_s[i]), limits[i])
               for i in range(3))
    if need > duration_s:
        return (f"moves at {float(np.linalg.norm(r0.v_enu_m_s)):.2f} m/s, "
                f"{float(np.linalg.norm(r0.p_enu_m - p0)):.1f} m "
                f"from the leader's start: catching up from rest takes {need:.0f} s, longer than the "
                f"{duration_s:.0f} s scenario")
    return None
