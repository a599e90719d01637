"""The leader's prediction model in casadi, and the compiled functions the MPC calls.

The equations are NOT re-typed here: :func:`vehicles.dynamics.paper_derivative` is called
with a casadi math namespace (:data:`CASADI_OPS`) and discretised with
:func:`vehicles.integrators.rk4_step` (or ``euler_step``, kept only to reproduce the
paper's eq. (10) and show that it does not settle at T = 0.3 s; docs/paper.md, "Discretisation").

Evaluation speed matters (the leader's target is a sub-millisecond solve), so the functions
the real-time loop calls every sample are compiled to C once per machine and called through
casadi's buffer interface (:mod:`vehicles.compiled`; the casadi VM when no compiler is found).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from types import SimpleNamespace

import casadi as cs
import numpy as np

from vehicles.dynamics import paper_derivative
from vehicles.integrators import euler_step, rk4_step
from vehicles.params import QuadParams

__all__ = [
    "CASADI_OPS", "NX", "NU", "NY", "Discretisation", "discrete_step_function",
    "shooting_functions", "SoftRows",
    "multiple_shooting_nlp",
]

NX, NU, NY = 12, 4, 6  # paper state, rotor speeds, y = [p, euler]

CASADI_OPS = SimpleNamespace(sin=cs.sin, cos=cs.cos, stack=lambda xs: cs.vertcat(*xs))
"""The math namespace that makes ``paper_derivative`` build casadi expressions."""


class Discretisation(enum.Enum):
    """How the continuous model (1)-(4) is turned into the prediction map of eq. (9)."""

    RK4 = "rk4"  # classical Runge-Kutta 4, ``substeps`` per sample (the default; Remark 2)
    EULER = "euler"  # explicit Euler as in eq. (10): for comparison only (does not settle)


def discrete_step_function(params: QuadParams, sample_s: float, substeps: int,
                           discretisation: Discretisation, sym=cs.SX) -> cs.Function:
    """``F(x, u) -> x_next``: the sample-to-sample map with u held over the sample."""
    if sample_s <= 0.0 or substeps < 1:
        raise ValueError(f"need sample_s > 0 and substeps >= 1, got {sample_s}, {substeps}")
    x = sym.sym("x", NX)
    u = sym.sym("u", NU)

    def f(xx, uu):
        return paper_derivative(xx, uu, params, CASADI_OPS)

    step = rk4_step if discretisation is Discretisation.RK4 else euler_step
    h = sample_s / substeps
    xn = x
    for _ in range(substeps):
        xn = step(f, xn, u, h)
    return cs.Function("F", [x, u], [xn], ["x", "u"], ["x_next"])


@dataclass(frozen=True)
class SoftRows:
    """P1's soft constraints on the predicted stages 1..N: heights >= ``z_min_m``, |roll| and
    |pitch| <= ``tilt_max_rad``. Their exact penalty is ``l1 v + l2 v^2 / 2`` on the largest
    violation ``v`` of each kind (metres, radians)."""

    z_min_m: float
    tilt_max_rad: float
    l1: float
    l2: float

    def rows(self, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(src, sign, base): soft row r reads ``sign_r * c[src_r] >= base_r`` with
        ``c = [z_1..z_N, roll_1..roll_N, pitch_1..pitch_N]``: heights, then +-roll, +-pitch."""
        n = horizon
        z, r, p = np.arange(n), np.arange(n, 2 * n), np.arange(2 * n, 3 * n)
        src = np.concatenate([z, r, r, p, p])
        sign = np.concatenate([np.ones(2 * n), -np.ones(n), np.ones(n), -np.ones(n)])
        base = np.concatenate([np.full(n, self.z_min_m), np.full(4 * n, -self.tilt_max_rad)])
        return src, sign, base

    def penalty(self, z, roll, pitch):
        """The exact penalty, a casadi expression of the stages' values."""
        vz = cs.fmax(self.z_min_m - cs.mmin(z), 0.0)
        vt = cs.fmax(cs.mmax(cs.fabs(cs.vertcat(roll, pitch))) - self.tilt_max_rad, 0.0)
        return self.l1 * (vz + vt) + 0.5 * self.l2 * (vz * vz + vt * vt)


def shooting_functions(F: cs.Function, horizon: int, q_diag, p_diag, r_diag, u_e: float,
                       soft: SoftRows, step_scale: float) -> tuple[cs.Function, cs.Function]:
    """Single-shooting functions of the plan ``U`` (rotor speeds, stage-major, 4N long).

    ``lin(x0, U, Yr) -> (ry, Jy, X, CT, c_lo, merit)``: everything a Gauss-Newton (RTI/SQP)
    step needs, for its QP in the scaled step ``d = dU / step_scale``: the weighted output
    residuals ``ry = [sqrt(Q)(y_1 - yr_1); ...; sqrt(P)(y_N - yr_N)]``, their Jacobian in
    ``d`` (6N x 4N, dense), the predicted states ``X`` ((N+1) x 12, row-major flattened), the
    soft rows ``C d + s >= c_lo`` linearised (``CT`` is C transposed, so that its
    column-major buffer is C row by row; rows as :meth:`SoftRows.rows`), and the merit:
    cost (12) plus the soft rows' exact penalty. The input term of (12) is linear in U and
    added outside.

    ``rollout(x0, U, Yr) -> (X, cost, merit)``: the prediction, the cost (12) and the merit.
    ``Yr`` is the reference (N+1) x 6 row-major flattened, ``y = [p, euler]``.
    """
    sq = [cs.DM([float(v) ** 0.5 for v in w]) for w in (q_diag, p_diag)]
    r_u = cs.DM([float(v) for v in r_diag] * horizon)
    lin = _linearisation(F, horizon, sq, r_u, u_e, soft, step_scale)
    x0 = cs.SX.sym("x0", NX)
    U = cs.SX.sym("U", NU * horizon)
    Yr = cs.SX.sym("Yr", NY * (horizon + 1))
    x = x0
    xs, res = [x0], []
    for k in range(horizon):
        x = F(x, U[NU * k:NU * (k + 1)])
        xs.append(x)
        w = sq[1] if k == horizon - 1 else sq[0]
        res.append(w * (x[:NY] - Yr[NY * (k + 1):NY * (k + 2)]))
    cost = _cost(x0, U, Yr, cs.vertcat(*res), sq, r_u, u_e)
    merit = cost + soft.penalty(*(cs.vertcat(*[xk[i] for xk in xs[1:]]) for i in (2, 3, 4)))
    rollout = cs.Function("leader_rollout", [x0, U, Yr], [cs.vertcat(*xs), cost, merit],
                          ["x0", "U", "Yr"], ["X", "cost", "merit"])
    return lin, rollout


def _cost(x0, U, Yr, ry, sq, r_u, u_e):
    """Cost (12) from the stage residuals ``ry`` (stages 1..N) and the fixed stage 0."""
    e0 = sq[0] * (x0[:NY] - Yr[:NY])
    return cs.sumsqr(e0) + cs.sumsqr(ry) + cs.sum1(r_u * (U - u_e) ** 2)


def _linearisation(F: cs.Function, horizon: int, sq: list, r_u, u_e: float, soft: SoftRows,
                   step_scale: float) -> cs.Function:
    """``lin`` of :func:`shooting_functions`, condensed stage by stage.

    Each stage's Jacobians ``A_k = dF/dx``, ``B_k = dF/du`` come from one small SX function;
    the sensitivities of the predicted states to the plan follow by the chain rule,
    ``S_{k+1} = [A_k S_k, B_k, 0]`` (12 x 4N, causal). Generated C stays small (a stage
    function called N times plus sparse products), so it compiles in seconds;
    differentiating the whole rollout at once gives the same numbers but a C file ~15x
    larger (minutes to compile under load).
    """
    xs_, us_ = cs.SX.sym("x", NX), cs.SX.sym("u", NU)
    xn_ = F(xs_, us_)
    stage = cs.Function("leader_stage_jac", [xs_, us_], [xn_, cs.jacobian(xn_, xs_), cs.jacobian(xn_, us_)])
    nu = NU * horizon
    x0, U, Yr = cs.MX.sym("x0", NX), cs.MX.sym("U", nu), cs.MX.sym("Yr", NY * (horizon + 1))
    x, xs, res = x0, [x0], []
    S: list[cs.MX] = []
    for k in range(horizon):
        x, A, B = stage(x, U[NU * k:NU * (k + 1)])
        blocks = [cs.mtimes(A, S[-1][:, :NU * k])] if k else []
        S.append(cs.horzcat(*blocks, B, cs.MX(NX, nu - NU * (k + 1))))
        xs.append(x)
        w = sq[1] if k == horizon - 1 else sq[0]
        res.append(w * (x[:NY] - Yr[NY * (k + 1):NY * (k + 2)]))
    ry = cs.vertcat(*res)
    Jy = step_scale * cs.vertcat(*[cs.diag(sq[1] if k == horizon - 1 else sq[0]) @ S[k][:NY, :]
                                   for k in range(horizon)])
    c = cs.vertcat(*[cs.vertcat(*[xk[i] for xk in xs[1:]]) for i in (2, 3, 4)])
    Jc = cs.vertcat(*[cs.vertcat(*[S[k][i, :] for k in range(horizon)]) for i in (2, 3, 4)])
    src, sign, base = soft.rows(horizon)
    C = cs.diag(cs.DM(step_scale * sign)) @ Jc[[int(i) for i in src], :]
    c_lo = cs.DM(base) - cs.DM(sign) * c[[int(i) for i in src]]
    n = horizon
    merit = _cost(x0, U, Yr, ry, sq, r_u, u_e) + soft.penalty(c[:n], c[n:2 * n], c[2 * n:])
    return cs.Function("leader_lin", [x0, U, Yr],
                       [ry, cs.densify(Jy), cs.vertcat(*xs), cs.densify(C.T), c_lo, merit],
                       ["x0", "U", "Yr"], ["ry", "Jy", "X", "CT", "c_lo", "merit"])


def multiple_shooting_nlp(F: cs.Function, horizon: int, q_diag, p_diag, r_diag,
                          u_e: float) -> dict:
    """Problem P1 as a multiple-shooting NLP for casadi's ``nlpsol`` (ipopt, fatrop).

    Variables are stage-interleaved ``w = [x_0, u_0, x_1, u_1, ..., x_N]`` and the
    constraints stage-ordered ``[x_0 - x0; x_1 - F(x_0, u_0); ...]``: the layout fatrop's
    automatic structure detection needs (and harmless for ipopt). Parameters
    ``p = [x0 (12); Yr ((N+1) x 6 row-major)]``.
    """
    Q, P = cs.diag(cs.DM(list(q_diag))), cs.diag(cs.DM(list(p_diag)))
    R = cs.diag(cs.DM(list(r_diag)))
    x0p = cs.SX.sym("x0", NX)
    Yr = cs.SX.sym("Yr", NY * (horizon + 1))
    xs = [cs.SX.sym(f"x{k}", NX) for k in range(horizon + 1)]
    us = [cs.SX.sym(f"u{k}", NU) for k in range(horizon)]
    w, g, J = [], [xs[0] - x0p], 0
    for k in range(horizon):
        e = xs[k][:NY] - Yr[NY * k:NY * (k + 1)]
        du = us[k] - u_e
        J += cs.bilin(Q, e, e) + cs.bilin(R, du, du)
        w += [xs[k], us[k]]
        g.append(xs[k + 1] - F(xs[k], us[k]))
    e = xs[horizon][:NY] - Yr[NY * horizon:]
    J += cs.bilin(P, e, e)
    w.append(xs[horizon])
    return {"x": cs.vertcat(*w), "p": cs.vertcat(x0p, Yr), "f": J, "g": cs.vertcat(*g)}
