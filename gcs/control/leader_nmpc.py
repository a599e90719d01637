"""The leader's nonlinear MPC: Problem P1 (Section III-A, eq. (9)-(13)), built once, solved every step.

Model: the paper's 12-state Newton-Euler model (1)-(4) with the 4 rotor speeds as inputs,
taken from :func:`vehicles.dynamics.paper_derivative` (never re-typed) and discretised by RK4
over the sample T (docs/paper.md, "Discretisation": the paper's explicit Euler (10) at T = 0.3 s
does not settle; it stays selectable for that comparison only).

Cost (12): sum_{i<N} |y_i - yr_i|_Q^2 + |u_i - u_e|_R^2 + |y_N - yr_N|_P^2 with y = [p, euler],
Q = P = I6, R = 1e-5 I4 (docs/paper.md, item 2), u_e the hover speed. Constraints: rotor speeds in
[omega_min, omega_max] (26), z >= 0 on the predicted positions (X_l of Example One), and
|roll|, |pitch| <= ``tilt_max_rad`` (25 deg, and never beyond the tilt at which the rotors at
their limit still carry the weight): without it a leader 10 m from its reference tilted to
70 deg and dived to the ground, and the linearisation stopped meaning much.

Schemes (:class:`LeaderScheme`):

``RTI_DAQP`` (default)
    Real-time iteration: one Gauss-Newton SQP step per sample about the shifted previous plan.
    The plan is condensed (single shooting, the 4N rotor speeds are the only unknowns); the
    Jacobians, soft rows and merit come from one casadi Function C-generated and compiled
    once, called through its buffer interface; the dense QP (42 variables) goes to daqp, a
    dual active-set solver warm started from the last working set (:mod:`.leader_qp`).
``RTI_OSQP``
    The same QP by osqp (ADMM, in-place updates). Kept for comparison: its iterations do not
    converge on the ill-conditioned QPs of a leader far from its reference or turning its yaw
    (Hessian condition ~1e5), which is what used to end in HOVER fallbacks.
``SQP_DAQP`` / ``SQP_OSQP``
    The same Gauss-Newton step iterated to convergence (|du| < ``sqp_tol_rad_s``) or ``max_iter``.
``IPOPT`` / ``FATROP``
    Multiple-shooting NLP through casadi ``nlpsol``, solved to optimality (reference solutions).

Heights and tilts are soft in the Gauss-Newton schemes (an exact penalty on a slack per
kind: equal to the hard constraint whenever that is feasible, but a linearised or mismatched
prediction, e.g. the plant's ground contact that the model lacks, never turns into an
infeasible QP and a fallback). The NLP schemes keep them hard, as the paper writes z >= 0.

Warm starts: the first solve has no plan to shift and iterates to convergence from hover
(``prepare`` does it before a run, so that no solve inside the run starts cold). When the
state has jumped away from the plan (the plant's ground contact levels and stops the
vehicle, which the model does not know) the shifted plan can be worse than hovering; hover
is then the guess of the same single warm step (``LeaderMpcResult.reseeded``).

A failed solve never passes silently: the result carries the status and the named fallback
(the previous plan shifted by one sample, or hover when there is none left).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from gcs.control import leader_backends as _backends
from gcs.control.casadi_model import NU, NX, NY, Discretisation
from gcs.control.convergence import CONVERGED_BELOW_M
from gcs.control.convergence import time_to_converge as time_to_track  # the one definition
from gcs.control.leader_config import Fallback, LeaderMpcConfig, LeaderMpcStatus, LeaderScheme
from vehicles.params import QuadParams
from vehicles.timebase import DT_S

__all__ = ["LeaderScheme", "LeaderMpcStatus", "Fallback", "LeaderMpcConfig", "LeaderMpcResult",
           "LeaderMpc", "Discretisation", "available_schemes", "ClosedLoopRun", "run_closed_loop",
           "benchmark_schemes", "time_to_track"]

_log = logging.getLogger(__name__)



def available_schemes() -> tuple[LeaderScheme, ...]:
    """The schemes the installed casadi can run (FATROP needs casadi's fatrop plugin)."""
    return tuple(s for s in LeaderScheme if s is not LeaderScheme.FATROP or _backends.has_fatrop())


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
    qp_iterations: int = 0  # QP solver iterations summed (Gauss-Newton schemes)
    cold: bool = False  # no previous plan: iterated to convergence from hover
    reseeded: bool = False  # the shifted plan was worse than hovering: one warm step from hover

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
        self._backend: _backends.GaussNewton | _backends.NlpsolBackend
        if config.scheme.gauss_newton:
            self._backend = _backends.GaussNewton(self._model, config, self.u_e_rad_s, self._lo, self._hi)
        else:
            self._backend = _backends.NlpsolBackend(self._model, config, self.u_e_rad_s, self._lo,
                                                    self._hi, config.scheme.value)
        self._hover_plan = np.full((config.horizon, NU), self.u_e_rad_s)
        self.reset()

    @property
    def tilt_max_rad(self) -> float:
        """P1's limit on the predicted |roll| and |pitch|: the configured one, or less if the
        rotors at their limit could not carry the weight at that tilt."""
        return self._model.tilt_max_rad

    @property
    def compiled(self) -> bool:
        """Whether the model functions run as compiled C (else the casadi VM)."""
        return self._model.compiled

    def reset(self) -> None:
        """Forget the previous plan: the next solve starts cold, from hover."""
        self._prev_plan: np.ndarray | None = None
        self._failures = 0
        self._hold = False

    def prepare(self, x0: np.ndarray, y_ref: np.ndarray) -> LeaderMpcResult:
        """Warm up before a run: solve the first sample's P1 cold (to convergence, from hover)
        and keep its plan, unshifted, as the next solve's guess. The run's first ``solve`` at
        that sample is then an ordinary warm step, and no solve inside the run starts cold."""
        self.reset()
        res = self.solve(x0, y_ref)
        self._hold = res.fallback is None
        return res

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
        cold, reseeded = self._prev_plan is None, False
        if cold:
            guess = self._hover_plan.copy()
        elif self._hold and self._prev_plan is not None:
            guess = self._prev_plan.copy()  # prepare()d at this very sample: nothing to shift
        else:
            guess = self._shifted()
        hold, self._hold = self._hold, False
        if isinstance(self._backend, _backends.GaussNewton):
            # The backend replaces a shifted plan worse than hovering by hover (still one warm
            # RTI step: iterating to convergence inside the run would stall the loop).
            out = self._backend.solve(x0, y_ref, guess, cold, None if cold or hold else self._hover_plan)
            reseeded = out.reseeded
        else:
            if not cold and not hold and (self._model.merit(x0, y_ref, guess)[0] > self.config.reinit_ratio
                                          * self._model.merit(x0, y_ref, self._hover_plan)[0] + _backends.RESEED_FLOOR):
                guess, reseeded = self._hover_plan.copy(), True
            out = self._backend.solve(x0, y_ref, guess, cold)
        ok = out.status in (LeaderMpcStatus.SOLVED, LeaderMpcStatus.NOT_CONVERGED)
        if ok and out.plan_u is not None and np.all(np.isfinite(out.plan_u)):
            plan_u, fallback = np.minimum(np.maximum(out.plan_u, self._lo), self._hi), None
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
        if fallback is None and out.plan_x is not None and out.cost is not None:
            plan_x, cost = out.plan_x, out.cost  # the backend's prediction of exactly this plan
        else:
            plan_x, cost = self._model.rollout(x0, plan_u, y_ref)
        return LeaderMpcResult(plan_u[0].copy(), plan_u, plan_x, status, fallback, out.iterations,
                               out.solver_time_s, cost, out.qp_iterations, cold, reseeded)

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
    # (K,) thread CPU time of each solve (with a cpu_timer; else empty)
    solve_cpu_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cold: int = 0  # solves inside the run that started cold (iterated to convergence)
    reseeded: int = 0  # solves whose guess was hover, the shifted plan being worse
    prepare_s: float = 0.0  # wall time of the warm-up (LeaderMpc.prepare) before the run

    @property
    def time_to_track_s(self) -> float | None:
        """First time after which the error stays below 0.1 m to the end (docs/metrics.md)."""
        return time_to_track(self.t_s, self.error_m, CONVERGED_BELOW_M)

    def solve_ms(self) -> dict[str, float]:
        ms = 1e3 * self.solve_s
        if ms.size == 0:
            return {}
        return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}


def run_closed_loop(mpc: LeaderMpc, reference, x0: np.ndarray, duration_s: float, *,
                    plant_dt_s: float = DT_S, timer=None, cpu_timer=None) -> ClosedLoopRun:
    """Fly the leader: warm up (``prepare``), then solve P1 each sample, hold u for T on a
    paper-model ``Plant`` at 1/plant_dt_s.

    ``reference`` needs ``stacked(t0_s, sample_s, horizon) -> (N+1, 6)`` and ``sample(t_s).p_enu_m`` (see
    :mod:`gcs.control.references`); ``timer`` (e.g. ``time.perf_counter``) times each solve,
    ``cpu_timer`` (e.g. ``time.thread_time``) too: what it costs whatever else the machine runs.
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
    t, err, us, its, walls, cpus = [], [], [], [], [], []
    z_min, fallbacks, cold, reseeded = float(x0[2]), 0, 0, 0
    t0 = timer() if timer else 0.0
    mpc.prepare(plant.x, reference.stacked(0.0, cfg.sample_s, cfg.horizon))
    prepare_s = timer() - t0 if timer else 0.0
    for k in range(k_max):
        y_ref = reference.stacked(k * cfg.sample_s, cfg.sample_s, cfg.horizon)
        c0 = cpu_timer() if cpu_timer else 0.0
        t0 = timer() if timer else 0.0
        res = mpc.solve(plant.x, y_ref)
        if timer:
            walls.append(timer() - t0)
        if cpu_timer:
            cpus.append(cpu_timer() - c0)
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
        cold += res.cold
        reseeded += res.reseeded
    return ClosedLoopRun(cfg.scheme, np.array(t), np.array(err), np.array(us).reshape(-1, NU), z_min,
                         np.array(its), fallbacks, np.array(walls), np.array(cpus), cold, reseeded, prepare_s)


def benchmark_schemes(params: QuadParams, timer, reference, x0: np.ndarray, *,
                      duration_s: float = 30.0, schemes: tuple[LeaderScheme, ...] | None = None,
                      base: LeaderMpcConfig = LeaderMpcConfig(), cpu_timer=None) -> dict[LeaderScheme, ClosedLoopRun]:
    """One closed-loop run per scheme (default: every available one), each solve timed by ``timer``.

    For ``mavswarm bench``: ``benchmark_schemes(PAPER_QUAD, time.perf_counter, LineReference(),
    x0)`` and read ``run.solve_ms()``, ``run.iterations``, ``run.fallbacks``,
    ``run.error_m[-1]`` and ``run.time_to_track_s``. Construction (and compiling) is not timed.
    """
    from dataclasses import replace

    out = {}
    for scheme in schemes or available_schemes():
        mpc = LeaderMpc(params, replace(base, scheme=scheme))
        out[scheme] = run_closed_loop(mpc, reference, x0, duration_s, timer=timer, cpu_timer=cpu_timer)
    return out
