"""Physical parameters of the quadrotor (the paper's Table 1) as frozen, validated data."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

__all__ = ["QuadParams", "PAPER_QUAD"]


@dataclass(frozen=True, slots=True)
class QuadParams:
    """Quadrotor parameters, SI units. Defaults are Table 1 of the paper.

    Rotor numbering (eq. (3)-(4)): 1 front, 2 right, 3 back, 4 left; 1 and 3 turn
    clockwise, 2 and 4 counter-clockwise.
    """

    b_thrust: float = 1.105e-5  # thrust factor b, N s^2 / rad^2
    d_drag: float = 3.558e-7  # rotor drag (yaw torque) factor d, N m s^2 / rad^2
    arm_m: float = 0.225  # l, rotor centre to body centre, m
    mass_kg: float = 1.4  # m
    ix_kg_m2: float = 0.0211
    iy_kg_m2: float = 0.0219
    iz_kg_m2: float = 0.0366
    jr_kg_m2: float = 1.287e-4  # rotor inertia J_r
    g_m_s2: float = 9.8  # the paper's g (gives u_e = 557.14 rad/s)
    omega_min_rad_s: float = 0.0  # eq. (26)
    omega_max_rad_s: float = 600.0  # eq. (26)
    # Used by the rigid-body model only (the paper's model has neither).
    rotor_tau_s: float = 0.03  # first-order rotor-speed lag
    drag_lin_n_s_m: float = 0.0  # linear translational drag coefficient, N/(m/s)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"QuadParams.{f.name} must be a finite number, got {v!r}")
        positive = ("b_thrust", "d_drag", "arm_m", "mass_kg", "ix_kg_m2", "iy_kg_m2",
                    "iz_kg_m2", "g_m_s2", "omega_max_rad_s", "rotor_tau_s")
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ValueError(f"QuadParams.{name} must be > 0, got {getattr(self, name)}")
        if self.jr_kg_m2 < 0.0 or self.drag_lin_n_s_m < 0.0:
            raise ValueError("QuadParams.jr_kg_m2 and drag_lin_n_s_m must be >= 0")
        if not 0.0 <= self.omega_min_rad_s < self.omega_max_rad_s:
            raise ValueError("QuadParams needs 0 <= omega_min_rad_s < omega_max_rad_s")
        if self.hover_omega_rad_s >= self.omega_max_rad_s:
            raise ValueError("QuadParams: the vehicle cannot hover within its rotor limit")

    @property
    def hover_omega_rad_s(self) -> float:
        """u_e: the rotor speed at which four rotors carry the weight (557.14 rad/s)."""
        return math.sqrt(self.mass_kg * self.g_m_s2 / (4.0 * self.b_thrust))

    @property
    def thrust_max_n(self) -> float:
        """F_max = 4 b Omega_max^2: the normalisation of MAVLink's thrust field."""
        return 4.0 * self.b_thrust * self.omega_max_rad_s**2

    def with_changes(self, **changes: float) -> QuadParams:
        """A copy with some fields changed (validated like a new instance)."""
        return replace(self, **changes)


PAPER_QUAD = QuadParams()
