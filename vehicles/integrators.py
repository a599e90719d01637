"""Fixed-step integrators, separate from the models they integrate."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["rk4_step", "euler_step"]


def rk4_step(f: Callable[[Any, Any], Any], x: Any, u: Any, dt_s: float) -> Any:
    """One classical Runge-Kutta 4 step of dx/dt = f(x, u) with u held over the step.

    Works on numpy arrays and on casadi expressions alike (only + and * are used).
    """
    k1 = f(x, u)
    k2 = f(x + (0.5 * dt_s) * k1, u)
    k3 = f(x + (0.5 * dt_s) * k2, u)
    k4 = f(x + dt_s * k3, u)
    return x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def euler_step(f: Callable[[Any, Any], Any], x: Any, u: Any, dt_s: float) -> Any:
    """One explicit Euler step (the paper's eq. (10) discretisation; kept for comparison)."""
    return x + dt_s * f(x, u)
