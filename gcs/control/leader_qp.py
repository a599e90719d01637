"""The condensed QP of P1's Gauss-Newton step, and the two solvers that take it (daqp, osqp).

One QP per Gauss-Newton iteration, in scaled step variables ``d`` (the rotor-speed step
divided by a constant, see :data:`gcs.control.leader_backends.U_SCALE_RAD_S`) and slacks
``s`` that soften the general rows (row r is softened by slack ``slack_of_row[r]``; several
rows may share one)::

    min  0.5 d' H d + g' d + w1' s + 0.5 s' diag(w2) s
    s.t. d_lo <= d <= d_hi,   s >= 0,   C d + E s >= c_lo      (E[r, slack_of_row[r]] = 1)

``H`` (n x n) is dense and positive definite; ``C`` (m x n) is dense but only its entries in
``c_pattern`` (fixed at construction: the rows are causal, a row of stage k depends on the
inputs 0..k) may be non-zero. The linear weights make the penalty exact: when the hard rows
``C d >= c_lo`` are feasible and w1 exceeds their multipliers the slacks are zero at the
optimum; a shared slack penalises the largest violation of its rows.

:class:`DaqpQp` (default) solves it by a dual active-set method on the dense data, warm
started from the previous working set; :class:`OsqpQp` by ADMM on the sparse data with
in-place updates (the pattern is set once). Both take the same arrays and return the same
:class:`QpOut`, so they can be compared on one problem (tests do).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import daqp
import numpy as np

__all__ = ["DaqpQp", "OsqpQp", "QpOut", "QpStatus"]


def _check_shapes(n, c_pattern, slack_of_row, w1, w2) -> tuple[int, int, int, np.ndarray]:
    """(n, m, ns, E) after checking that the pieces fit together."""
    c_pattern = np.asarray(c_pattern, dtype=bool)
    rows = np.asarray(slack_of_row)
    m = c_pattern.shape[0]
    if c_pattern.ndim != 2 or c_pattern.shape[1] != n or rows.shape != (m,):
        raise ValueError(f"c_pattern must be (m, {n}) and slack_of_row (m,), got {c_pattern.shape}, {rows.shape}")
    ns = int(rows.max()) + 1 if m else 0
    if m and (rows.min() < 0 or np.unique(rows).size != ns):
        raise ValueError("slack_of_row must use every slack 0..ns-1")
    if np.shape(w1) != (ns,) or np.shape(w2) != (ns,) or np.any(np.asarray(w2) <= 0.0):
        raise ValueError(f"w1 and w2 must be {ns} weights (w2 > 0)")
    E = np.zeros((m, ns))
    E[np.arange(m), rows] = 1.0
    return n, m, ns, E


class QpStatus(enum.Enum):
    SOLVED = "solved"
    INACCURATE = "inaccurate"  # iteration limit: the iterate is returned, maybe still a usable step
    INFEASIBLE = "infeasible"
    FAILED = "failed"


@dataclass(frozen=True)
class QpOut:
    d: np.ndarray  # (n,) the step, scaled
    s: np.ndarray  # (ns,) the slacks
    status: QpStatus
    iterations: int
    solve_time_s: float  # as the solver reports it


class DaqpQp:
    """The QP by DAQP (dual active set, dense): one workspace, updated in place every solve."""

    def __init__(self, n: int, c_pattern: np.ndarray, slack_of_row: np.ndarray, w1: np.ndarray,
                 w2: np.ndarray, *, iter_limit: int = 1000) -> None:
        self.n, self.m, self.ns, E = _check_shapes(n, c_pattern, slack_of_row, w1, w2)
        m, ns = self.m, self.ns
        nv = n + ns
        self._H = np.zeros((nv, nv))
        self._H[n:, n:] = np.diag(np.asarray(w2, dtype=float))
        self._f = np.concatenate([np.zeros(n), np.asarray(w1, dtype=float)])
        self._A = np.zeros((m, nv))
        self._A[:, n:] = E
        # Simple bounds on all nv variables first, then the m general rows.
        self._bu = np.full(nv + m, np.inf)
        self._bl = np.zeros(nv + m)
        self._bl[:n] = -1.0
        self._bu[:n] = 1.0
        self._model = daqp.Model()
        self._H[:n, :n] = np.eye(n)
        flag, _ = self._model.setup(self._H, self._f, self._A, self._bu, self._bl)
        if flag < 0:
            raise RuntimeError(f"daqp setup failed (exit flag {flag})")
        self._model.settings = {"iter_limit": int(iter_limit)}

    def solve(self, H: np.ndarray, g: np.ndarray, d_lo: np.ndarray, d_hi: np.ndarray,
              C: np.ndarray, c_lo: np.ndarray) -> QpOut:
        n = self.n
        self._H[:n, :n] = H
        self._f[:n] = g
        self._A[:, :n] = C
        self._bl[:n], self._bu[:n] = d_lo, d_hi
        self._bl[n + self.ns:] = c_lo
        flag = self._model.update(H=self._H, f=self._f, A=self._A, bupper=self._bu, blower=self._bl)
        if flag < 0:  # H not positive definite (a diverged linearisation)
            return QpOut(np.zeros(n), np.zeros(self.ns), QpStatus.FAILED, 0, 0.0)
        x, _fval, flag, info = self._model.solve()
        if flag > 0:
            status = QpStatus.SOLVED
        elif flag == -1:
            status = QpStatus.INFEASIBLE
        elif flag == -4:
            status = QpStatus.INACCURATE
        else:
            status = QpStatus.FAILED
        return QpOut(x[:n], x[n:], status, int(info["iterations"]), float(info["solve_time"]))


class OsqpQp:
    """The QP by OSQP (ADMM, sparse): the pattern fixed once, values updated in place."""

    def __init__(self, n: int, c_pattern: np.ndarray, slack_of_row: np.ndarray, w1: np.ndarray,
                 w2: np.ndarray, *, eps: float = 1e-4, max_iter: int = 4000) -> None:
        self.n, self.m, self.ns, _E = _check_shapes(n, c_pattern, slack_of_row, w1, w2)
        import osqp  # here: the default back-end (daqp) runs without loading osqp and scipy.sparse
        import scipy.sparse as sp

        self._osqp = osqp
        m, ns = self.m, self.ns
        # P: the upper triangle of the dense d block (CSC: column j holds rows 0..j), slack diagonal.
        self._pi = np.concatenate([np.arange(j + 1) for j in range(n)])
        self._pj = np.repeat(np.arange(n), np.arange(1, n + 1))
        p_rows = np.concatenate([self._pi, n + np.arange(ns)])
        p_cols = np.concatenate([self._pj, n + np.arange(ns)])
        self._px_slack = np.asarray(w2, dtype=float).copy()
        # A: identity on d; [C E]; identity on the slacks.
        self._ck, self._cj = np.nonzero(c_pattern)
        rows = np.concatenate([np.arange(n), n + self._ck, n + np.arange(m), n + m + np.arange(ns)])
        cols = np.concatenate([np.arange(n), self._cj, n + np.asarray(slack_of_row), n + np.arange(ns)])
        order = np.lexsort((rows, cols))  # CSC order, fixed once
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        self._c_pos = inv[n:n + self._ck.size]
        self._Ax = np.ones(order.size)
        self._q = np.concatenate([np.zeros(n), np.asarray(w1, dtype=float)])
        self._l = np.concatenate([-np.ones(n), np.zeros(m + ns)])
        self._u = np.concatenate([np.ones(n), np.full(m + ns, np.inf)])
        Px = np.concatenate([np.eye(n)[self._pi, self._pj], self._px_slack])
        P = sp.csc_matrix((Px, (p_rows, p_cols)), shape=(n + ns, n + ns))
        A = sp.csc_matrix((self._Ax, (rows[order], cols[order])), shape=(n + m + ns, n + ns))
        assert P.nnz == Px.size and A.nnz == order.size  # no entry merged or dropped
        self._prob = osqp.OSQP()
        self._prob.setup(P, self._q, A, self._l, self._u, verbose=False, eps_abs=eps, eps_rel=eps,
                         max_iter=max_iter, polishing=True, warm_starting=True)
        self._x_zero = np.zeros(n + ns)

    def solve(self, H: np.ndarray, g: np.ndarray, d_lo: np.ndarray, d_hi: np.ndarray,
              C: np.ndarray, c_lo: np.ndarray) -> QpOut:
        n, m, ns = self.n, self.m, self.ns
        Px = np.concatenate([H[self._pi, self._pj], self._px_slack])
        self._Ax[self._c_pos] = C[self._ck, self._cj]
        self._q[:n] = g
        self._l[:n], self._u[:n] = d_lo, d_hi
        self._l[n:n + m] = c_lo
        self._prob.update(q=self._q, l=self._l, u=self._u, Px=Px, Ax=self._Ax)
        self._prob.warm_start(x=self._x_zero)  # the step from the (shifted) plan starts at 0
        res = self._prob.solve(raise_error=False)
        st = res.info.status_val
        S = self._osqp.SolverStatus
        if st in (S.OSQP_SOLVED, S.OSQP_SOLVED_INACCURATE):
            status = QpStatus.SOLVED
        elif st is S.OSQP_MAX_ITER_REACHED:
            status = QpStatus.INACCURATE
        elif st in (S.OSQP_PRIMAL_INFEASIBLE, S.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            status = QpStatus.INFEASIBLE
        else:
            status = QpStatus.FAILED
        x = np.asarray(res.x, dtype=float)
        if x.shape != (n + ns,) or not np.all(np.isfinite(x)):
            return QpOut(np.zeros(n), np.zeros(ns), QpStatus.FAILED, int(res.info.iter), float(res.info.run_time))
        return QpOut(x[:n], x[n:], status, int(res.info.iter), float(res.info.run_time))
