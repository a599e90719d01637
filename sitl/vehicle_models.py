"""Follower vehicle models of the offline runner: the full vehicle, or the paper's idealised one.

- :attr:`FollowerModel.FULL` (default): what ``mavswarm vehicle`` runs, the plant with its
  onboard autopilot and P4 (:class:`sitl.offline.SimVehicles`).
- :attr:`FollowerModel.IDEAL`: the paper's "two-layer model" as its figures simulate it: the
  translational double integrator (6) driven by u_tr with the attitude reached at once, no
  attitude loop and no rotor dynamics. :class:`IdealFollower` takes the same attitude +
  thrust setpoint a real follower gets and recovers u_tr by eq. (5), the exact inverse of
  eq. (21); it reports the rotor speeds eq. (4) gives for that thrust without torques (what
  the paper's figs. 11-12 plot). Example One (P2, the paper's formulation) forms with it in
  3.9 s and 4.5 s against the paper's ~2.5 s: U_tr's upward bound (0.8 m/s^2) alone makes
  the 2 m climb take at least 2.45 s (``docs/follower-control.md``).

:class:`IdealFollower` has the small surface the runner uses of a vehicle (``view``,
``step``, ``command``, ``autopilot.handle``, ``plant.rotor_rad_s``, the interval's rotor
extremes and P4 times), so the runner's loop is the same for both.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from vehicles import frames
from vehicles.commands import AttitudeSetpoint, CommandResult, Reply
from vehicles.dynamics import KinematicView
from vehicles.params import QuadParams
from vehicles.translational import accel_from_attitude_thrust

__all__ = ["FollowerModel", "IdealFollower"]


class FollowerModel(enum.Enum):
    FULL = "full"  # plant + autopilot + P4
    IDEAL = "ideal"  # the paper's double integrator driven by u_tr


class _IdealAutopilot:
    """Accepts every command; an attitude setpoint sets the vehicle's u_tr by eq. (5)."""

    def __init__(self, owner: IdealFollower) -> None:
        self._owner = owner

    def handle(self, t_s: float, cmd: object) -> Reply:
        if isinstance(cmd, AttitudeSetpoint):
            self._owner.apply(cmd)
        return Reply(CommandResult.ACCEPTED)


class _IdealRotors:
    def __init__(self) -> None:
        self.rotor_rad_s = np.zeros(4)


class IdealFollower:
    """A follower flown as the paper's upper-layer model: p' = v, v' = u_tr, exactly."""

    def __init__(self, sysid: int, params: QuadParams, p_enu_m, yaw_rad: float) -> None:
        self.sysid, self.params = sysid, params
        self._p = np.array(p_enu_m, dtype=float)
        self._v = np.zeros(3)
        self._u = np.zeros(3)
        self._euler = np.array([0.0, 0.0, float(yaw_rad)])
        self.autopilot = _IdealAutopilot(self)
        self.plant = _IdealRotors()
        self.view = self._view()
        self.reset_interval()

    def apply(self, sp: AttitudeSetpoint) -> None:
        roll, pitch, yaw = frames.quat_to_euler(tuple(float(c) for c in sp.q_wxyz_enu_flu))
        self._euler = np.array([roll, pitch, yaw])
        self._u = accel_from_attitude_thrust(roll, pitch, yaw, float(sp.thrust_n), self.params)
        per_rotor = max(0.0, float(sp.thrust_n)) / (4.0 * self.params.b_thrust)
        omega = min(math.sqrt(per_rotor), self.params.omega_max_rad_s)
        self.plant.rotor_rad_s = np.full(4, omega)

    def reset_interval(self) -> None:
        r = self.plant.rotor_rad_s
        self.omega_min, self.omega_max = float(r.min()), float(r.max())
        self.p4_solve_s: list[float] = []

    def command(self, t_s: float, cmd: object) -> None:
        self.autopilot.handle(t_s, cmd)

    def step(self, t_s: float, dt_s: float) -> None:
        self._p += dt_s * self._v + 0.5 * dt_s * dt_s * self._u
        self._v += dt_s * self._u
        if self._p[2] <= 0.0:  # resting on the ground: no further descent
            self._p[2] = 0.0
            self._v[2] = max(0.0, self._v[2])
        r = self.plant.rotor_rad_s
        self.omega_min = min(self.omega_min, float(r.min()))
        self.omega_max = max(self.omega_max, float(r.max()))
        self.view = self._view()

    def _view(self) -> KinematicView:
        return KinematicView(self._p.copy(), self._v.copy(), self._euler.copy(),
                             frames.euler_to_quat(*self._euler), np.zeros(3), None)
