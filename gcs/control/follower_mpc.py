"""The followers' upper layer: distributed MPC on the translational motion (P2 / P3).

Follower i minimises the paper's cost (15) with the sign of docs/paper.md over N samples of T,

    sum_j sum_{h=1..N-1} ||y_i(h) - y_j^(h) - d_ij||^2_Q + ||y_i(N) - y_j^(N) - d_ij||^2_P
        + sum_{h=0..N-1} ||u_i(h)||^2_R,

subject to u_i in U_tr = ``feasible_accel_box(params)``, z >= z_min and a velocity box X_tr
on its predictions (both relaxed to what is reachable, so the QP is always feasible) and a
minimum separation from every vehicle it knows of (:mod:`gcs.control.separation`). The
target is ``p_i = p_j + d_ij`` (``gcs/control/formation.py``). y_j^ is neighbour j's assumed
trajectory from what j published one sample ago (eq. (16)-(17), docs/paper.md, item 4): under FULL
(P2) its whole plan, shifted, the last stage repeated; under LIMITED (P3) its first input,
then zero (the paper's equation, default) or held (:class:`NeighbourPrediction`). Its own
prediction is the paper's double integrator or, by default, one with the onboard attitude
loop's lag (:mod:`gcs.control.follower_model`); neighbours are predicted as double integrators
in the cost, and the other followers through the lag where d_safe is kept from them.

The QP is condensed (U = [u_0..u_{N-1}] plus one separation slack), built once and updated
every step, on a selectable back-end (:class:`~vehicles.qp_backends.QpBackend`, default
daqp). A failed solve falls back to the previous plan shifted by one sample per failure
(SHIFTED_PLAN), after N failures to u_tr = 0 (HOVER). Design notes: ``docs/follower-control.md``.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from gcs.control.follower_data import StepData, StepMatrices
from gcs.control.follower_model import (
    DEFAULT_ATTITUDE_LAG,
    AttitudeLag,
    FollowerFormulation,
    attitude_setpoint_from_u_tr,
    leader_translational_plan,
    neighbour_path_map,
    prediction_model,
    stacked_prediction,
    state_size,
)
from gcs.control.info import InfoPattern
from gcs.control.separation import SeparationConfig, default_d_safe_m
from vehicles.params import QuadParams
from vehicles.qp_backends import QpBackend, QpSettings, QpSolution, QpStatus, make_dense_solver
from vehicles.translational import AccelBox, feasible_accel_box

__all__ = [
    "InfoPattern", "NeighbourPrediction", "Discretisation", "FollowerMpcStatus", "FollowerFallback",
    "NeighbourData", "OtherPaths", "FollowerMpcConfig", "FollowerMpcResult", "FollowerMpc", "FollowerFormulation",
    "QpBackend", "SeparationConfig",
    "transition_matrices", "assumed_inputs", "assumed_trajectory", "leader_translational_plan",
    "attitude_setpoint_from_u_tr",
]

log = logging.getLogger(__name__)

_Z_MARGIN_M = 0.01  # how far below the reachable height the relaxed z bound sits
_V_MARGIN_M_S = 1e-3  # how far outside the full-brake velocity a relaxed speed bound sits
_BIG = 1e30  # infinity for both back-ends (osqp's OSQP_INFTY)
DEFAULT_SLOTS = 8  # vehicles per solve the compiled step data takes: neighbours, then others to keep d_safe from


class NeighbourPrediction(enum.Enum):
    """P3: what a neighbour is assumed to do after the one input it published."""

    ZERO_INPUT = "zero-input"  # the paper's equation: g(x, 0)
    CONSTANT_INPUT = "constant-input"  # the paper's text: the input is held


class Discretisation(enum.Enum):
    ZERO_ORDER_HOLD = "zoh"  # exact for u held over T (default)
    EULER = "euler"  # eq. (14)


FollowerMpcStatus = QpStatus  # a solve's status is its QP's (vehicles.qp_backends, either back-end)


class FollowerFallback(enum.Enum):
    NONE = "none"
    SHIFTED_PLAN = "shifted-plan"
    HOVER = "hover"  # u_tr = 0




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
    flat: np.ndarray = field(init=False, repr=False, compare=False)  # [x_tr, u_plan row by row]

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
        flat = np.concatenate((self.x_tr, self.u_plan.ravel()))
        flat.flags.writeable = False
        object.__setattr__(self, "flat", flat)

    @classmethod
    def publish(cls, sysid: int, x_tr: np.ndarray, plan: np.ndarray, t_s: float,
                info: InfoPattern) -> NeighbourData:
        """What an agent sends its dependants: the whole plan for FULL, its first row for LIMITED."""
        plan = np.asarray(plan, dtype=float)
        return cls(sysid, x_tr, plan if info is InfoPattern.FULL else plan.reshape(-1, 3)[:1], t_s)


@dataclass(frozen=True, eq=False)
class OtherPaths:
    """The vehicles a follower keeps d_safe from besides its neighbours, predicted over the
    horizon at one instant (:meth:`FollowerMpc.predict_others`): made once per step and
    shared by every follower of that step with the same prediction (``spec``), so a swarm
    of N costs N path predictions per step, not N^2."""

    ids: np.ndarray  # (V,) their sysids
    paths: np.ndarray  # (V, N + 1, 3) their assumed positions at h = 0..N
    spec: tuple  # what the prediction depends on (horizon, sample, info, prediction, max age)
    rows: dict[int, int] = field(default_factory=dict)  # sysid -> row (filled in when empty)

    def __post_init__(self) -> None:
        if not self.rows:
            self.rows.update((int(j), r) for r, j in enumerate(self.ids))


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
    formulation: FollowerFormulation = FollowerFormulation.LAG_AWARE
    lag: AttitudeLag = DEFAULT_ATTITUDE_LAG  # LAG_AWARE only
    backend: QpBackend = QpBackend.DAQP
    separation: SeparationConfig = field(default_factory=SeparationConfig)
    z_min_m: float = 0.0
    v_xy_max_m_s: float = 3.0  # X_tr: |v_x|, |v_y| bound on the predictions (docs/follower-control.md)
    v_z_max_m_s: float = 1.5  # X_tr: |v_z| bound
    warm_start: bool = True
    eps_abs: float = 1e-5  # osqp's tolerances (daqp solves to its own 1e-6 primal tolerance)
    eps_rel: float = 1e-5
    max_iter: int = 4000

    def __post_init__(self) -> None:
        for name, kind in (("info", InfoPattern), ("prediction", NeighbourPrediction),
                           ("discretisation", Discretisation), ("formulation", FollowerFormulation),
                           ("lag", AttitudeLag), ("backend", QpBackend), ("separation", SeparationConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"FollowerMpcConfig.{name} must be a {kind.__name__}, got {getattr(self, name)!r}")
        if self.discretisation is Discretisation.EULER and self.formulation is not FollowerFormulation.PAPER:
            raise ValueError("FollowerMpcConfig: the Euler discretisation (eq. (14)) needs formulation=paper")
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


class FollowerMpcResult(NamedTuple):
    """One solve: the input to apply, the plan to publish, the follower's own prediction.

    Built only by :class:`FollowerMpc` (a named tuple, not re-validated: it is made on every
    step, and a frozen dataclass costs several microseconds to build).
    """

    u_tr: np.ndarray  # (3,) m/s^2 ENU: u*(k;k), eq. (19)
    plan: np.ndarray  # (N, 3) U_tr*(k)
    status: FollowerMpcStatus
    fallback: FollowerFallback
    iterations: int
    solver_time_s: float  # the back-end's own solve time
    separation_slack_m: float = 0.0  # > 0: the separation could not be met by this much (predicted)
    separation_vehicles: tuple[int, ...] = ()  # the vehicles constrained in this solve
    pred_x0: np.ndarray | None = None  # the prediction's start and map (x_pred is computed when read)
    pred_map: np.ndarray | None = None

    @property
    def x_pred(self) -> np.ndarray:
        """(N+1, 6) predicted [p, v] under the plan, row 0 = the measured state."""
        assert self.pred_x0 is not None and self.pred_map is not None
        full = self.pred_map @ np.concatenate((self.pred_x0, self.plan.ravel()))
        return full.reshape(self.plan.shape[0] + 1, -1)[:, :6]


def transition_matrices(sample_s: float, disc: Discretisation) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the double integrator x+ = A x + B u for x = [p, v] (6), u (3)."""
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


def _validate_offsets(offsets: Mapping[int, Sequence[float] | np.ndarray]) -> dict[int, np.ndarray]:
    if not isinstance(offsets, Mapping) or len(offsets) == 0:
        raise ValueError("offsets must be a non-empty mapping {neighbour sysid: d_ij}")
    return {_sysid(j, "offset neighbour"): _array(d, (3,), f"offset d_ij for neighbour {j}")
            for j, d in offsets.items()}


class FollowerMpc:
    """P2/P3 for one follower: the QP built once, updated and warm-started every step.

    ``config`` may be replaced live by one that differs in ``info``, ``prediction``, the
    weights' meaning aside (``set_offsets``) or ``separation``; the formulation, horizon,
    sample, weights and back-end are built in.
    """

    def __init__(self, params: QuadParams, offsets: Mapping[int, Sequence[float] | np.ndarray],
                 config: FollowerMpcConfig = FollowerMpcConfig(), accel_box: AccelBox | None = None, *,
                 slots: int = DEFAULT_SLOTS, cache_dir: str | None = None, sysid: int | None = None,
                 lagged: Collection[int] = ()) -> None:
        """``slots``: how many vehicles (neighbours, then others within reach) the compiled
        step data takes per solve (it is rebuilt when the neighbours and ``max_vehicles``
        need more; more others are pre-filtered to the nearest). ``cache_dir``: where its
        compiled function is kept (default: vehicles.compiled's). ``sysid``: the follower's
        own, left out of ``solve``'s ``others``. ``lagged``: the vehicles whose published plans
        are what they ask of their attitude loop (the formation's followers): with the
        lag-aware formulation d_safe is kept from them on their plans through the lag, as
        this follower predicts itself (the neighbours among them too, when ``others`` come:
        their cost paths stay the double integrator's); any other vehicle (the leader, whose
        plan is its predicted acceleration) is predicted as a double integrator."""
        if not isinstance(config, FollowerMpcConfig):
            raise ValueError(f"config must be a FollowerMpcConfig, got {type(config).__name__}")
        if isinstance(slots, bool) or not isinstance(slots, int) or slots < 1:
            raise ValueError(f"slots must be an int >= 1, got {slots!r}")
        self.params, self.config = params, config
        self._built = config
        self.box = accel_box if accel_box is not None else feasible_accel_box(params)
        n, t = config.horizon, config.sample_s
        self._nx = state_size(config.formulation)
        euler = config.discretisation is Discretisation.EULER
        phi, gamma = stacked_prediction(*prediction_model(config.formulation, config.lag, t, euler=euler), n)
        self._phi, self._gamma = phi.reshape(-1, self._nx), gamma.reshape(-1, 3 * n)
        self._sx = phi[1:, 0:3, :].reshape(3 * n, self._nx)  # own positions h = 1..N
        self._su = gamma[1:, 0:3, :].reshape(3 * n, 3 * n)
        self._a, self._b = transition_matrices(t, config.discretisation)  # neighbours: the double integrator
        self._lagged = frozenset(int(j) for j in lagged) if config.formulation is FollowerFormulation.LAG_AWARE \
            else frozenset()
        self._a_lag, self._b_lag = prediction_model(config.formulation, config.lag, t) if self._lagged \
            else (self._a, self._b)
        self._w = np.repeat(np.r_[np.full(n - 1, config.q), config.p], 3)
        sz, az = phi[1:, 2, :], gamma[1:, 2, :]
        sv, av = phi[1:, 3:6, :].reshape(3 * n, self._nx), gamma[1:, 3:6, :].reshape(3 * n, 3 * n)
        self._box_lo, self._box_hi = np.tile(self.box.lower, (n, 1)), np.tile(self.box.upper, (n, 1))
        # X_tr: v_h = Sv x0 + Av U (h = 1..N); the extreme velocity changes inside the box, each
        # attained by one plan for every h at once (Av >= 0 entrywise: the lag's step response is >= 0).
        lo, hi = self._box_lo.ravel(), self._box_hi.ravel()
        avp, avn = np.maximum(av, 0.0), np.minimum(av, 0.0)
        dv_min, dv_max = (avp @ lo + avn @ hi).reshape(n, 3), (avp @ hi + avn @ lo).reshape(n, 3)
        v_max = np.minimum(np.tile([config.v_xy_max_m_s, config.v_xy_max_m_s, config.v_z_max_m_s], (n, 1)), _BIG)
        # Highest z(h) inside U_tr and X_tr (the vertical axis is a double integrator in every
        # formulation): climb at full u_z up to the (relaxed) speed cap; the cap never rises with
        # h, so z(h) - (z_0 + h T v_0) = Mz @ (v(1..N) - v_0), exact for either discretisation.
        if config.discretisation is Discretisation.ZERO_ORDER_HOLD:  # p+ = p + T (v + v+) / 2
            z_of_dv = t * (np.tril(np.ones((n, n)), 0) - 0.5 * np.eye(n))
        else:  # p+ = p + T v
            z_of_dv = t * np.tril(np.ones((n, n)), -1)
        sep = config.separation
        self._n_sep = 2 * sep.max_vehicles * n if sep.enabled else 0
        self._d_safe = (sep.d_safe_m if sep.d_safe_m is not None else default_d_safe_m(params.arm_m))
        nz = 3 * n + (1 if sep.enabled else 0)  # [U, separation slack]
        self._nz, self._n3 = nz, 3 * n
        # Rows: z(h) (N) | v(h) (3N) | separation (K N).
        m = 4 * n + self._n_sep
        self._amat = np.zeros((m, nz))
        self._amat[0:n, :3 * n], self._amat[n:4 * n, :3 * n] = az, av
        if sep.enabled:
            self._amat[4 * n:, 3 * n] = 1.0
        lower = np.concatenate([np.zeros(n), -v_max.ravel(), np.full(self._n_sep, -_BIG)])
        upper = np.concatenate([np.full(n, _BIG), v_max.ravel(), np.full(self._n_sep, _BIG)])
        self._lb = np.concatenate([lo, np.zeros(nz - 3 * n)])
        self._ub = np.concatenate([hi, np.full(nz - 3 * n, _BIG)])
        self._mfull = np.hstack([self._phi, self._gamma])  # [x0, U] -> x_0..x_N
        self._matrices = StepMatrices(
            self._sx, self._su, sv, sz, 2.0 * self._su.T * self._w, v_max, dv_min + _V_MARGIN_M_S,
            dv_max - _V_MARGIN_M_S, dv_max[:, 2].copy(), z_of_dv, _Z_MARGIN_M,
            sep.slack_l1 if sep.enabled else None, self._n_sep, _BIG)
        self._spec = (config.formulation, config.lag, config.discretisation, n, t, config.q, config.p,
                      config.v_xy_max_m_s, config.v_z_max_m_s, sep.enabled, sep.slack_l1, sep.max_vehicles,
                      tuple(self.box.lower), tuple(self.box.upper))
        self._cache_dir = cache_dir
        self._slots = slots
        self._data: StepData  # (built by _apply_offsets)
        self._live: FollowerMpcConfig | None = None  # the config whose live numbers the buffers hold
        self._own = () if sysid is None else (int(sysid),)
        self._paths_spec: tuple = ()  # (set with the live numbers)
        self._offsets: dict[int, np.ndarray] = {}
        self._apply_offsets(_validate_offsets(offsets))
        q0 = np.zeros(nz)
        if sep.enabled:
            q0[3 * n] = sep.slack_l1
        pattern = np.zeros_like(self._amat, dtype=bool)
        pattern[4 * n:] = True
        settings = QpSettings(config.eps_abs, config.eps_rel, config.max_iter, config.warm_start)
        self._solver = make_dense_solver(config.backend, self._hessian(), q0, self._amat, self._lb, self._ub,
                                         lower, upper, settings, a_pattern=pattern | (np.abs(self._amat) > 0))
        # With no vehicle in range the separation rows are empty: the same QP without them (the
        # step's usual case; fewer rows for the back-end to carry), its row bounds copied over.
        self._solver_free = self._solver if not self._n_sep else make_dense_solver(
            config.backend, self._hessian(), q0, self._amat[:4 * n], self._lb, self._ub, lower[:4 * n],
            upper[:4 * n], settings)
        self._bind_data()
        self._maps: dict[tuple[int, int, bool], np.ndarray] = {}  # (age, plan rows, through the lag) -> path map
        self._last_plan: np.ndarray | None = None
        self._last_x0: np.ndarray | None = None
        self._last_applied = np.zeros((n, 3))
        self._failures = 0

    # --- the cost's data -------------------------------------------------------------------
    def _apply_offsets(self, offsets: dict[int, np.ndarray]) -> None:
        n_nb = len(offsets)
        g = 2.0 * n_nb * self._su.T * self._w  # 2 n Su^T W
        self._g_su = g @ self._su
        # Every neighbour needs a slot of the compiled step data, and max_vehicles others too.
        need = n_nb + (self._n_sep // (2 * self._built.horizon))
        if not hasattr(self, "_data") or need > self._data.slots:
            slots = self._slots if need <= self._slots else 1 << need.bit_length()
            self._data = StepData(self._matrices, slots, self._spec, self._cache_dir)
            self._live = None
            if hasattr(self, "_solver"):
                self._bind_data()
        self._coop: Collection[int] | None = None  # the shares of the neighbours' slots: rewritten
        self._place: tuple | None = None  # others' placement in the slots (_place_others): redone
        d = self._data
        d.weights[:] = 0.0
        d.weights[:n_nb] = 1.0 / n_nb
        d.par[0:3] = np.mean(np.array(list(offsets.values())), axis=0)
        d.par[3] = n_nb
        self._offsets = offsets
        self._neighbour_ids = list(offsets)

    def _bind_data(self) -> None:
        """Point the step data's outputs at the back-end's row bounds and A's separation rows."""
        d, m4 = self._data, 4 * self._built.horizon
        d.bind_bounds(self._solver_free.row_lower, self._solver_free.row_upper)  # written in place
        if d.has_rows:  # (copied into the QP with the rows when they are used)
            d.bind_rows(self._amat[m4:], self._solver.row_lower[m4:])
            keep_right = self._built.separation.keep_right_rad
            d.sep[:3] = (self._d_safe, math.cos(keep_right), math.sin(keep_right))

    def _hessian(self) -> np.ndarray:
        n3 = 3 * self._built.horizon
        h = np.zeros((self._nz, self._nz))
        h[:n3, :n3] = self._g_su + 2.0 * self._built.r * np.eye(n3)
        if self._nz > n3:
            h[n3, n3] = 2.0 * self._built.separation.slack_l2
        return h

    @property
    def offsets(self) -> dict[int, np.ndarray]:
        return dict(self._offsets)

    @property
    def d_safe_m(self) -> float:
        return self._d_safe

    @property
    def formulation(self) -> FollowerFormulation:
        return self._built.formulation

    @property
    def compiled(self) -> bool:
        """Whether the step data runs as compiled C (else the casadi VM)."""
        return self._data.compiled

    def set_offsets(self, offsets: Mapping[int, Sequence[float] | np.ndarray]) -> None:
        """Replace the neighbour set and offsets live (validated first; nothing changes on error)."""
        new = _validate_offsets(offsets)
        count_before = len(self._offsets)
        self._apply_offsets(new)
        if len(new) != count_before:  # the Hessian scales with the number of neighbours
            h = self._hessian()
            self._solver.update(h=h)
            if self._solver_free is not self._solver:
                self._solver_free.update(h=h)
        log.info("follower MPC offsets now %s", {j: d.tolist() for j, d in new.items()})

    def set_iteration_limit(self, max_iter: int) -> None:
        """Bound the back-end's iterations from now on (e.g. to cap solve time)."""
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"max_iter must be an int >= 1, got {max_iter!r}")
        self._solver.set_iteration_limit(max_iter)
        self._solver_free.set_iteration_limit(max_iter)

    # --- one step --------------------------------------------------------------------------
    def _predicted_lag(self) -> np.ndarray:
        """The lag state now as the last solve predicted it (no measurement given): x_1's."""
        if self._last_x0 is None:
            return np.zeros(self._nx - 6)
        x1 = self._mfull[self._nx:2 * self._nx] @ np.concatenate((self._last_x0, self._last_applied.ravel()))
        return x1[6:]

    def _path_map(self, age: int, plan_len: int, lagged: bool) -> np.ndarray:
        """The linear map [x_j, plan_j] -> x_j^'s positions at h = 0..N (eq. (16)-(17)) (3N + 3)
        under the live info pattern and prediction, through the lag or not, cached."""
        cfg = self.config
        a, b = (self._a_lag, self._b_lag) if lagged else (self._a, self._b)
        m = neighbour_path_map(a, b, self._built.horizon, age, plan_len, cfg.info is InfoPattern.FULL,
                               cfg.prediction is NeighbourPrediction.CONSTANT_INPUT)
        if len(self._maps) > 256:  # ages of stale data: never unbounded
            self._maps.clear()
        self._maps[(age, plan_len, lagged)] = m
        return m

    @property
    def paths_spec(self) -> tuple:
        """What :meth:`predict_others` depends on (an :class:`OtherPaths`' ``spec``)."""
        if self.config is not self._live:
            self._refresh_live()
        return self._paths_spec

    def predict_others(self, others: Mapping[int, NeighbourData], now_s: float | None = None) -> OtherPaths:
        """Every vehicle of ``others`` predicted over the horizon as a neighbour would be (its
        data aged by its stamp at ``now_s``, else one sample; data older than the
        separation's ``max_age_s`` left out): pass the result as ``solve(others=...)`` of
        every follower of the step with this prediction (the followers of one formation)."""
        if self.config is not self._live:
            self._refresh_live()
        n, t_s, max_age = self._built.horizon, self._built.sample_s, self.config.separation.max_age_s
        ids: list[int] = []
        paths = np.empty((len(others), 3 * n + 3))
        maps = self._maps
        for j, data in others.items():
            if now_s is None:
                age = 1
            elif now_s - data.t_s > max_age:
                continue
            else:
                age = max(0, int(round((now_s - data.t_s) / t_s)))
            key = (age, data.u_plan.shape[0], j in self._lagged)
            m = maps.get(key)
            if m is None:
                m = self._path_map(*key)
            m.dot(data.flat, out=paths[len(ids)])
            ids.append(j)
        return OtherPaths(np.array(ids, dtype=int), paths[:len(ids)].reshape(len(ids), n + 1, 3), self._paths_spec)

    def solve(self, x_tr: np.ndarray, neighbours: Mapping[int, NeighbourData], now_s: float | None = None, *,
              lag_state: np.ndarray | None = None, others: Mapping[int, NeighbourData] | OtherPaths | None = None,
              cooperative: Collection[int] = ()) -> FollowerMpcResult:
        """Solve P2/P3 at the follower's measured x_tr = [p, v] (ENU).

        ``neighbours`` must hold every neighbour of the offsets (extra entries are ignored).
        Their data is taken as published one sample ago (the paper's k-1); pass ``now_s`` to
        use each data's stamp instead (age rounded to whole samples, at least 0).
        ``lag_state``: the measured [a_x, a_x', a_y, a_y'] for the lag-aware formulation
        (:func:`~gcs.control.follower_model.lag_state`; default: this MPC's own prediction).
        ``others``: the latest data of any other vehicle to keep d_safe from, or those
        vehicles predicted once for the whole step (:meth:`predict_others`; the neighbours
        are kept from in any case and left out of it; the follower itself is left out when
        the MPC was given its ``sysid``, else it must not be among them);
        ``cooperative``: those of them that avoid too (other followers: each takes half).
        """
        d = self._data
        if self.config is not self._live:
            self._refresh_live()
        xt = x_tr if isinstance(x_tr, np.ndarray) else np.asarray(x_tr, dtype=float)
        x = d.x0
        if self._nx > 6:
            lag = self._predicted_lag() if lag_state is None else lag_state
            if xt.shape != (6,) or getattr(lag, "shape", None) != (self._nx - 6,):
                raise ValueError(f"x_tr (6,) [p, v] and lag_state ({self._nx - 6},) must be finite, got {x_tr!r}, "
                                 f"{lag_state!r}")
            x[6:] = lag
        elif xt.shape != (6,):
            raise ValueError(f"x_tr must be (6,) [p, v], got {x_tr!r}")
        x[:6] = xt
        paths, maps, t_s = d.path_rows, self._maps, self._built.sample_s
        for slot, j in enumerate(self._neighbour_ids):
            data = neighbours.get(j)
            if data is None or data.sysid != j:
                self._check_state(x, x_tr, lag_state)  # a bad state is named first
                if data is None:
                    raise ValueError(f"no data for neighbour {j} (neighbours of this follower: {list(self._offsets)})")
                raise ValueError(f"data under key {j} is from agent {data.sysid}")
            age = 1 if now_s is None else max(0, int(round((now_s - data.t_s) / t_s)))
            m = maps.get((age, data.u_plan.shape[0], False))  # (the cost's: the double integrator)
            if m is None:
                m = self._path_map(age, data.u_plan.shape[0], False)
            m.dot(data.flat, paths[slot])
        k = len(self._neighbour_ids)
        slot_ids = self._neighbour_ids  # the sysid in each slot in use
        if self._n_sep:
            if cooperative is not self._coop:
                self._share_neighbours(cooperative)
            first = 0
            if others:
                slot_ids, k = self._place_others(others, now_s, cooperative)
                if self._lagged:  # the neighbours' paths through the lag came again with the others:
                    first = len(self._neighbour_ids)  # kept from on those, not on their cost paths
            if d.sep[4] != first:
                d.sep[4] = first
        d.par[5] = k
        d.trigger()  # q, the row bounds and the separation rows, straight into the back-end's arrays
        if not math.isfinite(d.finite[0]):  # the sum of x0, q and the bounds (nothing has been sent)
            self._check_state(x, x_tr, lag_state)
            raise ValueError(f"follower {list(self._offsets)}: the QP's data overflows (state {x_tr!r})")
        used: tuple[int, ...] = ()
        if self._solver_free is self._solver:  # no separation rows
            solver = self._solver
            solver.update_rows(d.q)
        elif n_used := int(d.used[0]):
            d.rows()  # A's separation block and the rows' lower bounds
            pick = d.pick
            used = (slot_ids[int(pick[0])],) if n_used == 1 else tuple([slot_ids[int(i)] for i in pick[:n_used]])
            solver = self._solver
            m4 = d.lower.size
            solver.row_lower[:m4] = d.lower
            solver.row_upper[:m4] = d.upper
            solver.update_rows(d.q, self._amat)
        else:
            solver = self._solver_free  # (A's separation block is empty: not sent, the rows not carried)
            solver.update_rows(d.q)
        sol = solver.solve()
        x0 = x.copy()
        if sol.status is QpStatus.SOLVED:  # the common case, in short (finite data: a finite solution)
            n3 = self._n3
            plan = sol.x[:n3].reshape(-1, 3)  # (the back-end's fresh array: clipped in place)
            np.maximum(plan, self._box_lo, out=plan)
            np.minimum(plan, self._box_hi, out=plan)
            self._last_plan, self._failures = plan, 0
            d.last2[...] = plan
            self._last_x0, self._last_applied = x0, plan
            slack = float(sol.x[n3]) if self._nz > n3 else 0.0
            return FollowerMpcResult(plan[0], plan, FollowerMpcStatus.SOLVED, FollowerFallback.NONE,
                                     sol.iterations, sol.solve_time_s, slack if slack > 0.0 else 0.0, used,
                                     x0, self._mfull)
        return self._result(sol, x0, used)

    def _share_neighbours(self, cooperative: Collection[int]) -> None:
        """Each neighbour's part of the separation in its slot (1/2: it avoids too); kept while
        the same immutable ``cooperative`` comes again."""
        nb = len(self._neighbour_ids)
        self._data.share[:nb] = [0.5 if j in cooperative else 1.0 for j in self._neighbour_ids]
        self._coop = cooperative if isinstance(cooperative, (tuple, frozenset)) else None
        self._place = None  # (the others' shares too)

    def _placement(self, ids: np.ndarray, cooperative: Collection[int]) -> tuple:
        """Where the vehicles ``ids`` (an OtherPaths') go in the slots: (their key, the rows
        of those kept from, the slots' sysids, whether they fit, the runs (slots, rows) to copy)."""
        d, nb = self._data, len(self._neighbour_ids)
        out = {*self._own} if self._lagged else {*self._neighbour_ids, *self._own}  # (see solve)
        rows = np.array([r for r, j in enumerate(ids.tolist()) if j not in out], dtype=np.intp)
        fits = rows.size <= d.slots - nb
        slot_ids, runs = [], []
        if fits:
            slot_ids = [*self._neighbour_ids, *ids[rows].tolist()]
            d.share[nb:nb + rows.size] = [0.5 if j in cooperative else 1.0 for j in slot_ids[nb:]]
            start = 0
            for i in range(1, rows.size + 1):
                if i == rows.size or rows[i] != rows[i - 1] + 1:
                    runs.append((slice(nb + start, nb + i), slice(int(rows[start]), int(rows[i - 1]) + 1)))
                    start = i
        self._place = (ids.tobytes(), rows, slot_ids, fits, runs)
        return self._place

    def _place_others(self, others: Mapping[int, NeighbourData] | OtherPaths, now_s: float | None,
                      cooperative: Collection[int]) -> tuple[list[int], int]:
        """Put the vehicles of ``others`` (not neighbours, not the follower itself) into the
        slots after the neighbours', with their shares; returns the sysids of the slots and how
        many are in use. More of them than free slots: only the nearest within reach (by their
        smallest squared distance to the linearisation path over h = 1..N), in their order."""
        if not isinstance(others, OtherPaths):
            others = self.predict_others(others, now_s)
        elif others.spec != self._paths_spec:
            raise ValueError(f"others were predicted for {others.spec}, this follower predicts {self._paths_spec}")
        d, ids, nb = self._data, others.ids, len(self._neighbour_ids)
        key = ids.tobytes()
        place = self._place
        if place is None or place[0] != key:  # (a new set of vehicles: once per run, as a rule)
            place = self._placement(ids, cooperative)
        if place[3]:  # all in the free slots: copied as runs of consecutive rows
            paths, dst = others.paths, d.paths3
            for to, of in place[4]:
                dst[to] = paths[of]
            return place[2], place[1].size + nb
        rows = place[1]
        flat = others.paths.reshape(ids.size, -1)
        d.par[5] = nb
        d.trigger()  # (p_lin)
        gap = others.paths[rows, 1:] - d.p_lin[1:]
        d2 = np.minimum.reduce(np.einsum("vhk,vhk->vh", gap, gap), axis=1)
        idx = (d2 < self._reach2).nonzero()[0]
        if idx.size > d.slots - nb:
            idx = np.sort(idx[np.argsort(d2[idx], kind="stable")[:d.slots - nb]])
        chosen = ids[rows[idx]].tolist()
        np.take(flat, rows[idx], axis=0, out=d.paths[nb:nb + idx.size])
        d.share[nb:nb + idx.size] = [0.5 if j in cooperative else 1.0 for j in chosen]
        return [*self._neighbour_ids, *chosen], nb + idx.size

    def _check_state(self, x: np.ndarray, x_tr: object, lag_state: object) -> None:
        if not np.all(np.isfinite(x)):
            raise ValueError(f"x_tr (6,) [p, v] and lag_state ({self._nx - 6},) must be finite, got {x_tr!r}, "
                             f"{lag_state!r}")

    def _refresh_live(self) -> None:
        """Take the live numbers of a config replaced live (z_min, the separation's range)."""
        cfg, old = self.config, self._live
        if old is None or (old.info, old.prediction) != (cfg.info, cfg.prediction):
            self._maps.clear()  # the neighbours' path maps depend on both
        self._data.par[4] = cfg.z_min_m
        self._reach2 = (self._d_safe + cfg.separation.range_m) ** 2
        if self._data.has_rows:
            self._data.sep[3] = self._reach2
        self._paths_spec = (self._built.horizon, self._built.sample_s, self._built.discretisation, cfg.info,
                            cfg.prediction, cfg.separation.max_age_s, self._lagged)
        self._live = cfg

    def _result(self, sol: QpSolution, x0: np.ndarray, used: tuple[int, ...]) -> FollowerMpcResult:
        n = self._built.horizon
        n3 = 3 * n
        status = sol.status
        fallback = FollowerFallback.NONE
        slack = 0.0
        if status.usable and math.isfinite(sol.x.sum()):
            plan = np.minimum(np.maximum(sol.x[:n3].reshape(n, 3), self._box_lo), self._box_hi)
            self._last_plan, self._failures = plan, 0
            self._data.last[:] = plan.ravel()
            slack = float(sol.x[n3]) if self._nz > n3 else 0.0
        else:
            self._failures += 1
            if self._last_plan is not None and self._failures < n:
                fallback = FollowerFallback.SHIFTED_PLAN
                plan = self._last_plan[np.minimum(np.arange(n) + self._failures, n - 1)]
            else:
                fallback = FollowerFallback.HOVER
                plan = np.zeros((n, 3))
            log.warning("follower MPC %s after %d iterations (%s): fallback %s", status.value, sol.iterations,
                        self._built.backend.value, fallback.value)
        self._last_x0, self._last_applied = x0, plan
        return FollowerMpcResult(plan[0], plan, status, fallback, sol.iterations, sol.solve_time_s, max(0.0, slack),
                                 used, x0, self._mfull)
