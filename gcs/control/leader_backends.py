"""Solvers behind :class:`gcs.control.leader_nmpc.LeaderMpc` (internal to the leader MPC).

:class:`LeaderModel` owns the casadi functions (compiled when possible);
:class:`GaussNewtonOsqp` is the RTI / SQP scheme (condensed QP, osqp called directly with
in-place updates, so the sparsity pattern is fixed once and only numbers change per sample);
:class:`NlpsolBackend` wraps casadi ``nlpsol`` (ipopt, fatrop) for the reference schemes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as cs
import numpy as np
import osqp
import scipy.sparse as sp

from gcs.control.casadi_model import (NU, NX, NY, BufferedCall, compile_functions,
                                      discrete_step_function, multiple_shooting_nlp,
                                      shooting_functions)
from vehicles.params import QuadParams

if TYPE_CHECKING:
    from gcs.control.leader_nmpc import LeaderMpcConfig, LeaderMpcStatus

U_SCALE_RAD_S = 100.0
"""The QP works in du / U_SCALE_RAD_S: rotor speeds in hundreds of rad/s bring the Hessian
(position sensitivities ~1e-3 m per rad/s, R = 1e-5) near unit scale, which osqp's ADMM
needs to converge in few iterations."""

__all__ = ["LeaderModel", "GaussNewtonOsqp", "NlpsolBackend", "BackendOut", "has_fatrop"]


def has_fatrop() -> bool:
    return bool(cs.has_nlpsol("fatrop"))


def _status():
    from gcs.control.leader_nmpc import LeaderMpcStatus  # the enum lives with the public API

    return LeaderMpcStatus


@dataclass(frozen=True)
class BackendOut:
    plan_u: np.ndarray | None  # (N, 4), None when nothing usable came out
    status: "LeaderMpcStatus"
    iterations: int
    solver_time_s: float
    qp_iterations: int = 0


class LeaderModel:
    """The discretised prediction model and the shooting functions built from it."""

    def __init__(self, params: QuadParams, cfg: "LeaderMpcConfig") -> None:
        from gcs.control.leader_nmpc import LeaderScheme

        self.horizon = n = cfg.horizon
        self._z_min, self._l1, self._l2 = cfg.z_min_m, cfg.z_slack_l1, cfg.z_slack_l2
        u_e = params.hover_omega_rad_s
        self.F = discrete_step_function(params, cfg.sample_s, cfg.rk4_substeps, cfg.discretisation)
        lin, roll = shooting_functions(self.F, n, cfg.q_diag, cfg.p_diag, cfg.r_diag, u_e)
        x0, U, Yr = (cs.SX.sym(name, k) for name, k in (("x0", NX), ("U", NU * n), ("Yr", NY * (n + 1))))
        cost = roll(x0, U, Yr)[1]
        self._grad = cs.Function("leader_grad", [x0, U, Yr], [cost, cs.gradient(cost, U)])
        gn = cfg.scheme in (LeaderScheme.RTI_OSQP, LeaderScheme.SQP_OSQP)
        fns, self.compiled = compile_functions([lin, roll] if gn else [roll],
                                               enabled=cfg.compile_c and gn, cache_dir=cfg.cache_dir)
        self.lin = BufferedCall(fns[0]) if gn else None
        self._roll = BufferedCall(fns[-1])

    def rollout(self, x0: np.ndarray, plan_u: np.ndarray, y_ref: np.ndarray) -> tuple[np.ndarray, float]:
        """Predicted states (N+1, 12) of ``plan_u`` and its cost (12)."""
        X, cost = self._roll(x0, plan_u, y_ref)
        return X.reshape(self.horizon + 1, NX).copy(), float(cost[0])

    def merit(self, x0: np.ndarray, y_ref: np.ndarray, plan_u: np.ndarray) -> float:
        """Cost (12) plus the exact penalty on predicted heights below z_min (inf if it diverges)."""
        X, cost = self.rollout(x0, plan_u, y_ref)
        viol = np.maximum(self._z_min - X[1:, 2], 0.0)
        m = cost + self._l1 * viol.sum() + 0.5 * self._l2 * viol @ viol
        return float(m) if np.isfinite(m) else np.inf

    def cost_gradient(self, x0, y_ref, plan_u) -> tuple[float, np.ndarray]:
        c, g = self._grad(x0, plan_u.reshape(-1), y_ref.reshape(-1))
        return float(c), np.asarray(g).reshape(self.horizon, NU)


class GaussNewtonOsqp:
    """Gauss-Newton SQP on the condensed P1; ``rti`` = one iteration per sample.

    QP variables: ``[du (4N), s (N)]``; rows: ``lo - U <= du <= hi - U``;
    ``z + Jz du + s >= z_min``; ``s >= 0``. Cost ``0.5 du'(J'J + R)du + (J'r + R(U - u_e))'du
    + l1 sum(s) + 0.5 l2 |s|^2``.
    """

    def __init__(self, model: LeaderModel, cfg: "LeaderMpcConfig", u_e: float, lo: float, hi: float) -> None:
        from gcs.control.leader_nmpc import LeaderScheme

        assert model.lin is not None
        self._m, self._cfg = model, cfg
        self._rti = cfg.scheme is LeaderScheme.RTI_OSQP
        self._u_e, self._lo, self._hi = u_e, lo, hi
        n = cfg.horizon
        self._nu = nu = NU * n
        self._r = np.tile(np.asarray(cfg.r_diag), n)
        # P: upper triangle of the dense du block (CSC: column j holds rows 0..j), slack diagonal.
        self._pi = np.concatenate([np.arange(j + 1) for j in range(nu)])
        self._pj = np.repeat(np.arange(nu), np.arange(1, nu + 1))
        p_rows = np.concatenate([self._pi, nu + np.arange(n)])
        p_cols = np.concatenate([self._pj, nu + np.arange(n)])
        # A: identity on du; z_{k+1} depends on u_0..u_k only (block lower triangle); slacks.
        jz = [(k, j) for j in range(nu) for k in range(j // NU, n)]
        self._jz_k = np.array([k for k, _ in jz])
        self._jz_j = np.array([j for _, j in jz])
        rows = np.concatenate([np.arange(nu), nu + self._jz_k, nu + np.arange(n), nu + n + np.arange(n)])
        cols = np.concatenate([np.arange(nu), self._jz_j, nu + np.arange(n), nu + np.arange(n)])
        m_rows = nu + 2 * n
        # Fix the CSC order once and remember where each block's values go.
        order = np.lexsort((rows, cols))
        self._A_rows, self._A_cols = rows[order], cols[order]
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        self._jz_pos = inv[nu:nu + self._jz_k.size]
        self._Ax = np.ones(order.size)
        self._l = np.concatenate([np.zeros(nu), np.zeros(n), np.zeros(n)])
        self._u = np.concatenate([np.zeros(nu), np.full(n, np.inf), np.full(n, np.inf)])
        self._q = np.concatenate([np.zeros(nu), np.full(n, cfg.z_slack_l1)])
        self._px_slack = np.full(n, cfg.z_slack_l2)
        # Set up osqp once, on the linearisation about hover at the origin.
        hover = np.full((n, NU), u_e)
        self._su = U_SCALE_RAD_S
        Px, g, Ax, self._l, self._u = self._qp_data(np.zeros(NX), np.zeros((n + 1, NY)),
                                                                hover.reshape(-1))
        self._q[:nu] = self._su * g
        P = sp.csc_matrix((Px, (p_rows, p_cols)), shape=(nu + n, nu + n))
        A = sp.csc_matrix((Ax, (self._A_rows, self._A_cols)), shape=(m_rows, nu + n))
        assert P.nnz == Px.size and A.nnz == Ax.size  # no entry merged or dropped
        self._prob = osqp.OSQP()
        self._prob.setup(P, self._q, A, self._l, self._u, verbose=False, eps_abs=cfg.qp_eps,
                         eps_rel=cfg.qp_eps, max_iter=cfg.qp_max_iter, polishing=True,
                         warm_starting=True)
        self._x_zero = np.zeros(nu + n)

    def _qp_data(self, x0: np.ndarray, y_ref: np.ndarray, U: np.ndarray):
        nu, n = self._nu, self._cfg.horizon
        ry, jy, X, jz = self._m.lin(x0, U, y_ref)
        Jy = jy.reshape(nu, NY * n).T  # casadi buffers are column-major
        Jz = jz.reshape(nu, n).T
        with np.errstate(all="ignore"):  # a diverging guess is caught by the caller
            H = Jy.T @ Jy
            g = Jy.T @ ry + self._r * (U - self._u_e)
        H[np.diag_indices(nu)] += self._r + self._cfg.step_reg
        su = self._su
        Px = np.concatenate([(su * su) * H[self._pi, self._pj], self._px_slack])
        self._Ax[self._jz_pos] = su * Jz[self._jz_k, self._jz_j]
        self._l[:nu] = (self._lo - U) / su
        self._u[:nu] = (self._hi - U) / su
        self._l[nu:nu + n] = self._cfg.z_min_m - X[NX + 2::NX]
        return Px, g, self._Ax, self._l, self._u

    def _line_search(self, x0, y_ref, U, du):
        """Backtrack the Gauss-Newton step on the exact-penalty merit (cost + height violation).

        Far from the reference (a leader on the ground 6 m from the spiral) the full step of
        the linearised problem overshoots; halving it until the nonlinear merit decreases keeps
        the iteration monotone. Each trial is one compiled rollout (a few microseconds).
        """
        m0 = self._m.merit(x0, y_ref, U)
        alpha = 1.0
        for _ in range(self._cfg.line_search_steps):
            trial = np.clip(U + alpha * du, self._lo, self._hi)
            if self._m.merit(x0, y_ref, trial) <= m0:
                return trial, alpha * du, True
            alpha *= 0.5
        return np.clip(U + alpha * du, self._lo, self._hi), alpha * du, False

    def solve(self, x0: np.ndarray, y_ref: np.ndarray, guess: np.ndarray, cold: bool) -> BackendOut:
        """Gauss-Newton iterations from ``guess``; RTI does one, except on a ``cold`` start.

        A cold start (no previous plan to shift) iterates to convergence like SQP: one step
        from hover is a poor plan, and every later RTI step would inherit it.
        """
        S = _status()
        cfg, nu = self._cfg, self._nu
        U = guess.reshape(-1).copy()
        rti = self._rti and not cold
        n_iter = min(cfg.max_iter, 1) if rti else cfg.max_iter
        t_s, qp_it, done, inexact = 0.0, 0, 0, False
        status = S.FAILED if n_iter == 0 else S.NOT_CONVERGED
        for _ in range(n_iter):
            Px, g, Ax, lo, up = self._qp_data(x0, y_ref, U)
            if not (np.all(np.isfinite(Px)) and np.all(np.isfinite(g)) and np.all(np.isfinite(Ax))):
                return BackendOut(None, S.FAILED, done, t_s, qp_it)  # the prediction blew up
            self._q[:nu] = self._su * g
            self._prob.update(q=self._q, l=lo, u=up, Px=Px, Ax=Ax)
            self._prob.warm_start(x=self._x_zero)
            res = self._prob.solve(raise_error=False)
            t_s += float(res.info.run_time)
            qp_it += int(res.info.iter)
            st = res.info.status_val
            solved = st in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
            if not solved and st is not osqp.SolverStatus.OSQP_MAX_ITER_REACHED:
                infeasible = st in (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
                                    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE)
                return BackendOut(None, S.INFEASIBLE if infeasible else S.FAILED, done, t_s, qp_it)
            du = self._su * res.x[:nu]
            if not np.all(np.isfinite(du)):
                return BackendOut(None, S.FAILED, done, t_s, qp_it)
            U, du, decreased = self._line_search(x0, y_ref, U, du)
            if not solved:
                # ADMM ran out of iterations: its iterate is still a usable (inexact) step if
                # it lowers the nonlinear merit; the result then says NOT_CONVERGED.
                if not decreased:
                    return BackendOut(None, S.FAILED, done, t_s, qp_it)
                inexact = True
            done += 1
            if rti or float(np.max(np.abs(du))) < cfg.sqp_tol_rad_s:
                status = S.NOT_CONVERGED if inexact else S.SOLVED
                break
        plan = U.reshape(cfg.horizon, NU) if done else None
        return BackendOut(plan, status, done, t_s, qp_it)


class NlpsolBackend:
    """P1 as a multiple-shooting NLP solved by a casadi ``nlpsol`` plugin (ipopt, fatrop)."""

    def __init__(self, model: LeaderModel, cfg: "LeaderMpcConfig", u_e: float, lo: float, hi: float,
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
        self._w0 = np.zeros(nw)

    def solve(self, x0: np.ndarray, y_ref: np.ndarray, guess: np.ndarray, cold: bool) -> BackendOut:
        S = _status()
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
