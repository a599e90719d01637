"""The onboard position loop of HOLD, TAKEOFF and LAND: position -> u_tr -> attitude + thrust.

A cascade, as PX4's multicopter position controller: a P loop turns the position error into
a velocity setpoint (limited to the configured speeds), a PD loop on velocity turns the
velocity error into the translational input u_tr (world ENU, eq. (5)). u_tr is clipped to
the feasible box U_tr of :func:`vehicles.translational.feasible_accel_box` (derived from the
rotor limits, docs/paper.md, item 7), then eq. (21) gives the thrust and roll/pitch that the
attitude MPC (P4) tracks. The same eq. (21) serves the formation's followers, so the onboard
hold and the distributed controllers ask P4 for the same kind of reference.

The "D" acts on the measured acceleration, not on the error (no kick when the velocity
setpoint jumps). The acceleration is not differentiated from noisy velocity: it is the one
the rotors and the attitude produce now, eq. (5) applied to the measured attitude and the
thrust of the actual rotor speeds. Feeding it back damps the lag of the attitude loop.

No clocks, no I/O: the caller passes the state each time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vehicles.dynamics import wrench_from_rotor_speeds
from vehicles.params import QuadParams
from vehicles.translational import AccelBox, accel_from_attitude_thrust, attitude_thrust_from_accel, feasible_accel_box

__all__ = ["PositionGains", "PositionCommand", "PositionController"]


@dataclass(frozen=True, slots=True)
class PositionGains:
    """Gains and limits of the cascade (SI; gains in 1/s, D gains dimensionless)."""

    kp_xy: float
    kp_z: float
    kv_xy: float
    kv_z: float
    kd_xy: float
    kd_z: float
    max_speed_xy_m_s: float
    max_speed_up_m_s: float
    max_speed_down_m_s: float

    def __post_init__(self) -> None:
        for name in self.__slots__:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0:
                raise ValueError(f"PositionGains.{name} must be a finite number >= 0, got {v!r}")
        for name in ("kp_xy", "kp_z", "kv_xy", "kv_z", "max_speed_xy_m_s", "max_speed_up_m_s",
                     "max_speed_down_m_s"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"PositionGains.{name} must be > 0, got {getattr(self, name)!r}")


@dataclass(frozen=True, slots=True)
class PositionCommand:
    """One output of the position loop: the reference for P4 and what led to it."""

    thrust_n: float
    euler_ref_rad: np.ndarray  # roll_r, pitch_r (eq. (21)), yaw_r
    u_tr_m_s2: np.ndarray  # after the U_tr clip
    v_sp_enu_m_s: np.ndarray  # the velocity setpoint of the outer loop


class PositionController:
    """Cascaded P (position) / PD (velocity) controller producing eq. (21) references.

    Stateless between calls: everything it needs (state, target, the actual rotor speeds)
    comes in with each call, so switching modes never leaves stale integrators behind.
    """

    def __init__(self, params: QuadParams, gains: PositionGains, box: AccelBox | None = None) -> None:
        self.params = params
        self.gains = gains
        self.box = box if box is not None else feasible_accel_box(params)
        self._lo = self.box.lower
        self._hi = self.box.upper

    def velocity_setpoint(self, p_enu_m: np.ndarray, target_enu_m: np.ndarray,
                          vz_sp_m_s: float | None = None) -> np.ndarray:
        """Outer loop: P on the position error, limited to the configured speeds.

        ``vz_sp_m_s`` replaces the vertical position loop (LAND descends at a set speed).
        The horizontal limit acts on the vector, so the direction of travel is kept.
        """
        g = self.gains
        e = np.asarray(target_enu_m, dtype=float) - p_enu_m
        v = np.array([g.kp_xy * e[0], g.kp_xy * e[1], g.kp_z * e[2]])
        if vz_sp_m_s is not None:
            v[2] = vz_sp_m_s
        vh = math.hypot(v[0], v[1])
        if vh > g.max_speed_xy_m_s:
            v[:2] *= g.max_speed_xy_m_s / vh
        v[2] = min(max(v[2], -g.max_speed_down_m_s), g.max_speed_up_m_s)
        return v

    def command(self, p_enu_m: np.ndarray, v_enu_m_s: np.ndarray, euler_rad: np.ndarray,
                rotor_rad_s: np.ndarray, target_enu_m: np.ndarray, yaw_ref_rad: float,
                vz_sp_m_s: float | None = None) -> PositionCommand:
        """One step of the cascade: the attitude + thrust reference for P4."""
        g = self.gains
        p = self.params
        v_sp = self.velocity_setpoint(p_enu_m, target_enu_m, vz_sp_m_s)
        u = np.array([g.kv_xy, g.kv_xy, g.kv_z]) * (v_sp - v_enu_m_s)
        if g.kd_xy > 0.0 or g.kd_z > 0.0:
            thrust_now = float(wrench_from_rotor_speeds(rotor_rad_s, p)[0])
            a_now = accel_from_attitude_thrust(float(euler_rad[0]), float(euler_rad[1]),
                                               float(euler_rad[2]), thrust_now, p)
            u -= np.array([g.kd_xy, g.kd_xy, g.kd_z]) * a_now
        u = np.minimum(np.maximum(u, self._lo), self._hi)
        thrust, roll, pitch = attitude_thrust_from_accel(u, yaw_ref_rad, p)
        return PositionCommand(thrust, np.array([roll, pitch, yaw_ref_rad]), u, v_sp)
