"""Solvers behind :class:`gcs.control.leader_nmpc.LeaderMpc` (internal to the leader MPC).

:class:`LeaderModel` owns the casadi functions (compiled when possible);
:class:`GaussNewton` is the RTI / SQP scheme (the condensed QP of :mod:`gcs.control.leader_qp`,
solved by daqp or osqp, each keeping its workspace and only numbers changing per sample);
:class:`NlpsolBackend` wraps casadi ``nlpsol`` (ipopt, fatrop) for the reference schemes.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as cs
import numpy as np

from gcs.control.casadi_model import (
    NU,
    NX,
    NY,
    SoftRows,
    discrete_step_function,
    multiple_shooting_nlp,
    shooting_functions,
)
from gcs.control.leader_config import LeaderMpcConfig, LeaderMpcStatus
from gcs.control.leader_qp import DaqpQp, OsqpQp, QpStatus
from vehicles.compiled import BufferCall, compiled_cached
from vehicles.params import QuadParams

U_SCALE_RAD_S = 100.0
"""The QP works in du / U_SCALE_RAD_S: rotor speeds in hundreds of rad/s bring the Hessian
(position sensitivities ~1e-3 m per rad/s, R = 1e-5) near unit scale, which osqp's ADMM
needs to converge in few iterations (and which keeps daqp's tolerances meaningful)."""

RESEED_FLOOR = 1e-2
"""The shifted plan is replaced by hover only if its merit is also this much larger in
absolute terms: on the reference both merits are ~0 and their ratio means nothing."""

_MERIT_RTOL = 1e-9
"""A trial step is accepted when the merit grows by at most this (relative to max(1, merit)):
on the reference the merit is round-off, and halving a step to beat round-off only costs time."""

__all__ = ["LeaderModel", "GaussNewton", "NlpsolBackend", "BackendOut", "has_fatrop", "hold_tilt_rad"]


def has_fatrop() -> bool:
    return bool(cs.has_nlpsol("fatrop"))


@dataclass(frozen=True)
class BackendOut:
    plan_u: np.ndarray | None  # (N, 4), None when nothing usable came out
    status: LeaderMpcStatus
    iterations: int
    solver_time_s: float
    qp_iterations: int = 0
    plan_x: np.ndarray | None = None  # (N+1, 12) the prediction of plan_u, when the backend has it
    cost: float | None = None  # cost (12) of plan_u, with plan_x
    reseeded: bool = False  # the guess was replaced by hover (see GaussNewton.solve)


def hold_tilt_rad(params: QuadParams) -> float:
    """The largest tilt at which the rotors at their limit still carry the weight."""
    return math.acos(min(1.0, params.mass_kg * params.g_m_s2 / params.thrust_max_n))


class LeaderModel:
    """The discretised prediction model and the shooting functions built from it, with the
    soft constraints (heights >= z_min, |roll|, |pitch| <= the tilt limit) in them.

    The compiled functions are cached per machine under the settings they are built from,
    so a later run loads them without building their expression graphs; the graphs are
    built only when needed (a first run, the casadi VM, the NLP schemes, the gradient)."""

    def __init__(self, params: QuadParams, cfg: LeaderMpcConfig) -> None:
        self.horizon = cfg.horizon
        self.z_min_m = cfg.z_min_m
        self.tilt_max_rad = min(cfg.tilt_max_rad, hold_tilt_rad(params))
        self.soft = SoftRows(cfg.z_min_m, self.tilt_max_rad, cfg.z_slack_l1, cfg.z_slack_l2)
        self._params, self._cfg = params, cfg
        self._graphs: tuple[cs.Function, cs.Function] | None = None
        self._grad: cs.Function | None = None
        gn = cfg.scheme.gauss_newton
        spec = (params, cfg.sample_s, cfg.rk4_substeps, cfg.discretisation, cfg.horizon, tuple(cfg.q_diag),
                tuple(cfg.p_diag), tuple(cfg.r_diag), self.soft, U_SCALE_RAD_S)
        fns = []
        flags = []
        for which, name in ((0, "leader_lin"), (1, "leader_rollout")):
            if which == 0 and not gn:
                continue
            fn, ok = compiled_cached(name, spec, lambda w=which: self.graphs[w], packages=("vehicles", "gcs.control"),
                                     cache_dir=cfg.cache_dir, enabled=cfg.compile_c and gn)
            fns.append(fn)
            flags.append(ok)
        self.compiled = all(flags)
        self.lin = BufferCall(fns[0]) if gn else None
        self._roll = BufferCall(fns[-1])

    @functools.cached_property
    def F(self) -> cs.Function:
        cfg = self._cfg
        return discrete_step_function(self._params, cfg.sample_s, cfg.rk4_substeps, cfg.discretisation)

    @property
    def graphs(self) -> tuple[cs.Function, cs.Function]:
        """(lin, rollout) of :func:`~gcs.control.casadi_model.shooting_functions`, built once."""
        if self._graphs is None:
            cfg = self._cfg
            self._graphs = shooting_functions(self.F, self.horizon, cfg.q_diag, cfg.p_diag, cfg.r_diag,
                                              self._params.hover_omega_rad_s, self.soft, U_SCALE_RAD_S)
        return self._graphs

    def rollout(self, x0: np.ndarray, plan_u: np.ndarray, y_ref: np.ndarray) -> tuple[np.ndarray, float]:
        """Predicted states (N+1, 12) of ``plan_u`` and its cost (12)."""
        X, cost, _m = self._roll(x0, plan_u, y_ref)
        return X.reshape(self.horizon + 1, NX).copy(), float(cost[0])

    def merit(self, x0: np.ndarray, y_ref: np.ndarray, plan_u: np.ndarray) -> tuple[float, np.ndarray, float]:
        """(cost (12) + the soft rows' exact penalty, inf if it diverges; the prediction; the cost)."""
        X, cost, m = self._roll(x0, plan_u, y_ref)
        mv = float(m[0])
        return (mv if math.isfinite(mv) else math.inf), X.reshape(self.horizon + 1, NX).copy(), float(cost[0])

    def cost_gradient(self, x0, y_ref, plan_u) -> tuple[float, np.ndarray]:
        if self._grad is None:
            n = self.horizon
            x0s, U, Yr = (cs.SX.sym(name, k) for name, k in (("x0", NX), ("U", NU * n), ("Yr", NY * (n + 1))))
            cost = self.graphs[1](x0s, U, Yr)[1]
            self._grad = cs.Function("leader_grad", [x0s, U, Yr], [cost, cs.gradient(cost, U)])
        c, g = self._grad(x0, plan_u.reshape(-1), y_ref.reshape(-1))
        return float(c), np.asarray(g).reshape(self.horizon, NU)


class GaussNewton:
    """Gauss-Newton SQP on the condensed P1; RTI schemes do one iteration per sample.

    QP (:mod:`gcs.control.leader_qp`) in the scaled step ``d = du / U_SCALE_RAD_S``:
    ``lo - U <= du <= hi - U``; the soft rows (heights >= z_min, +-roll, +-pitch <= tilt)
    linearised, ``C d + s >= c_lo``, with one slack shared by the height rows and one by the
    tilt rows; cost ``0.5 du'(J'J + R + reg)du + (J'r + R(U - u_e))'du + l1 sum(s) +
    0.5 l2 |s|^2``. The casadi ``lin`` gives J, C, c_lo and the merit in one call; the QP
    goes to daqp (dense active set, warm working set) or osqp.
    """

    def __init__(self, model: LeaderModel, cfg: LeaderMpcConfig, u_e: float, lo: float, hi: float) -> None:
        assert model.lin is not None
        self._lin = model.lin
        self._m, self._cfg = model, cfg
        self._rti = cfg.scheme.rti
        self._u_e, self._lo, self._hi = u_e, lo, hi
        n = cfg.horizon
        self._nu = nu = NU * n
        self._r_reg = np.tile(np.asarray(cfg.r_diag), n) + cfg.step_reg
        self._r = np.tile(np.asarray(cfg.r_diag), n)
        # Soft rows, stage-major within each block: z_k >= z_min, +-roll_k, +-pitch_k <= tilt.
        # A row of stage k depends on the inputs of stages 0..k only. The height rows share
        # one slack and the tilt rows another: each penalises its largest violation (an exact
        # penalty too), and the dense QP keeps 42 variables instead of 60 (daqp's work grows
        # with their cube: measured 88 against 170 us per solve).
        causal = np.arange(nu)[None, :] < NU * (np.arange(n)[:, None] + 1)
        pattern = np.vstack([causal] * 5)
        slack_of_row = np.concatenate([np.zeros(n, dtype=int), np.ones(4 * n, dtype=int)])
        w1, w2 = np.full(2, cfg.z_slack_l1), np.full(2, cfg.z_slack_l2)
        self._su = U_SCALE_RAD_S
        self._n_rows = 5 * n
        self._diag = np.arange(nu) * (nu + 1)  # flat indices of H's diagonal
        self._reg_su2 = self._su * self._su * self._r_reg
        if cfg.scheme.osqp:
            self._qp: DaqpQp | OsqpQp = OsqpQp(nu, pattern, slack_of_row, w1, w2,
                                               eps=cfg.qp_eps, max_iter=cfg.qp_max_iter)
        else:
            self._qp = DaqpQp(nu, pattern, slack_of_row, w1, w2)

    def _trial(self, x0, y_ref, U) -> tuple[float, np.ndarray, float]:
        """Merit (cost + penalty, inf if it diverges), prediction and cost of a plan."""
        return self._m.merit(x0, y_ref, U.reshape(-1, NU))

    def _line_search(self, x0, y_ref, U, du, m0):
        """Backtrack the Gauss-Newton step on the merit (cost + the soft rows' exact penalty).

        Far from the reference the full step of the linearised problem can overshoot;
        halving it until the nonlinear merit decreases keeps the iteration monotone. Each
        trial is one compiled rollout; the accepted one's prediction is returned with it.
        """
        alpha = 1.0
        m_ok = m0 + _MERIT_RTOL * max(1.0, m0)  # round-off: on the reference m0 is ~1e-12
        for _ in range(max(self._cfg.line_search_steps, 1)):
            trial = np.minimum(np.maximum(U + alpha * du, self._lo), self._hi)
            m, X, cost = self._trial(x0, y_ref, trial)
            if m <= m_ok or self._cfg.line_search_steps == 0:
                return trial, alpha * du, True, X, cost
            alpha *= 0.5
        trial = np.minimum(np.maximum(U + alpha * du, self._lo), self._hi)
        m, X, cost = self._trial(x0, y_ref, trial)
        return trial, alpha * du, False, X, cost

    def solve(self, x0: np.ndarray, y_ref: np.ndarray, guess: np.ndarray, cold: bool,
              hover: np.ndarray | None = None) -> BackendOut:
        """Gauss-Newton iterations from ``guess``; RTI does one, except on a ``cold`` start.

        A cold start (no previous plan to shift) iterates to convergence like SQP: one step
        from hover is a poor plan, and every later RTI step would inherit it. With ``hover``,
        the guess is replaced by it when its merit is ``reinit_ratio`` times (and
        ``RESEED_FLOOR`` more than) hover's: the state jumped away from the plan (the plant's
        ground contact levels and stops the vehicle, which the model does not know). The
        shifted plan's merit comes with its linearisation, so this costs one rollout only
        when that merit is not already tiny.
        """
        S = LeaderMpcStatus
        cfg, nu, su = self._cfg, self._nu, self._su
        U = guess.reshape(-1).copy()
        rti = self._rti and not cold
        n_iter = min(cfg.max_iter, 1) if rti else cfg.max_iter
        t_s, qp_it, done, inexact = 0.0, 0, 0, False
        status = S.FAILED if n_iter == 0 else S.NOT_CONVERGED
        X = cost = None
        reseeded = False
        for it in range(n_iter):
            ry, js, _X, ct, c_lo, merit = self._lin(x0, U, y_ref)
            m0 = float(merit[0])
            if it == 0 and hover is not None and not cold and not m0 <= RESEED_FLOOR:
                m_hover = self._m.merit(x0, y_ref, hover)[0]
                if not m0 <= cfg.reinit_ratio * m_hover + RESEED_FLOOR:
                    U, reseeded = hover.reshape(-1).copy(), True
                    ry, js, _X, ct, c_lo, merit = self._lin(x0, U, y_ref)
                    m0 = float(merit[0])
            if not (math.isfinite(m0) and math.isfinite(float(js.sum()) + float(ct.sum()))):
                return BackendOut(None, S.FAILED, done, t_s, qp_it, reseeded=reseeded)  # the prediction blew up
            Js = js.reshape(nu, -1)  # (4N, 6N): su * Jy transposed (casadi buffers are column-major)
            H = Js @ Js.T
            H.flat[self._diag] += self._reg_su2
            g = Js @ ry + su * self._r * (U - self._u_e)
            out = self._qp.solve(H, g, (self._lo - U) / su, (self._hi - U) / su,
                                 ct.reshape(self._n_rows, nu), c_lo)
            t_s += out.solve_time_s
            qp_it += out.iterations
            if out.status is QpStatus.INFEASIBLE:
                return BackendOut(None, S.INFEASIBLE, done, t_s, qp_it, reseeded=reseeded)
            if out.status is QpStatus.FAILED:
                return BackendOut(None, S.FAILED, done, t_s, qp_it, reseeded=reseeded)
            du = su * out.d
            U, du, decreased, X, cost = self._line_search(x0, y_ref, U, du, m0)
            if out.status is QpStatus.INACCURATE:
                # The QP solver ran out of iterations: its iterate is still a usable (inexact)
                # step if it lowers the nonlinear merit; the result then says NOT_CONVERGED.
                if not decreased:
                    return BackendOut(None, S.FAILED, done, t_s, qp_it, reseeded=reseeded)
                inexact = True
            done += 1
            if rti or float(np.max(np.abs(du))) < cfg.sqp_tol_rad_s:
                status = S.NOT_CONVERGED if inexact else S.SOLVED
                break
        if not done:
            return BackendOut(None, status, done, t_s, qp_it, reseeded=reseeded)
        return BackendOut(U.reshape(cfg.horizon, NU), status, done, t_s, qp_it, X, cost, reseeded)


class NlpsolBackend:
    """P1 as a multiple-shooting NLP solved by a casadi ``nlpsol`` plugin (ipopt, fatrop)."""

    def __init__(self, model: LeaderModel, cfg: LeaderMpcConfig, u_e: float, lo: float, hi: float,
                 plugin: str) -> None:
        self._m, self._cfg = model, cfg
        n = cfg.horizon
        nlp = multiple_shooting_nlp(model.F, n, cfg.q_diag, cfg.p_diag, cfg.r_diag, u_e)
        common = {"print_time": False, "error_on_fail": False}
        if plugin == "ipopt":
            opts = {**common, "ipopt": {"print_level": 0, "sb": "yes", "max_iter": cfg.max_iter,
                                        "tol": cfg.nlp_tol}}
        elif plugin == "fatrop":
            opts = {**common, "structure_detection": "auto", "equality": [True] * nlp["g"].numel(),
                    "fatrop": {"print_level": 0, "max_iter": cfg.max_iter, "tol": cfg.nlp_tol}}
        else:
            raise ValueError(f"unknown nlpsol plugin {plugin!r}")
        self._solver = cs.nlpsol("leader_p1", plugin, nlp, opts)
        stage = NX + NU
        nw = n * stage + NX
        self._x_idx = np.concatenate([k * stage + np.arange(NX) for k in range(n + 1)])
        self._u_idx = np.concatenate([k * stage + NX + np.arange(NU) for k in range(n)])
        self._lbw, self._ubw = np.full(nw, -np.inf), np.full(nw, np.inf)
        self._lbw[self._u_idx], self._ubw[self._u_idx] = lo, hi
        self._lbw[[k * stage + 2 for k in range(1, n + 1)]] = cfg.z_min_m
        for i in (3, 4):  # |roll|, |pitch| <= the tilt limit, hard (as z >= z_min)
            idx = [k * stage + i for k in range(1, n + 1)]
            self._lbw[idx], self._ubw[idx] = -model.tilt_max_rad, model.tilt_max_rad
        self._w0 = np.zeros(nw)

    def solve(self, x0: np.ndarray, y_ref: np.ndarray, guess: np.ndarray, cold: bool) -> BackendOut:
        S = LeaderMpcStatus
        X, _ = self._m.rollout(x0, guess, y_ref)
        self._w0[self._x_idx] = X.reshape(-1)
        self._w0[self._u_idx] = guess.reshape(-1)
        sol = self._solver(x0=self._w0, p=np.concatenate([x0, y_ref.reshape(-1)]),
                           lbx=self._lbw, ubx=self._ubw, lbg=0.0, ubg=0.0)
        st = self._solver.stats()
        iters = int(st.get("iter_count", 0))
        t_s = float(st.get("t_wall_total", st.get("t_wall_solver", 0.0)))
        if not st.get("success", False):
            ret = str(st.get("return_status", ""))
            status = S.INFEASIBLE if "nfeasib" in ret else S.FAILED
            return BackendOut(None, status, iters, t_s)
        w = np.asarray(sol["x"]).reshape(-1)
        return BackendOut(w[self._u_idx].reshape(self._cfg.horizon, NU), S.SOLVED, iters, t_s)
