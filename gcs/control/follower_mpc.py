"""The followers' upper layer: distributed MPC on the translational double integrator (P2 / P3).

Follower i predicts its position over N samples of T with the double integrator (6) and
minimises the paper's cost (15) with the ERRATA sign,

    sum_j sum_{h=1..N-1} ||y_i(h) - y_j^(h) - d_ij||^2_Q + ||y_i(N) - y_j^(N) - d_ij||^2_P
        + sum_{h=0..N-1} ||u_i(h)||^2_R,

(the h = 0 term is fixed by the measured state and dropped), subject to u_i in U_tr =
``feasible_accel_box(params)``, z >= z_min on the predicted positions and the state set X_tr
(a per-axis box on the predicted velocities, below). ``d_ij`` is
follower i's offset from neighbour j: the target is ``p_i = p_j + d_ij`` (see
``gcs/control/formation.py`` for the sign convention). y_j^ is neighbour j's *assumed*
trajectory, built from what j published one sample ago (eq. (16)-(17) with ERRATA item 4):

* FULL (P2): x_j(k-1) and its whole plan U_j*(k-1); start g(x_j(k-1), u_j*(k-1)), then the
  shifted plan, the last stage repeated.
* LIMITED (P3): x_j(k-1) and u_j*(k-1) only; after the first step either zero input (the
  paper's equation) or that input held (the paper's text): :class:`NeighbourPrediction`.

Design choices (where the paper is open):

* Discretisation: the default is the exact zero-order hold, ``p+ = p + T v + T^2/2 u``,
  ``v+ = v + T u``: the vehicle holds each u_tr for a whole sample, so this is what it does.
  Eq. (14) (explicit Euler, ``p+ = p + T v``) is selectable; under it u(k) moves no position
  until k+2, which wastes a sample of the horizon and mispredicts every position by T^2/2 u.
* Condensed QP: the decision is U = [u_0..u_{N-1}] (3N). Everything is linear in the follower's
  state and in the neighbours' assumed start states and inputs, so the Hessian and the
  constraint matrix are constant; each step is a few matvecs + ``update(q, l, u)`` + ``solve()``.
  One extra variable s, fixed to 1 by its own row and absent from the cost, keeps osqp's adaptive
  rho from stalling when the optimum is U = 0 (see the constructor).
* z >= z_min is a HARD constraint on the predicted positions, relaxed to what is reachable:
  ``z(h) >= min(z_min, zmax(h) - 1 cm)``, where zmax(h) is the height reached with full
  upward thrust at every step (z is monotone in every u_z, so that plan attains every
  zmax(h) at once). The QP is therefore always feasible (on the ground, falling, or below
  ground) and the bound is exact whenever it can be met; no slack variables, no penalty tuning.
* X_tr (ERRATA: chosen with U_tr from the vehicle's limits) is a box on the predicted
  velocities, |v_x|, |v_y| <= v_xy_max and |v_z| <= v_z_max, for h = 1..N: a polytope, so it
  stays linear in U (v_h = v_0 + T sum_{m<h} u_m). Why it is needed: the cost only looks 3 s
  ahead, and stopping from v at the box's 2.14 m/s^2 takes v / 2.14 s. Without X_tr a follower
  far from its target (a long chain of a 10-follower V) speeds up to ~18 m/s, cannot see within
  the horizon that it must brake (~8 s), overshoots by tens of metres, saturates the other way
  and stays in a +-80 m limit cycle. The defaults keep the stop inside about half the horizon:
  horizontally 3 m/s stops at 2.14 m/s^2 in 1.4 s over 2.1 m (6.4 m/s would need the whole
  3 s); vertically the weak direction is braking a descent with u_z <= 0.8 m/s^2, and 1.5 m/s
  stops in 1.9 s (a climb brakes at 4 m/s^2). Both sit well above the references' speeds
  (0.35 m/s line, 0.63 m/s spiral and figure eight), so a follower can still catch up.
  Measured with ``mavswarm simulate`` (line/spiral x full/limited and the 10-follower V):
  2.5-5 m/s all remove the limit cycle; with fewer overshoots no Example One/Two follower
  forms later and most form earlier (2.5-3 m/s the most); v_z in 1.0..inf changes little.
  Set ``math.inf`` to drop a bound. Like z, the bound is relaxed to what is reachable: if the
  measured speed already exceeds it, v_h's bound is widened to the velocity reached by braking
  with the full box from v_0 (plus 1 mm/s), so the QP never becomes infeasible and the plan
  brakes; the z reachability above is computed with the capped upward speed, so both hold.
* P3's default prediction is ZERO_INPUT (the paper's equation). On Example One the two
  variants are within a sample or two of each other, but on a graph with mutual
  follower-follower edges (``v_formation`` with cross links) CONSTANT_INPUT makes the pairs
  chase each other's held accelerations and the far ranks oscillate without settling, while
  ZERO_INPUT converges. CONSTANT_INPUT stays selectable.
* Fallback on a failed solve: the previous good plan shifted by one sample per failure
  (SHIFTED_PLAN), and after N failures u_tr = 0 (HOVER: hover thrust, level attitude).
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import osqp
import scipy.sparse as sparse

from vehicles.dynamics import wrench_from_rotor_speeds
from vehicles.frames import euler_to_quat
from vehicles.params import QuadParams
from vehicles.translational import AccelBox, accel_from_attitude_thrust, attitude_thrust_from_accel, feasible_accel_box

__all__ = [
    "InfoPattern", "NeighbourPrediction", "Discretisation", "FollowerMpcStatus", "FollowerFallback",
    "NeighbourData", "FollowerMpcConfig", "FollowerMpcResult", "FollowerMpc",
    "transition_matrices", "assumed_inputs", "assumed_trajectory", "leader_translational_plan",
    "attitude_setpoint_from_u_tr",
]

log = logging.getLogger(__name__)

_Z_MARGIN_M = 0.01  # how far below the reachable height the relaxed z bound sits
_V_MARGIN_M_S = 1e-3  # how far outside the full-brake velocity a relaxed speed bound sits


class InfoPattern(enum.Enum):
    FULL = "full"  # P2: neighbours share their whole plan
    LIMITED = "limited"  # P3: neighbours share their first input only


class NeighbourPrediction(enum.Enum):
    """P3: what a neighbour is assumed to do after the one input it published."""

    ZERO_INPUT = "zero-input"  # the paper's equation: g(x, 0)
    CONSTANT_INPUT = "constant-input"  # the paper's text: the input is held


class Discretisation(enum.Enum):
    ZERO_ORDER_HOLD = "zoh"  # exact for u held over T (default)
    EULER = "euler"  # eq. (14)


class FollowerMpcStatus(enum.Enum):
    SOLVED = "solved"
    SOLVED_INACCURATE = "solved-inaccurate"
    MAX_ITER_REACHED = "max-iter-reached"
    TIME_LIMIT_REACHED = "time-limit-reached"
    PRIMAL_INFEASIBLE = "primal-infeasible"
    DUAL_INFEASIBLE = "dual-infeasible"
    SOLVER_ERROR = "solver-error"

    @property
    def usable(self) -> bool:
        return self in (FollowerMpcStatus.SOLVED, FollowerMpcStatus.SOLVED_INACCURATE)


class FollowerFallback(enum.Enum):
    NONE = "none"
    SHIFTED_PLAN = "shifted-plan"
    HOVER = "hover"  # u_tr = 0


_OSQP_STATUS = {
    osqp.SolverStatus.OSQP_SOLVED: FollowerMpcStatus.SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE: FollowerMpcStatus.SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED: FollowerMpcStatus.MAX_ITER_REACHED,
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED: FollowerMpcStatus.TIME_LIMIT_REACHED,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE: FollowerMpcStatus.PRIMAL_INFEASIBLE,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE: FollowerMpcStatus.PRIMAL_INFEASIBLE,
    osqp.SolverStatus.OSQP_DUAL_INFEASIBLE: FollowerMpcStatus.DUAL_INFEASIBLE,
    osqp.SolverStatus.OSQP_DUAL_INFEASIBLE_INACCURATE: FollowerMpcStatus.DUAL_INFEASIBLE,
}


def _array(value: object, shape: tuple[int, ...], what: str) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite")
    arr.flags.writeable = False
    return arr


def _sysid(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= int(value) <= 255:
        raise ValueError(f"{what} must be a MAVLink sysid in 1..255, got {value!r}")
    return int(value)


@dataclass(frozen=True, slots=True)
class NeighbourData:
    """What neighbour ``sysid`` published at its sample ``t_s``: x_tr = [p_enu_m, v_enu_m_s] and
    its plan of translational accelerations (m/s^2, ENU): (N_j, 3) for P2, (1, 3) or (3,) for P3.

    A P2 plan of any length >= 1 is accepted (stages past its end repeat its last stage).
    """

    sysid: int
    x_tr: np.ndarray
    u_plan: np.ndarray
    t_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "sysid", _sysid(self.sysid, "NeighbourData.sysid"))
        object.__setattr__(self, "x_tr", _array(self.x_tr, (6,), f"NeighbourData({self.sysid}).x_tr"))
        plan = np.array(self.u_plan, dtype=float)
        plan = plan.reshape(1, 3) if plan.shape == (3,) else plan
        if plan.ndim != 2 or plan.shape[1] != 3 or plan.shape[0] < 1:
            raise ValueError(f"NeighbourData({self.sysid}).u_plan must be (N, 3) or (3,), got {plan.shape}")
        object.__setattr__(self, "u_plan", _array(plan, plan.shape, f"NeighbourData({self.sysid}).u_plan"))
        if isinstance(self.t_s, bool) or not isinstance(self.t_s, (int, float)) or not math.isfinite(self.t_s):
            raise ValueError(f"NeighbourData({self.sysid}).t_s must be a finite time, got {self.t_s!r}")

    @classmethod
    def publish(cls, sysid: int, x_tr: np.ndarray, plan: np.ndarray, t_s: float,
                info: InfoPattern) -> "NeighbourData":
        """What an agent sends its dependants: the whole plan for FULL, its first row for LIMITED."""
        plan = np.asarray(plan, dtype=float)
        return cls(sysid, x_tr, plan if info is InfoPattern.FULL else plan.reshape(-1, 3)[:1], t_s)


@dataclass(frozen=True, slots=True)
class FollowerMpcConfig:
    """Settings of P2/P3. Q = q I3, P = p I3 (terminal), R = r I3, per neighbour as in Example One."""

    info: InfoPattern = InfoPattern.FULL
    sample_s: float = 0.3
    horizon: int = 10
    q: float = 1.0
    p: float = 1.0
    r: float = 0.1
    prediction: NeighbourPrediction = NeighbourPrediction.ZERO_INPUT  # P3 only; see the module doc
    discretisation: Discretisation = Discretisation.ZERO_ORDER_HOLD
    z_min_m: float = 0.0
    v_xy_max_m_s: float = 3.0  # X_tr: |v_x|, |v_y| bound on the predictions (see the module doc)
    v_z_max_m_s: float = 1.5  # X_tr: |v_z| bound
    warm_start: bool = True
    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    max_iter: int = 4000

    def __post_init__(self) -> None:
        for name, kind in (("info", InfoPattern), ("prediction", NeighbourPrediction),
                           ("discretisation", Discretisation)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"FollowerMpcConfig.{name} must be a {kind.__name__}, got {getattr(self, name)!r}")
        for name in ("sample_s", "q", "p", "r", "z_min_m", "eps_abs", "eps_rel"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"FollowerMpcConfig.{name} must be a finite number, got {v!r}")
        if self.sample_s <= 0.0 or self.q <= 0.0 or self.p < 0.0 or self.r <= 0.0:
            raise ValueError("FollowerMpcConfig needs sample_s > 0, q > 0, p >= 0, r > 0")
        for name in ("v_xy_max_m_s", "v_z_max_m_s"):  # inf drops the bound
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or v <= 0.0:
                raise ValueError(f"FollowerMpcConfig.{name} must be a positive speed (or inf), got {v!r}")
        if self.eps_abs <= 0.0 or self.eps_rel < 0.0:
            raise ValueError("FollowerMpcConfig needs eps_abs > 0 and eps_rel >= 0")
        for name, lo in (("horizon", 1), ("max_iter", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"FollowerMpcConfig.{name} must be an int >= {lo}, got {v!r}")
        if not isinstance(self.warm_start, bool):
            raise ValueError("FollowerMpcConfig.warm_start must be a bool")


@dataclass(frozen=True, slots=True)
class FollowerMpcResult:
    """One solve: the input to apply, the plan to publish, the follower's own prediction.

    Built only by :class:`FollowerMpc` (not re-validated: it sits on the hot path).
    """

    u_tr: np.ndarray  # (3,) m/s^2 ENU: u*(k;k), eq. (19)
    plan: np.ndarray  # (N, 3) U_tr*(k)
    x_pred: np.ndarray  # (N+1, 6) predicted [p, v], row 0 = the measured state
    status: FollowerMpcStatus
    fallback: FollowerFallback
    iterations: int
    solver_time_s: float  # osqp info.run_time


def transition_matrices(sample_s: float, disc: Discretisation) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of x+ = A x + B u for x = [p, v] (6), u (3)."""
    t, eye = sample_s, np.eye(3)
    a = np.block([[eye, t * eye], [np.zeros((3, 3)), eye]])
    top = 0.5 * t * t * eye if disc is Discretisation.ZERO_ORDER_HOLD else np.zeros((3, 3))
    return a, np.vstack([top, t * eye])


def assumed_inputs(data: NeighbourData, info: InfoPattern, prediction: NeighbourPrediction,
                   count: int) -> np.ndarray:
    """(count, 3): the inputs neighbour j is assumed to apply from its sample k-1 on.

    Row 0 is u_j*(k-1). FULL: its plan, the last stage repeated past the end (eq. (17)).
    LIMITED: row 0, then zero or the same input (:class:`NeighbourPrediction`).
    """
    plan = data.u_plan
    if info is InfoPattern.FULL:
        return plan[np.minimum(np.arange(count), plan.shape[0] - 1)]
    out = np.zeros((count, 3)) if prediction is NeighbourPrediction.ZERO_INPUT else np.tile(plan[0], (count, 1))
    out[0] = plan[0]
    return out


def _start_and_inputs(data: NeighbourData, config: FollowerMpcConfig, a: np.ndarray, b: np.ndarray,
                      age_steps: int) -> tuple[np.ndarray, np.ndarray]:
    u = assumed_inputs(data, config.info, config.prediction, age_steps + config.horizon)
    x = data.x_tr
    for m in range(age_steps):
        x = a @ x + b @ u[m]
    return x, u[age_steps:]


def assumed_trajectory(data: NeighbourData, config: FollowerMpcConfig, age_steps: int = 1) -> np.ndarray:
    """(N+1, 6): x_j^(k+h; k), h = 0..N, from data published ``age_steps`` samples ago (eq. (16)-(17))."""
    if isinstance(age_steps, bool) or not isinstance(age_steps, int) or age_steps < 0:
        raise ValueError(f"age_steps must be an int >= 0, got {age_steps!r}")
    a, b = transition_matrices(config.sample_s, config.discretisation)
    x, u = _start_and_inputs(data, config, a, b, age_steps)
    out = [x]
    for h in range(config.horizon):
        out.append(a @ out[-1] + b @ u[h])
    return np.array(out)


def leader_translational_plan(plan_x: np.ndarray, plan_u: np.ndarray,
                              params: QuadParams) -> tuple[np.ndarray, np.ndarray]:
    """The leader's P1 plan in the followers' currency: (x_tr (6,), U_tr (N, 3)).

    ``plan_x`` (N+1, 12) is the paper-model state [p, euler, v, rates] over the horizon and
    ``plan_u`` (N, 4) the rotor speeds; stage h's acceleration is eq. (5) at the attitude of
    x_h with the thrust of u_h.
    """
    px, pu = np.asarray(plan_x, dtype=float), np.asarray(plan_u, dtype=float)
    if px.ndim != 2 or px.shape[1] != 12 or pu.ndim != 2 or pu.shape[1] != 4 or px.shape[0] != pu.shape[0] + 1:
        raise ValueError(f"leader_translational_plan needs plan_x (N+1, 12) and plan_u (N, 4), "
                         f"got {px.shape} and {pu.shape}")
    if not (np.all(np.isfinite(px)) and np.all(np.isfinite(pu))):
        raise ValueError("leader_translational_plan: the plan is not finite")
    u_tr = np.array([accel_from_attitude_thrust(px[h, 3], px[h, 4], px[h, 5],
                                                float(wrench_from_rotor_speeds(pu[h], params)[0]), params)
                     for h in range(pu.shape[0])])
    return np.concatenate([px[0, 0:3], px[0, 6:9]]), u_tr


def attitude_setpoint_from_u_tr(u_tr: Sequence[float], yaw_r: float,
                                params: QuadParams) -> tuple[float, np.ndarray, np.ndarray]:
    """Eq. (21): (thrust F_r in N, attitude quaternion wxyz ENU/FLU, euler [roll, pitch, yaw])."""
    u = _array(u_tr, (3,), "u_tr")
    if not math.isfinite(yaw_r):
        raise ValueError(f"yaw_r must be finite, got {yaw_r!r}")
    thrust, roll, pitch = attitude_thrust_from_accel(u, yaw_r, params)
    return thrust, euler_to_quat(roll, pitch, yaw_r), np.array([roll, pitch, yaw_r])


def _validate_offsets(offsets: Mapping[int, Sequence[float]]) -> dict[int, np.ndarray]:
    if not isinstance(offsets, Mapping) or len(offsets) == 0:
        raise ValueError("offsets must be a non-empty mapping {neighbour sysid: d_ij}")
    return {_sysid(j, "offset neighbour"): _array(d, (3,), f"offset d_ij for neighbour {j}")
            for j, d in offsets.items()}


class FollowerMpc:
    """P2/P3 for one follower: osqp problem built once, updated and warm-started every step."""

    def __init__(self, params: QuadParams, offsets: Mapping[int, Sequence[float]],
                 config: FollowerMpcConfig = FollowerMpcConfig(), accel_box: AccelBox | None = None) -> None:
        if not isinstance(config, FollowerMpcConfig):
            raise ValueError(f"config must be a FollowerMpcConfig, got {type(config).__name__}")
        self.params, self.config = params, config
        self.box = accel_box if accel_box is not None else feasible_accel_box(params)
        n = config.horizon
        self._a, self._b = transition_matrices(config.sample_s, config.discretisation)
        # x_h = Phi_h x0 + Gamma_h U for h = 0..N.
        phi = np.zeros((n + 1, 6, 6))
        gamma = np.zeros((n + 1, 6, 3 * n))
        phi[0] = np.eye(6)
        for h in range(n):
            phi[h + 1] = self._a @ phi[h]
            gamma[h + 1] = self._a @ gamma[h]
            gamma[h + 1][:, 3 * h:3 * h + 3] = self._b
        self._phi, self._gamma = phi.reshape(6 * (n + 1), 6), gamma.reshape(6 * (n + 1), 3 * n)
        self._sx = phi[1:, 0:3, :].reshape(3 * n, 6)  # positions h = 1..N
        self._su = gamma[1:, 0:3, :].reshape(3 * n, 3 * n)
        self._w = np.repeat(np.r_[np.full(n - 1, config.q), config.p], 3)
        sz, az = phi[1:, 2, :], gamma[1:, 2, :]
        self._sz = sz
        self._box_lo, self._box_hi = np.tile(self.box.lower, (n, 1)), np.tile(self.box.upper, (n, 1))
        # X_tr: v_h = v_0 + Gv U (h = 1..N); the full-box velocity change by h; the speed box.
        av = gamma[1:, 3:6, :].reshape(3 * n, 3 * n)
        steps = config.sample_s * np.arange(1, n + 1)[:, None]
        self._dv_hi = steps * self.box.upper
        self._dv_lo_margin = steps * self.box.lower + _V_MARGIN_M_S
        self._dv_hi_margin = self._dv_hi - _V_MARGIN_M_S
        self._q_ext = np.zeros(3 * n + 1)
        self._v_max = np.tile([config.v_xy_max_m_s, config.v_xy_max_m_s, config.v_z_max_m_s], (n, 1))
        # Highest z(h) inside U_tr and X_tr: climb at full u_z up to the (relaxed) speed cap. The cap
        # never rises with h, so that plan's v(h) - v_0 = min(h T u_z,max, cap(h) - v_0), and
        # z(h) - (z_0 + h T v_0) = Mz @ (v(1..N) - v_0), exact for either discretisation.
        t = config.sample_s
        if config.discretisation is Discretisation.ZERO_ORDER_HOLD:  # p+ = p + T (v + v+) / 2
            self._z_of_dv = t * (np.tril(np.ones((n, n)), 0) - 0.5 * np.eye(n))
        else:  # p+ = p + T v
            self._z_of_dv = t * np.tril(np.ones((n, n)), -1)
        # Rows: U_tr box (3N) | z(h) (N) | v(h) (3N) | the constant s = 1 (1, see below).
        self._lower = np.r_[np.tile(self.box.lower, n), np.zeros(n), -self._v_max.ravel(), 1.0]
        self._upper = np.r_[np.tile(self.box.upper, n), np.full(n, np.inf), self._v_max.ravel(), 1.0]
        self._v_lo_dev = self._lower[4 * n:7 * n].reshape(n, 3)  # views: filled in place each step
        self._v_hi_dev = self._upper[4 * n:7 * n].reshape(n, 3)
        # The extra variable s, fixed to 1 and absent from the cost, changes no solution. It keeps
        # osqp's adaptive rho sane when the optimum is U = 0 with active rows (a target under the
        # ground, sitting at z = 0): osqp normalises the primal residual by max|A x|, which is then
        # ~0, drives rho to its 1e6 ceiling and stalls (4000+ iterations); with s, max|A x| >= 1.
        a_con = sparse.block_diag([sparse.vstack([sparse.eye(3 * n), sparse.csc_matrix(az),
                                                  sparse.csc_matrix(av)]), sparse.eye(1)], format="csc")
        self._offsets: dict[int, np.ndarray] = {}
        self._apply_offsets(_validate_offsets(offsets))
        hess = self._hessian()
        self._p_rows, self._p_cols = np.nonzero(np.triu(np.ones_like(hess)) * (np.abs(hess) > 0))
        p_upper = sparse.csc_matrix((hess[self._p_rows, self._p_cols], (self._p_rows, self._p_cols)),
                                    shape=(3 * n + 1, 3 * n + 1))
        self._p_order = np.lexsort((self._p_rows, self._p_cols))  # CSC order of (row, col) pairs
        self._solver = osqp.OSQP()
        self._solver.setup(p_upper, np.zeros(3 * n + 1), a_con, self._lower, self._upper, verbose=False,
                           eps_abs=config.eps_abs, eps_rel=config.eps_rel, max_iter=config.max_iter,
                           warm_starting=config.warm_start, polishing=False)
        self._last_plan: np.ndarray | None = None
        self._failures = 0

    # --- the cost's data -------------------------------------------------------------------
    def _apply_offsets(self, offsets: dict[int, np.ndarray]) -> None:
        n_nb = len(offsets)
        g = 2.0 * n_nb * self._su.T * self._w  # 2 n Su^T W
        d_mean = np.mean(np.array(list(offsets.values())), axis=0)
        self._g_sx, self._g_su = g @ self._sx, g @ self._su
        self._q_offset = g @ np.tile(d_mean, self.config.horizon)
        self._offsets = offsets

    def _hessian(self) -> np.ndarray:
        return self._g_su + 2.0 * self.config.r * np.eye(3 * self.config.horizon)

    @property
    def offsets(self) -> dict[int, np.ndarray]:
        return dict(self._offsets)

    def set_offsets(self, offsets: Mapping[int, Sequence[float]]) -> None:
        """Replace the neighbour set and offsets live (validated first; nothing changes on error)."""
        new = _validate_offsets(offsets)
        count_before = len(self._offsets)
        self._apply_offsets(new)
        if len(new) != count_before:  # the Hessian scales with the number of neighbours
            hess = self._hessian()
            self._solver.update(Px=hess[self._p_rows, self._p_cols][self._p_order])
        log.info("follower MPC offsets now %s", {j: d.tolist() for j, d in new.items()})

    def set_iteration_limit(self, max_iter: int) -> None:
        """Bound osqp's iterations from now on (e.g. to cap solve time)."""
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"max_iter must be an int >= 1, got {max_iter!r}")
        self._solver.update_settings(max_iter=max_iter)

    # --- one step --------------------------------------------------------------------------
    def solve(self, x_tr: np.ndarray, neighbours: Mapping[int, NeighbourData],
              now_s: float | None = None) -> FollowerMpcResult:
        """Solve P2/P3 at the follower's measured x_tr = [p, v] (ENU).

        ``neighbours`` must hold every neighbour of the offsets (extra entries are ignored).
        Their data is taken as published one sample ago (the paper's k-1); pass ``now_s`` to
        use each data's stamp instead (age rounded to whole samples, at least 0).
        """
        x0 = np.asarray(x_tr, dtype=float)
        if x0.shape != (6,) or not np.isfinite(x0).all():
            raise ValueError(f"x_tr must be a finite (6,) [p, v], got {x_tr!r}")
        cfg, n = self.config, self.config.horizon
        x_hat_sum, u_hat_sum = np.zeros(6), np.zeros(3 * n)
        for j in self._offsets:
            data = neighbours.get(j)
            if data is None:
                raise ValueError(f"no data for neighbour {j} (neighbours of this follower: {list(self._offsets)})")
            if data.sysid != j:
                raise ValueError(f"data under key {j} is from agent {data.sysid}")
            age = 1 if now_s is None else max(0, int(round((now_s - data.t_s) / cfg.sample_s)))
            xh, uh = _start_and_inputs(data, cfg, self._a, self._b, age)
            x_hat_sum += xh
            u_hat_sum += uh.ravel()
        n_nb = len(self._offsets)
        q = self._g_sx @ (x0 - x_hat_sum / n_nb) - self._g_su @ (u_hat_sum / n_nb) - self._q_offset
        # X_tr as bounds on v(h) - v_0, widened to full braking when |v_0| is already too high.
        v0 = x0[3:6]
        np.maximum(self._v_max - v0, self._dv_lo_margin, out=self._v_hi_dev)
        np.minimum(-self._v_max - v0, self._dv_hi_margin, out=self._v_lo_dev)
        dz_top = self._z_of_dv @ np.minimum(self._dv_hi[:, 2], self._v_hi_dev[:, 2])
        self._lower[3 * n:4 * n] = np.minimum(cfg.z_min_m - self._sz @ x0, dz_top - _Z_MARGIN_M)
        self._q_ext[:3 * n] = q
        self._solver.update(q=self._q_ext, l=self._lower, u=self._upper)
        res = self._solver.solve(raise_error=False)
        status = _OSQP_STATUS.get(res.info.status_val, FollowerMpcStatus.SOLVER_ERROR)
        fallback = FollowerFallback.NONE
        if status.usable and np.isfinite(res.x).all():
            plan = np.minimum(np.maximum(res.x[:3 * n].reshape(n, 3), self._box_lo), self._box_hi)
            self._last_plan, self._failures = plan, 0
        else:
            self._failures += 1
            if self._last_plan is not None and self._failures < n:
                fallback = FollowerFallback.SHIFTED_PLAN
                plan = self._last_plan[np.minimum(np.arange(n) + self._failures, n - 1)]
            else:
                fallback = FollowerFallback.HOVER
                plan = np.zeros((n, 3))
            log.warning("follower MPC %s after %d iterations: fallback %s", status.value, res.info.iter,
                        fallback.value)
        x_pred = (self._phi @ x0 + self._gamma @ plan.ravel()).reshape(n + 1, 6)
        return FollowerMpcResult(plan[0].copy(), plan, x_pred, status, fallback, int(res.info.iter),
                                 float(res.info.run_time))
