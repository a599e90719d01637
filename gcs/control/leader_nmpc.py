"""The leader's nonlinear MPC: Problem P1 (Section III-A, eq. (9)-(13)), built once, solved every step.

Model: the paper's 12-state Newton-Euler model (1)-(4) with the 4 rotor speeds as inputs,
taken from :func:`vehicles.dynamics.paper_derivative` (never re-typed) and discretised by RK4
over the sample T (ERRATA, "Discretisation": the paper's explicit Euler (10) at T = 0.3 s
does not settle; it stays selectable for that comparison only).

Cost (12): sum_{i<N} |y_i - yr_i|_Q^2 + |u_i - u_e|_R^2 + |y_N - yr_N|_P^2 with y = [p, euler],
Q = P = I6, R = 1e-5 I4 (ERRATA item 2), u_e the hover speed. Constraints: rotor speeds in
[omega_min, omega_max] (26) and z >= 0 on the predicted positions (X_l of Example One).

Schemes (:class:`LeaderScheme`):

``RTI_OSQP`` (default, the fastest reliable one)
    Real-time iteration: one Gauss-Newton SQP step per sample about the shifted previous plan.
    The plan is condensed (single shooting, the 4N rotor speeds are the only unknowns); the
    residual Jacobians come from a casadi Function C-generated and compiled once, called
    through its buffer interface; the QP is solved by osqp directly with in-place updates.
``SQP_OSQP``
    The same Gauss-Newton step iterated to convergence (|du| < ``sqp_tol_rad_s``) or ``max_iter``.
``IPOPT`` / ``FATROP``
    Multiple-shooting NLP through casadi ``nlpsol``, solved to optimality (reference solutions).

The height constraint is soft in the osqp schemes (an exact L1 penalty on a slack: equal to the
hard constraint whenever that is feasible, but a linearised or mismatched prediction, e.g. the
plant's ground contact that the model lacks, never turns into an infeasible QP and a fallback).
The NLP schemes keep it hard, as the paper writes it.

A failed solve never passes silently: the result carries the status and the named fallback
(the previous plan shifted by one sample, or hover when there is none left).
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from gcs.control import leader_backends as _backends
from gcs.control.casadi_model import NU, NX, NY, Discretisation
from vehicles.params import QuadParams

__all__ = ["LeaderScheme", "LeaderMpcStatus", "Fallback", "LeaderMpcConfig", "LeaderMpcResult",
           "LeaderMpc", "Discretisation", "available_schemes", "ClosedLoopRun", "run_closed_loop",
           "benchmark_schemes", "time_to_track"]

_log = logging.getLogger(__name__)


class LeaderScheme(enum.Enum):
    """How P1 is solved each sample (see the module docstring)."""

    RTI_OSQP = "rti-osqp"  # one Gauss-Newton QP per sample (osqp), compiled Jacobians
    SQP_OSQP = "sqp-osqp"  # Gauss-Newton SQP to convergence (osqp)
    IPOPT = "ipopt"  # casadi nlpsol ipopt, multiple shooting
    FATROP = "fatrop"  # casadi nlpsol fatrop, multiple shooting, structure detected


class LeaderMpcStatus(enum.Enum):
    SOLVED = "solved"  # converged (SQP, NLP) or the RTI step's QP solved
    NOT_CONVERGED = "not-converged"  # SQP stopped at max_iter; every QP solved, iterate used
    FAILED = "failed"  # the solver gave up or returned garbage: a fallback was applied
    INFEASIBLE = "infeasible"  # the solver proved the problem infeasible: a fallback was applied


class Fallback(enum.Enum):
    SHIFTED_PLAN = "shifted-plan"  # the previous plan shifted by one sample (last input repeated)
    HOVER = "hover"  # u_e on all rotors (no previous plan, or it ran out)


def available_schemes() -> tuple[LeaderScheme, ...]:
    """The schemes the installed casadi can run (FATROP needs casadi's fatrop plugin)."""
    return tuple(s for s in LeaderScheme if s is not LeaderScheme.FATROP or _backends.has_fatrop())


def _diag(n: int, v: float) -> tuple[float, ...]:
    return (v,) * n


@dataclass(frozen=True)
class LeaderMpcConfig:
    """Settings of P1. Defaults are Example One of the paper (with the errata)."""

    sample_s: float = 0.3  # T
    horizon: int = 10  # N
    scheme: LeaderScheme = LeaderScheme.RTI_OSQP
    discretisation: Discretisation = Discretisation.RK4
    rk4_substeps: int = 1  # integration steps per sample (RK4 or Euler)
    q_diag: tuple[float, ...] = field(default_factory=lambda: _diag(NY, 1.0))  # Q_l on [p, euler]
    p_diag: tuple[float, ...] = field(default_factory=lambda: _diag(NY, 1.0))  # P_l (terminal)
    r_diag: tuple[float, ...] = field(default_factory=lambda: _diag(NU, 1e-5))  # R_l on u - u_e
    z_min_m: float = 0.0  # X_l: predicted height >= z_min_m
    z_slack_l1: float = 1e3  # osqp schemes: exact L1 penalty per metre below z_min_m
    z_slack_l2: float = 1e2  # ... plus a small quadratic term (keeps the QP strictly convex)
    step_reg: float = 1e-4  # Levenberg-Marquardt damping on the Gauss-Newton step, per (rad/s)^2
    line_search_steps: int = 8  # osqp schemes: step halvings on the merit (0: always full steps)
    reinit_ratio: float = 2.0  # restart cold when the shifted plan's merit exceeds this x hover's
    max_iter: int = 100  # SQP / NLP iterations (RTI does one, except when cold); 0 forces a failure (tests)
    sqp_tol_rad_s: float = 1e-2  # SQP_OSQP stops when max |du| falls below this
    qp_eps: float = 1e-4  # osqp eps_abs = eps_rel
    qp_max_iter: int = 4000  # osqp iterations per QP
    nlp_tol: float = 1e-6  # ipopt / fatrop tolerance
    compile_c: bool = True  # C-generate + compile the osqp schemes' functions (falls back to the VM)
    cache_dir: str | None = None  # where compiled functions are kept (default: a per-user temp dir)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sample_s) and self.sample_s > 0.0):
            raise ValueError(f"LeaderMpcConfig.sample_s must be > 0, got {self.sample_s}")
        for name in ("horizon", "rk4_substeps", "qp_max_iter"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"LeaderMpcConfig.{name} must be an int >= 1, got {v!r}")
        if not isinstance(self.max_iter, int) or self.max_iter < 0:
            raise ValueError(f"LeaderMpcConfig.max_iter must be an int >= 0, got {self.max_iter!r}")
        if not isinstance(self.scheme, LeaderScheme):
            raise ValueError(f"LeaderMpcConfig.scheme must be a LeaderScheme, got {self.scheme!r}")
        if not isinstance(self.discretisation, Discretisation):
            raise ValueError(f"LeaderMpcConfig.discretisation must be a Discretisation, got {self.discretisation!r}")
        for name, n, strict in (("q_diag", NY, False), ("p_diag", NY, False), ("r_diag", NU, True)):
            v = getattr(self, name)
            if len(v) != n or not all(math.isfinite(a) and (a > 0.0 if strict else a >= 0.0) for a in v):
                raise ValueError(f"LeaderMpcConfig.{name} must be {n} finite weights "
                                 f"{'> 0' if strict else '>= 0'}, got {v!r}")
            object.__setattr__(self, name, tuple(float(a) for a in v))
        if not isinstance(self.line_search_steps, int) or self.line_search_steps < 0:
            raise ValueError(f"LeaderMpcConfig.line_search_steps must be an int >= 0, got {self.line_search_steps!r}")
        if not (math.isfinite(self.step_reg) and self.step_reg >= 0.0):
            raise ValueError(f"LeaderMpcConfig.step_reg must be >= 0, got {self.step_reg}")
        for name in ("reinit_ratio", "z_slack_l1", "z_slack_l2", "sqp_tol_rad_s", "qp_eps", "nlp_tol"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"LeaderMpcConfig.{name} must be > 0, got {v}")
        if not math.isfinite(self.z_min_m):
            raise ValueError(f"LeaderMpcConfig.z_min_m must be finite, got {self.z_min_m}")


@dataclass(frozen=True)
class LeaderMpcResult:
    """One solve of P1. ``u_rad_s`` is what to apply now (eq. (13)), always within the rotor limits."""

    u_rad_s: np.ndarray  # (4,) first input of the plan
    plan_u: np.ndarray  # (N, 4) rotor speeds over the horizon
    plan_x: np.ndarray  # (N+1, 12) the model's prediction of plan_u from x0
    status: LeaderMpcStatus
    fallback: Fallback | None  # set exactly when the solve failed
    iterations: int  # SQP / NLP iterations (RTI: 1)
    solver_time_s: float  # as reported by the solver (osqp run_time summed; nlpsol t_wall_total)
    cost: float  # cost (12) of plan_u, evaluated on the nonlinear prediction
    qp_iterations: int = 0  # osqp ADMM iterations summed (osqp schemes)

    def __post_init__(self) -> None:
        for name in ("u_rad_s", "plan_u", "plan_x"):
            getattr(self, name).setflags(write=False)


class LeaderMpc:
    """Problem P1 for one leader: build once in the constructor, then ``solve`` every sample."""

    def __init__(self, params: QuadParams, config: LeaderMpcConfig = LeaderMpcConfig()) -> None:
        if not isinstance(params, QuadParams):
            raise ValueError(f"LeaderMpc needs QuadParams, got {type(params).__name__}")
        if not isinstance(config, LeaderMpcConfig):
            raise ValueError(f"LeaderMpc needs a LeaderMpcConfig, got {type(config).__name__}")
        if config.scheme not in available_schemes():
            raise ValueError(f"scheme {config.scheme.name} is not available in this casadi build")
        self.params = params
        self.config = config
        self.u_e_rad_s = params.hover_omega_rad_s
        self._lo, self._hi = params.omega_min_rad_s, params.omega_max_rad_s
        self._model = _backends.LeaderModel(params, config)
        if config.scheme in (LeaderScheme.RTI_OSQP, LeaderScheme.SQP_OSQP):
            self._backend = _backends.GaussNewtonOsqp(self._model, config, self.u_e_rad_s,
                                                      self._lo, self._hi)
        else:
            self._backend = _backends.NlpsolBackend(self._model, config, self.u_e_rad_s, self._lo,
                                                    self._hi, config.scheme.value)
        self._hover_plan = np.full((config.horizon, NU), self.u_e_rad_s)
        self.reset()

    @property
    def compiled(self) -> bool:
        """Whether the model functions run as compiled C (else the casadi VM)."""
        return self._model.compiled

    def reset(self) -> None:
        """Forget the previous plan: the next solve starts cold, from hover."""
        self._prev_plan: np.ndarray | None = None
        self._failures = 0

    def predict(self, x0: np.ndarray, plan_u: np.ndarray) -> np.ndarray:
        """The prediction model's (N+1, 12) trajectory for ``plan_u`` (N, 4) from ``x0``."""
        x0 = self._check(x0, (NX,), "x0")
        plan_u = self._check(plan_u, (self.config.horizon, NU), "plan_u")
        return self._model.rollout(x0, plan_u, np.zeros((self.config.horizon + 1, NY)))[0]

    def cost_gradient(self, x0: np.ndarray, y_ref: np.ndarray, plan_u: np.ndarray) -> tuple[float, np.ndarray]:
        """Cost (12) of ``plan_u`` and its gradient in the plan (N, 4): for checks and tests."""
        x0 = self._check(x0, (NX,), "x0")
        y_ref = self._check(y_ref, (self.config.horizon + 1, NY), "y_ref")
        plan_u = self._check(plan_u, (self.config.horizon, NU), "plan_u")
        return self._model.cost_gradient(x0, y_ref, plan_u)

    def solve(self, x0: np.ndarray, y_ref: np.ndarray) -> LeaderMpcResult:
        """Solve P1 from state ``x0`` (12,) for the reference ``y_ref`` (N+1, 6) = [p, euler] at k..k+N."""
        x0 = self._check(x0, (NX,), "x0")
        y_ref = self._check(y_ref, (self.config.horizon + 1, NY), "y_ref")
        cold = self._prev_plan is None
        guess = self._hover_plan.copy() if cold else self._shifted()
        if not cold and (self._model.merit(x0, y_ref, guess)
                         > self.config.reinit_ratio * self._model.merit(x0, y_ref, self._hover_plan)):
            # The state jumped away from the plan (e.g. the plant's ground contact stopped the
            # vehicle): the shifted plan is worse than hovering, so start again from hover.
            cold, guess = True, self._hover_plan.copy()
        out = self._backend.solve(x0, y_ref, guess, cold)
        ok = out.status in (LeaderMpcStatus.SOLVED, LeaderMpcStatus.NOT_CONVERGED)
        if ok and out.plan_u is not None and np.all(np.isfinite(out.plan_u)):
            plan_u, fallback = np.clip(out.plan_u, self._lo, self._hi), None
            self._prev_plan, self._failures = plan_u, 0
            status = out.status
        else:
            status = out.status if not ok else LeaderMpcStatus.FAILED
            self._failures += 1
            if self._prev_plan is not None and self._failures < self.config.horizon:
                plan_u, fallback = guess, Fallback.SHIFTED_PLAN
                self._prev_plan = plan_u
            else:
                plan_u, fallback = self._hover_plan.copy(), Fallback.HOVER
                self._prev_plan = None
            _log.warning("leader P1 %s (%s): applying fallback %s", status.value,
                         self.config.scheme.name, fallback.name)
        plan_x, cost = self._model.rollout(x0, plan_u, y_ref)
        return LeaderMpcResult(plan_u[0].copy(), plan_u, plan_x, status, fallback, out.iterations,
                               out.solver_time_s, cost, out.qp_iterations)

    def _shifted(self) -> np.ndarray:
        assert self._prev_plan is not None
        return np.vstack([self._prev_plan[1:], self._prev_plan[-1:]])

    @staticmethod
    def _check(a, shape: tuple[int, ...], name: str) -> np.ndarray:
        arr = np.asarray(a, dtype=float)
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite, got {arr}")
        return arr.copy()


# --- closed-loop runs and the scheme benchmark (pure: the caller injects the clock) ---------


@dataclass(frozen=True)
class ClosedLoopRun:
    """A leader flown by P1 on the paper-model plant; arrays are per control sample k = 1..K."""

    scheme: LeaderScheme
    t_s: np.ndarray  # (K,) time at the end of each sample
    error_m: np.ndarray  # (K,) |p - p_r| at t_s
    u_rad_s: np.ndarray  # (K, 4) applied rotor speeds
    z_min_m: float  # lowest height over all physics steps
    iterations: np.ndarray  # (K,)
    fallbacks: int  # solves that needed a fallback
    solve_s: np.ndarray  # (K,) wall time of each solve (empty without a timer)

    @property
    def time_to_track_s(self) -> float | None:
        """First time after which the error stays below 0.1 m to the end (DESIGN.md section 7)."""
        return time_to_track(self.t_s, self.error_m, 0.1)

    def solve_ms(self) -> dict[str, float]:
        ms = 1e3 * self.solve_s
        if ms.size == 0:
            return {}
        return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}


def time_to_track(t_s: np.ndarray, error_m: np.ndarray, threshold_m: float) -> float | None:
    """First time after which ``error_m`` stays below ``threshold_m`` (None if it never does)."""
    above = np.nonzero(np.asarray(error_m) >= threshold_m)[0]
    if above.size == 0:
        return 0.0
    if above[-1] + 1 >= len(t_s):
        return None
    return float(t_s[above[-1] + 1])


def run_closed_loop(mpc: LeaderMpc, reference, x0: np.ndarray, duration_s: float, *,
                    plant_dt_s: float = 0.004, timer=None) -> ClosedLoopRun:
    """Fly the leader: solve P1 each sample, hold u for T on a paper-model ``Plant`` at 1/plant_dt_s.

    ``reference`` needs ``stacked(t0_s, sample_s, horizon) -> (N+1, 6)`` and ``sample(t_s).p_enu_m`` (see
    :mod:`gcs.control.references`); ``timer`` (e.g. ``time.perf_counter``) times each solve.
    """
    from vehicles.dynamics import DynamicsModel
    from vehicles.plant import Plant

    cfg = mpc.config
    substeps = int(round(cfg.sample_s / plant_dt_s))
    if substeps < 1 or abs(substeps * plant_dt_s - cfg.sample_s) > 1e-9:
        raise ValueError(f"plant_dt_s {plant_dt_s} must divide the sample {cfg.sample_s}")
    x0 = LeaderMpc._check(x0, (NX,), "x0")
    plant = Plant(mpc.params, DynamicsModel.PAPER, x0.copy(), on_ground=x0[2] <= 0.0)
    k_max = int(round(duration_s / cfg.sample_s))
    t, err, us, its, walls = [], [], [], [], []
    z_min, fallbacks = float(x0[2]), 0
    for k in range(k_max):
        y_ref = reference.stacked(k * cfg.sample_s, cfg.sample_s, cfg.horizon)
        t0 = timer() if timer else 0.0
        res = mpc.solve(plant.x, y_ref)
        if timer:
            walls.append(timer() - t0)
        for _ in range(substeps):
            plant.step(res.u_rad_s, plant_dt_s)
            z_min = min(z_min, float(plant.x[2]))
        t_end = (k + 1) * cfg.sample_s
        p_ref = np.asarray(reference.sample(t_end).p_enu_m, dtype=float)
        t.append(t_end)
        err.append(float(np.linalg.norm(plant.x[:3] - p_ref)))
        us.append(res.u_rad_s)
        its.append(res.iterations)
        fallbacks += res.fallback is not None
    return ClosedLoopRun(cfg.scheme, np.array(t), np.array(err), np.array(us).reshape(-1, NU), z_min,
                         np.array(its), fallbacks, np.array(walls))


def benchmark_schemes(params: QuadParams, timer, reference, x0: np.ndarray, *,
                      duration_s: float = 30.0, schemes: tuple[LeaderScheme, ...] | None = None,
                      base: LeaderMpcConfig = LeaderMpcConfig()) -> dict[LeaderScheme, ClosedLoopRun]:
    """One closed-loop run per scheme (default: every available one), each solve timed by ``timer``.

    For ``mavswarm bench``: ``benchmark_schemes(PAPER_QUAD, time.perf_counter, LineReference(),
    x0)`` and read ``run.solve_ms()``, ``run.iterations``, ``run.fallbacks``,
    ``run.error_m[-1]`` and ``run.time_to_track_s``. Construction (and compiling) is not timed.
    """
    from dataclasses import replace

    out = {}
    for scheme in schemes or available_schemes():
        mpc = LeaderMpc(params, replace(base, scheme=scheme))
        out[scheme] = run_closed_loop(mpc, reference, x0, duration_s, timer=timer)
    return out
