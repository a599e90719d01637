"""Dense convex QPs solved by a selectable back-end: the followers' P2/P3 and the onboard P4.

One problem shape, built once and updated every step::

    minimise   1/2 z' H z + q' z
    subject to lb <= z <= ub          (variable bounds)
               l  <= A z <= u         (general rows; +-1e30 is infinite: drops a side)

Back-ends (:class:`QpBackend`):

- ``DAQP``: a dual active-set solver for small dense QPs (Arnström et al.); exact to
  machine precision when it returns, warm-started from the previous active set.
- ``OSQP``: the operator-splitting solver; A and H become sparse matrices with a fixed
  pattern (``a_pattern``: entries that may become nonzero later). One extra variable, fixed
  to 1 by its own row and absent from the cost, keeps osqp's adaptive rho sane when the
  optimum is z = 0 with active rows (it normalises the primal residual by max|A z|).

Every solve returns a typed :class:`QpStatus`; the caller turns a status that is not
``usable`` into its own named fallback.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import ClassVar, NamedTuple, Protocol

import numpy as np

__all__ = ["QpBackend", "QpStatus", "QpSettings", "QpSolution", "DenseQpSolver", "make_dense_solver"]


class QpBackend(enum.Enum):
    DAQP = "daqp"
    OSQP = "osqp"


class QpStatus(enum.Enum):
    SOLVED = "solved"
    SOLVED_INACCURATE = "solved-inaccurate"
    MAX_ITER_REACHED = "max-iter-reached"
    TIME_LIMIT_REACHED = "time-limit-reached"
    PRIMAL_INFEASIBLE = "primal-infeasible"
    DUAL_INFEASIBLE = "dual-infeasible"
    SOLVER_ERROR = "solver-error"

    @property
    def usable(self) -> bool:
        return self in (QpStatus.SOLVED, QpStatus.SOLVED_INACCURATE)


@dataclass(frozen=True, slots=True)
class QpSettings:
    """Tolerances and limits. osqp reads all of them; daqp reads ``max_iter`` (its primal
    tolerance is its own default, 1e-6, far below osqp's) and ``warm_start``."""

    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    max_iter: int = 4000
    warm_start: bool = True
    check_termination: int | None = None  # osqp only; None: osqp's default

    def __post_init__(self) -> None:
        if not (self.eps_abs > 0.0 and self.eps_rel >= 0.0):
            raise ValueError("QpSettings needs eps_abs > 0 and eps_rel >= 0")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"QpSettings.max_iter must be an int >= 1, got {self.max_iter!r}")


class QpSolution(NamedTuple):
    """One solve (a named tuple: it is made on every control step)."""

    x: np.ndarray
    status: QpStatus
    iterations: int
    solve_time_s: float  # the solver's own time (setup excluded)


class DenseQpSolver(Protocol):
    backend: QpBackend
    row_lower: np.ndarray  # l and u of the rows, which ``update_rows`` sends as they are
    row_upper: np.ndarray

    def update(self, *, q: np.ndarray | None = None, lb: np.ndarray | None = None, ub: np.ndarray | None = None,
               l: np.ndarray | None = None, u: np.ndarray | None = None, a: np.ndarray | None = None,
               h: np.ndarray | None = None) -> None: ...

    def update_rows(self, q: np.ndarray, a: np.ndarray | None = None) -> None: ...

    def update_q(self, q: np.ndarray) -> None: ...

    def solve(self) -> QpSolution: ...

    def set_iteration_limit(self, max_iter: int) -> None: ...

    def cold_start(self) -> None: ...


_BIG = 1e30  # daqp's infinity


class _Daqp:
    """daqp.Model: variable bounds go first in its bound vectors, then the rows of A."""

    backend = QpBackend.DAQP
    # daqp exit flags: 1 optimal, 2 soft-optimal, -1 infeasible, -2 cycling, -3 unbounded,
    # -4 iteration limit, -5 non-convex, -6 overdetermined initial active set, -7 time limit.
    _STATUS: ClassVar[dict[int, QpStatus]] = {1: QpStatus.SOLVED, 2: QpStatus.SOLVED, -1: QpStatus.PRIMAL_INFEASIBLE,
               -3: QpStatus.DUAL_INFEASIBLE, -4: QpStatus.MAX_ITER_REACHED, -7: QpStatus.TIME_LIMIT_REACHED}

    def __init__(self, h, q, a, lb, ub, l, u, settings: QpSettings) -> None:
        import daqp

        self._n = h.shape[0]
        self._bu = np.clip(np.concatenate([ub, u]), -_BIG, _BIG)
        self._bl = np.clip(np.concatenate([lb, l]), -_BIG, _BIG)
        self.row_lower, self.row_upper = self._bl[self._n:], self._bu[self._n:]  # views
        self._warm = settings.warm_start
        self._h, self._q, self._a = np.array(h, float), np.array(q, float), np.array(a, float)
        self._model = daqp.Model()
        flag, _ = self._model.setup(self._h, self._q, self._a, self._bu, self._bl)
        if flag < 0:
            raise ValueError(f"daqp setup failed (exit flag {flag}): is H positive definite?")
        self._model.settings = {"iter_limit": settings.max_iter}

    def update(self, *, q=None, lb=None, ub=None, l=None, u=None, a=None, h=None) -> None:
        n = self._n
        bounds = lb is not None or ub is not None or l is not None or u is not None
        if lb is not None:  # (bounds beyond +-1e30 must be passed as +-1e30: not clipped here)
            self._bl[:n] = lb
        if ub is not None:
            self._bu[:n] = ub
        if l is not None:
            self._bl[n:] = l
        if u is not None:
            self._bu[n:] = u
        kw: dict[str, np.ndarray] = {}
        if q is not None:
            kw["f"] = np.asarray(q, float)
        if bounds:
            kw["bupper"], kw["blower"] = self._bu, self._bl
        if a is not None:
            self._a[:] = a
            kw["A"] = self._a
        if h is not None:
            self._h[:] = h
            kw["H"] = self._h
        if not self._warm:
            kw["sense"] = np.zeros(self._bu.size, dtype=np.int32)
        self._model.update(**kw)

    def update_rows(self, q: np.ndarray, a: np.ndarray | None = None) -> None:
        """A new ``q`` (float64, contiguous), the row bounds as ``row_lower``/``row_upper`` hold
        them, and A if given."""
        if a is not None or not self._warm:
            self.update(q=q, l=self.row_lower, u=self.row_upper, a=a)
        else:
            self._model.update(f=q, bupper=self._bu, blower=self._bl)

    def update_q(self, q: np.ndarray) -> None:
        """A new ``q`` alone (float64, contiguous): straight to daqp, the per-solve case."""
        if self._warm:
            self._model.update(f=q)
        else:
            self.update(q=q)

    def solve(self) -> QpSolution:
        x, _fval, flag, info = self._model.solve()  # x: a fresh float64 array
        return QpSolution(x, self._STATUS.get(flag, QpStatus.SOLVER_ERROR), info["iterations"], info["solve_time"])

    def set_iteration_limit(self, max_iter: int) -> None:
        self._model.settings = {"iter_limit": int(max_iter)}

    def cold_start(self) -> None:
        self._model.update(sense=np.zeros(self._bu.size, dtype=np.int32))


class _Osqp:
    """osqp on the same problem: [I; A] with the bounds stacked, plus the constant variable."""

    backend = QpBackend.OSQP

    def __init__(self, h, q, a, lb, ub, l, u, settings: QpSettings, a_pattern) -> None:
        import osqp
        import scipy.sparse as sparse

        self._osqp = osqp
        n, m = h.shape[0], a.shape[0]
        self._n, self._m = n, m
        pattern = np.abs(a) > 0 if a_pattern is None else (np.asarray(a_pattern, bool) | (np.abs(a) > 0))
        rows, cols = np.nonzero(pattern)
        order = np.lexsort((rows, cols))  # CSC order: by column, then row
        self._a_rows, self._a_cols = rows[order], cols[order]
        # Full constraint matrix: identity (bounds) | A | the constant variable's row.
        a_full = sparse.vstack([
            sparse.hstack([sparse.eye(n), sparse.csc_matrix((n, 1))]),
            sparse.hstack([sparse.csc_matrix((a[self._a_rows, self._a_cols], (self._a_rows, self._a_cols)),
                                             shape=(m, n)), sparse.csc_matrix((m, 1))]),
            sparse.hstack([sparse.csc_matrix((1, n)), sparse.eye(1)]),
        ], format="csc")
        a_full.sort_indices()
        # Where each pattern entry of A sits in a_full.data (the row offset n for the bounds).
        pos = {}
        for col in range(n):
            for k in range(a_full.indptr[col], a_full.indptr[col + 1]):
                pos[(int(a_full.indices[k]), col)] = k
        self._a_idx = np.array([pos[(n + r, c)] for r, c in zip(self._a_rows, self._a_cols)], dtype=np.int64)
        self._ax = a_full.data.copy()
        hh = np.triu(np.asarray(h, float))
        hh_pattern = np.triu(np.ones_like(hh, dtype=bool)) & (np.abs(hh) > 0)
        self._h_rows, self._h_cols = np.nonzero(hh_pattern)
        h_order = np.lexsort((self._h_rows, self._h_cols))
        self._h_rows, self._h_cols = self._h_rows[h_order], self._h_cols[h_order]
        p_upper = sparse.csc_matrix((hh[self._h_rows, self._h_cols], (self._h_rows, self._h_cols)),
                                    shape=(n + 1, n + 1))
        self._q = np.r_[q, 0.0]
        self._l = np.r_[lb, l, 1.0]
        self._u = np.r_[ub, u, 1.0]
        self.row_lower, self.row_upper = self._l[n:n + m], self._u[n:n + m]  # views
        kw = {} if settings.check_termination is None else {"check_termination": settings.check_termination}
        self._solver = osqp.OSQP()
        self._solver.setup(p_upper, self._q, a_full, self._l, self._u, verbose=False, eps_abs=settings.eps_abs,
                           eps_rel=settings.eps_rel, max_iter=settings.max_iter,
                           warm_starting=settings.warm_start, polishing=False, **kw)
        st = osqp.SolverStatus
        self._status = {
            st.OSQP_SOLVED: QpStatus.SOLVED, st.OSQP_SOLVED_INACCURATE: QpStatus.SOLVED_INACCURATE,
            st.OSQP_MAX_ITER_REACHED: QpStatus.MAX_ITER_REACHED,
            st.OSQP_TIME_LIMIT_REACHED: QpStatus.TIME_LIMIT_REACHED,
            st.OSQP_PRIMAL_INFEASIBLE: QpStatus.PRIMAL_INFEASIBLE,
            st.OSQP_PRIMAL_INFEASIBLE_INACCURATE: QpStatus.PRIMAL_INFEASIBLE,
            st.OSQP_DUAL_INFEASIBLE: QpStatus.DUAL_INFEASIBLE,
            st.OSQP_DUAL_INFEASIBLE_INACCURATE: QpStatus.DUAL_INFEASIBLE,
        }

    def update(self, *, q=None, lb=None, ub=None, l=None, u=None, a=None, h=None) -> None:
        n, m = self._n, self._m
        kw: dict[str, np.ndarray] = {}
        if q is not None:
            self._q[:n] = q
            kw["q"] = self._q
        if lb is not None or ub is not None or l is not None or u is not None:
            if lb is not None:
                self._l[:n] = lb
            if ub is not None:
                self._u[:n] = ub
            if l is not None:
                self._l[n:n + m] = l
            if u is not None:
                self._u[n:n + m] = u
            kw["l"], kw["u"] = self._l, self._u
        if a is not None:
            self._ax[self._a_idx] = np.asarray(a)[self._a_rows, self._a_cols]
            kw["Ax"] = self._ax
        if h is not None:
            kw["Px"] = np.asarray(h)[self._h_rows, self._h_cols]
        self._solver.update(**kw)

    def update_rows(self, q: np.ndarray, a: np.ndarray | None = None) -> None:
        """A new ``q``, the row bounds as ``row_lower``/``row_upper`` hold them, and A if given."""
        self.update(q=q, l=self.row_lower, u=self.row_upper, a=a)

    def update_q(self, q: np.ndarray) -> None:
        """A new ``q`` alone."""
        self.update(q=q)

    def solve(self) -> QpSolution:
        res = self._solver.solve(raise_error=False)
        status = self._status.get(res.info.status_val, QpStatus.SOLVER_ERROR)
        x = res.x[:self._n] if res.x is not None else np.full(self._n, np.nan)
        return QpSolution(np.array(x, float), status, int(res.info.iter), float(res.info.run_time))

    def set_iteration_limit(self, max_iter: int) -> None:
        self._solver.update_settings(max_iter=int(max_iter))

    def cold_start(self) -> None:
        self._solver.warm_start(x=np.zeros(self._n + 1), y=np.zeros(self._n + self._m + 1))


def make_dense_solver(backend: QpBackend, h: np.ndarray, q: np.ndarray, a: np.ndarray, lb: np.ndarray,
                      ub: np.ndarray, l: np.ndarray, u: np.ndarray, settings: QpSettings = QpSettings(),
                      a_pattern: np.ndarray | None = None) -> DenseQpSolver:
    """Build the QP once. ``h`` (n, n) symmetric positive definite; ``a`` (m, n); the
    entries of ``a_pattern`` (osqp only) may be set nonzero later by ``update(a=...)``."""
    if not isinstance(backend, QpBackend):
        raise ValueError(f"backend must be a QpBackend, got {backend!r}")
    h, a = np.asarray(h, float), np.asarray(a, float)
    n = h.shape[0]
    if h.shape != (n, n) or a.ndim != 2 or a.shape[1] != n:
        raise ValueError(f"QP shapes: H {h.shape}, A {a.shape}")
    if backend is QpBackend.DAQP:
        return _Daqp(h, q, a, lb, ub, l, u, settings)
    return _Osqp(h, q, a, lb, ub, l, u, settings, a_pattern)
