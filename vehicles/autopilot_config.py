"""The autopilot's settings (:class:`AutopilotConfig`, the MAVLink parameters' records) and
the limits a setpoint must respect before the autopilot takes it (:func:`setpoint_problem`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from vehicles import frames
from vehicles.attitude_mpc import AttitudeMpcConfig
from vehicles.commands import AttitudeSetpoint, RotorSetpoint
from vehicles.params import QuadParams
from vehicles.position_control import PositionGains

__all__ = ["AutopilotConfig", "setpoint_problem"]


@dataclass(frozen=True, slots=True)
class AutopilotConfig:
    """Timeouts, speeds and gains (SI). Flat numbers, so they can be MAVLink parameters.

    Default gains are tuned for the paper's quad (Table 1) with the default P4 (25 Hz, whose
    10 deg attitude step takes ~0.5 s to 90 %: the horizontal loop must stay well below it,
    and ``kd_xy`` feeds back the acceleration the present attitude produces, which damps that
    lag). Measured on both plants: a 2 m horizontal step settles to 5 cm in 2.7 s with 2 cm
    overshoot; the 2 m takeoff in 2.8-2.9 s with < 5 mm overshoot, its climb bounded by
    U_tr's small upward margin (0.8 m/s^2, docs/paper.md, item 7).
    """

    offboard_timeout_s: float = 0.5
    gcs_timeout_s: float = 3.0
    takeoff_altitude_m: float = 2.0
    max_takeoff_altitude_m: float = 100.0
    takeoff_done_tolerance_m: float = 0.1  # switch TAKEOFF -> HOLD this close to the target
    land_speed_m_s: float = 0.7
    land_disarm_delay_s: float = 1.0
    idle_omega_rad_s: float = 100.0  # armed on the ground; 0 keeps the rotors still
    max_speed_xy_m_s: float = 3.0
    max_speed_up_m_s: float = 1.5
    max_speed_down_m_s: float = 1.0
    kp_xy: float = 0.9
    kp_z: float = 1.5
    kv_xy: float = 4.5
    kv_z: float = 4.5
    kd_xy: float = 1.0
    kd_z: float = 0.0
    max_tilt_rad: float = math.radians(45.0)  # attitude setpoints beyond this are refused
    timed_setpoints: int = 0  # 1: a setpoint stamped ahead waits for its stamp; 2: and lockstep (COM_OF_TIMED)
    attitude_mpc: AttitudeMpcConfig = field(default_factory=AttitudeMpcConfig)

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "attitude_mpc":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0:
                raise ValueError(f"AutopilotConfig.{f.name} must be a finite number >= 0, got {v!r}")
        for name in ("offboard_timeout_s", "gcs_timeout_s", "takeoff_altitude_m", "land_speed_m_s",
                     "takeoff_done_tolerance_m"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"AutopilotConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.takeoff_altitude_m > self.max_takeoff_altitude_m:
            raise ValueError("AutopilotConfig.takeoff_altitude_m exceeds max_takeoff_altitude_m")
        if self.land_speed_m_s > self.max_speed_down_m_s:
            raise ValueError("AutopilotConfig.land_speed_m_s exceeds max_speed_down_m_s")
        if self.timed_setpoints not in (0, 1, 2):
            raise ValueError(f"AutopilotConfig.timed_setpoints must be 0, 1 or 2, got {self.timed_setpoints!r}")
        if not 0.0 < self.max_tilt_rad < math.pi / 2:
            raise ValueError(f"AutopilotConfig.max_tilt_rad must be in (0, pi/2), got {self.max_tilt_rad!r}")
        if not isinstance(self.attitude_mpc, AttitudeMpcConfig):
            raise ValueError("AutopilotConfig.attitude_mpc must be an AttitudeMpcConfig")
        self.gains()  # validates the cascade's gains and limits (> 0 where they must be)

    def gains(self) -> PositionGains:
        return PositionGains(self.kp_xy, self.kp_z, self.kv_xy, self.kv_z, self.kd_xy, self.kd_z,
                             self.max_speed_xy_m_s, self.max_speed_up_m_s, self.max_speed_down_m_s)


def setpoint_problem(sp: RotorSetpoint | AttitudeSetpoint, p: QuadParams, max_tilt_rad: float) -> str:
    """Why ``sp`` is outside what the quad ``p`` can do (or tilts beyond ``max_tilt_rad``); "" if it is not."""
    if isinstance(sp, RotorSetpoint):
        w = _float_array(sp.omega_rad_s)
        if w is None or w.shape != (4,):
            return "rotor speeds must be 4 numbers"
        if not np.all(np.isfinite(w)):
            return "non-finite rotor speed"
        if np.any(w < -1e-9) or np.any(w > p.omega_max_rad_s * (1.0 + 1e-9)):
            return f"rotor speed outside [0, {p.omega_max_rad_s:g}] rad/s"
        return ""
    q = _float_array(sp.q_wxyz_enu_flu)
    if q is None or q.shape != (4,):
        return "attitude quaternion must be 4 numbers"
    f = sp.thrust_n
    if not np.all(np.isfinite(q)) or isinstance(f, bool) or not isinstance(f, (int, float, np.floating)) \
            or not math.isfinite(f):
        return "non-finite attitude or thrust"
    if abs(float(np.linalg.norm(q)) - 1.0) > 0.05:
        return "attitude quaternion is not a unit quaternion"
    if not 0.0 <= f <= p.thrust_max_n * (1.0 + 1e-9):
        return f"thrust {f:g} N outside [0, {p.thrust_max_n:.2f}] N"
    r = frames.quat_to_matrix(frames.quat_normalize(q))
    tilt = math.acos(max(-1.0, min(1.0, float(r[2, 2]))))
    if tilt > max_tilt_rad:
        return f"tilt {math.degrees(tilt):.0f} deg beyond {math.degrees(max_tilt_rad):.0f} deg"
    return ""


def _float_array(v: object) -> np.ndarray | None:
    try:
        return np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
