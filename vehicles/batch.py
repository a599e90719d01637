"""Many quadrotors of one model stepped together: one RK4 over an (N, n) state array.

:class:`BatchPlant` is N :class:`~vehicles.plant.Plant` s in one: row ``i`` of ``x`` is a
vehicle's state. One step is one call of a casadi function built from the very equations of
:mod:`vehicles.dynamics` (the paper model or the rigid body, RK4 of :mod:`vehicles.integrators`,
the quaternion renormalised, the ground contact of :func:`vehicles.dynamics.ground_contact`),
mapped over the rows and compiled to C once per machine (:mod:`vehicles.compiled`). So a
step costs about 3 us for 3 vehicles and 30 us for 100, where N ``Plant.step`` calls cost
90 us and 3 ms; and it computes what ``Plant.step`` computes (the paper model bit for bit;
the rigid body to a few ulps, since its quaternion norm is summed in another order than
numpy's).

The time step is the physics time base, :data:`vehicles.timebase.DT_S`, baked into the
function. Rows are padded to a power of two, so a machine compiles a handful of sizes.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import casadi as cs
import numpy as np

from vehicles import dynamics
from vehicles.compiled import BufferCall, compiled
from vehicles.dynamics import DynamicsModel, KinematicView
from vehicles.integrators import rk4_step
from vehicles.params import QuadParams
from vehicles.timebase import DT_S

__all__ = ["BatchPlant", "step_function"]

# The exponent of every square is an input fed 2.0: casadi would turn a constant ``v ** 2``
# into ``v * v``, while the Python equations call libm's pow (see wrench_from_rotor_speeds).
_TWO = cs.SX.sym("two")
_CASADI_OPS = SimpleNamespace(sin=cs.sin, cos=cs.cos, atan2=cs.atan2, stack=lambda xs: cs.vertcat(*xs),
                              if_else=cs.if_else, square=lambda v: cs.power(v, _TWO))


def step_function(params: QuadParams, model: DynamicsModel, dt_s: float = DT_S) -> cs.Function:
    """One vehicle's physics step ``(x, omega_cmd, 2) -> (x_next, omega_clipped, on_ground)``,
    exactly what :meth:`vehicles.plant.Plant.step` does, as a casadi function (the third
    input is the exponent of the squares, always 2)."""
    n = dynamics.STATE_SIZE[model]
    x = cs.SX.sym("x", n)
    u = cs.SX.sym("u", 4)
    uc = cs.fmin(cs.fmax(u, params.omega_min_rad_s), params.omega_max_rad_s)  # = np.clip
    if model is DynamicsModel.PAPER:
        def f(xx: Any, uu: Any) -> Any:
            return dynamics.paper_derivative(xx, uu, params, _CASADI_OPS)
    else:
        def f(xx: Any, uu: Any) -> Any:
            return dynamics.rigid_body_derivative(xx, uu, params, _CASADI_OPS)
    xn = rk4_step(f, x, uc, dt_s)
    if model is DynamicsModel.RIGID_BODY:
        q = xn[3:7]
        norm = cs.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        xn = cs.vertcat(xn[0:3], q / norm, xn[7:])
    elems, low = dynamics.ground_contact(model, [xn[i] for i in range(n)], _CASADI_OPS)
    name = f"mavswarm_{model.name.lower()}_step"
    return cs.Function(name, [x, u, _TWO], [cs.vertcat(*elems), uc, cs.if_else(low, 1.0, 0.0)])


def _padded(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


class BatchPlant:
    """N vehicles of one model and one parameter set; ``step(omega_cmd)`` advances all by DT_S.

    ``x`` (N, n), ``omega_cmd_rad_s`` (N, 4: the last command, clipped to the rotor limits)
    and ``on_ground`` (N,) are views the caller may read between steps (write ``x`` only to
    place a vehicle). ``compiled`` says whether the step runs as C or in the casadi VM.
    """

    def __init__(self, params: QuadParams, model: DynamicsModel, x0: np.ndarray,
                 on_ground: np.ndarray | None = None, *, cache_dir: str | None = None) -> None:
        x0 = np.array(x0, dtype=float, ndmin=2)
        n = dynamics.STATE_SIZE[model]
        if x0.shape[1] != n or x0.shape[0] < 1 or not np.all(np.isfinite(x0)):
            raise ValueError(f"BatchPlant needs finite (N >= 1, {n}) initial states, got shape {x0.shape}")
        self.params, self.model = params, model
        self.n_vehicles = x0.shape[0]
        rows = _padded(self.n_vehicles)
        fn, self.compiled = compiled(step_function(params, model).map(rows), cache_dir)
        self._call = BufferCall(fn)
        # casadi is column-major: an (n, rows) matrix is a C-contiguous (rows, n) array.
        x_in, u_in, two = self._call.args
        two[:] = 2.0
        x_out, u_out, g_out = self._call.res
        self._x_in, self._u_in = x_in.reshape(rows, n), u_in.reshape(rows, 4)
        self._x_out, self._u_out, self._g_out = x_out.reshape(rows, n), u_out.reshape(rows, 4), g_out
        n_v = self.n_vehicles
        self.x = self._x_in[:n_v]
        self.x[:] = x0
        self.omega_cmd_rad_s = np.zeros((n_v, 4))
        self.on_ground = np.array(x0[:, 2] <= 0.0 if on_ground is None else on_ground, dtype=bool).reshape(n_v)
        if model is DynamicsModel.RIGID_BODY:
            self._rotor = self.x[:, 13:17]  # the lagged rotor speeds are states
        else:
            self._rotor = self.omega_cmd_rad_s  # the paper's rotors act instantly

    @classmethod
    def at_rest(cls, params: QuadParams, model: DynamicsModel, poses: list[tuple[tuple[float, float, float], float]],
                **kw: Any) -> BatchPlant:
        """Vehicles at rest at ``[(p_enu_m, yaw_rad), ...]`` (on the ground where z <= 0)."""
        x0 = np.array([dynamics.initial_state(model, p, yaw) for p, yaw in poses])
        return cls(params, model, x0, x0[:, 2] <= 0.0, **kw)

    def step(self, omega_cmd_rad_s: np.ndarray) -> None:
        """Advance every vehicle by DT_S, each holding its row of ``omega_cmd_rad_s`` (N, 4)."""
        n_v = self.n_vehicles
        self._u_in[:n_v] = omega_cmd_rad_s
        self._call()
        self.x[:] = self._x_out[:n_v]
        self.omega_cmd_rad_s[:] = self._u_out[:n_v]
        np.greater(self._g_out[:n_v], 0.5, out=self.on_ground)

    @property
    def rotor_rad_s(self) -> np.ndarray:
        """Actual rotor speeds (N, 4): the lagged states (rigid body) or the commands (paper). A view."""
        return self._rotor

    def view(self, i: int) -> KinematicView:
        """Vehicle ``i`` as :meth:`vehicles.plant.Plant.view` shows it."""
        return dynamics.view(self.model, self.x[i])
