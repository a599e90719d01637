"""A simulated quadrotor body: parameters, model and state, stepped with RK4.

The class holds data; the physics are the pure functions of :mod:`vehicles.dynamics`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vehicles import dynamics
from vehicles.dynamics import DynamicsModel, KinematicView
from vehicles.integrators import rk4_step
from vehicles.params import QuadParams

__all__ = ["Plant"]


@dataclass
class Plant:
    """One quadrotor's physical state. ``step`` holds the rotor command over ``dt_s``."""

    params: QuadParams
    model: DynamicsModel
    x: np.ndarray
    on_ground: bool = True
    omega_cmd_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(4))

    @classmethod
    def at_rest(cls, params: QuadParams, model: DynamicsModel, p_enu_m=(0.0, 0.0, 0.0),
                yaw_rad: float = 0.0) -> Plant:
        return cls(params, model, dynamics.initial_state(model, p_enu_m, yaw_rad),
                   on_ground=p_enu_m[2] <= 0.0)

    def step(self, omega_cmd_rad_s: np.ndarray, dt_s: float) -> None:
        """Advance by ``dt_s`` with the rotor command clipped to the rotor limits."""
        cmd = dynamics.clip_rotor_speeds(omega_cmd_rad_s, self.params)
        self.omega_cmd_rad_s = cmd
        p = self.params
        if self.model is DynamicsModel.PAPER:
            f = lambda x, u: dynamics.paper_derivative(x, u, p)  # noqa: E731
        else:
            f = lambda x, u: dynamics.rigid_body_derivative(x, u, p)  # noqa: E731
        x = rk4_step(f, self.x, cmd, dt_s)
        if self.model is DynamicsModel.RIGID_BODY:
            x[3:7] /= np.linalg.norm(x[3:7])
        self.on_ground = dynamics.apply_ground_contact(self.model, x)
        self.x = x

    @property
    def rotor_rad_s(self) -> np.ndarray:
        """Actual rotor speeds: the lagged state (rigid-body) or the command (paper)."""
        return self.x[13:17].copy() if self.model is DynamicsModel.RIGID_BODY else self.omega_cmd_rad_s.copy()

    def view(self) -> KinematicView:
        return dynamics.view(self.model, self.x)
