"""The follower's lower-layer attitude MPC (the paper's Problem P4), run onboard each vehicle.

Model (eq. (22)-(23), docs/paper.md, item 3). State ``x = [euler (3), euler rates (3)]``, input the
body torques ``tau`` (3) per stage; explicit Euler with the sample ``Tbar``::

    x+ = [[I, Tbar I], [0, Abar22]] x + [[0], [Tbar B]] tau,     B = diag(1/Ix, 1/Iy, 1/Iz)
    Abar22 = I + Tbar (A22(rates) + G(Omega))

A22 is eq. (8)/(23) with the paper's 1/2 factors (A22 @ rates reproduces the bilinear
terms exactly), scheduled on the measured rates and held over the horizon (LPV). The
gyroscopic term of B21 (``-Jr/Ix`` per errata 3, ``+Jr/Iy``) multiplies the known net
rotor speed Omega of the last applied rotor speeds, so it too is a scheduled entry of
Abar22, not a decision variable. F does not enter (22): its optimum is F_r, so the
thrust is given and only the torques are decided.

Input set U_ro: with F = F_r the squared rotor speeds ``Omega^2 = M^-1 [F_r, tau]`` are
affine in tau, so ``omega_min <= Omega_i <= omega_max`` is four exact linear inequalities
per stage (rows scaled by ``omega_max^2 - omega_min^2``). F_r is first clipped so that
zero torque leaves every rotor at least ``thrust_headroom`` of that range from its limits;
the QP is then always feasible (tau = 0 is admissible) and the clip is reported.

Cost (24): ``Q`` on (angle - reference) at stages 1..N-1 (stage 0 is fixed), ``P`` at stage
N, ``R`` on the torques (u_r's torque part is zero); the yaw error is wrapped to [-pi, pi).
An optional rate weight (not in the paper, zero in its preset) damps the prediction.

Solver. One osqp problem built in the constructor over ``z = [x_1..x_N, tau_0..tau_N-1]``;
each solve updates ``q`` (reference), ``l``/``u`` (initial state, thrust) and ``Ax`` (the
six scheduled entries of each Abar22 block, written through a precomputed index map into
a copy of the constant data), and osqp warm-starts from its previous solution.

Settings, measured in closed loop (the plant of vehicles.plant at 250 Hz, the MPC output
held between samples; settling = within 0.5 deg for good, ovs = overshoot in deg; the
steps are tests in tests/unit/test_attitude_mpc.py):

====================  =================  =================  ====================
preset                10 deg roll/pitch  90 deg yaw turn    worst of the others
====================  =================  =================  ====================
paper, paper model    0.43 s (0.4 ovs)   no (41 deg ovs)    (not run)
paper, rigid body     0.64-0.67 s (1.0)  no (48 deg ovs)    3 rad/s kick: no
default, paper model  0.54 s (0.1 ovs)   2.26 s (1 deg)     (not run)
default, rigid body   0.49 s (0.0)       2.73 s (6 deg)     kick 2.8 s
====================  =================  =================  ====================

- The paper's preset (Tbar = 0.1 s, Nbar = 3, Q = P = I, R = I) works for small roll and
  pitch steps, but its horizon is 0.3 s: with the yaw torque limited to ~0.07 N m by the
  mixer, braking a yaw turn takes longer than the MPC can see, so a 90 deg turn overshoots
  by ~45 deg and does not settle in 4 s; a 3 rad/s rate kick does not settle either, and a
  60 ms rotor lag stretches the 10 deg step to 1.4 s. A 10 Hz held torque is also only
  3x faster than the upper layer's T = 0.3 s, which leaves the cascade little separation.
- The default samples at 40 ms (10 physics steps, 25 Hz) over N = 10 (0.4 s), Q = P = I,
  R = I, plus a small rate weight (0.01, 0.01, 0.05). What matters is the horizon in
  seconds: below ~0.3 s without a rate weight the loop rings or drifts (T = 0.02, N = 8
  did not settle); 20 ms with N = 20 settles no better and costs ~2.5x the solve time.
  The yaw-rate weight removes the yaw overshoot; the roll/pitch rate weight costs 0.07 s
  on the nominal step but settles a 60 ms-lag plant in 0.40 s instead of 0.60 s.
- ``schedule_tol``: Abar22 is re-sent to osqp (which then re-factors its KKT matrix, about
  half of a solve) only when a scheduled entry moved by more than 1e-4 (at T = 40 ms an
  entry moves ~0.014 per rad/s, so ~7 mrad/s of rate change). The closed loops above are
  identical with 0, 1e-4 and 1e-3; the median osqp time halves. The paper preset uses 0.

Not modelled: rotor lag and any torque disturbance (no integral action: a constant
disturbance torque leaves a steady angle offset for the upper layer to absorb).
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from vehicles.attitude_condense import Condenser
from vehicles.dynamics import mixer_matrix
from vehicles.params import QuadParams
from vehicles.qp_backends import QpBackend, QpSettings, QpStatus, make_dense_solver
from vehicles.timebase import DT_S

__all__ = ["AttitudeMpcConfig", "AttitudeMpcStatus", "AttitudeMpcFallback", "AttitudeMpcResult",
           "AttitudeMpc", "PHYSICS_QUANTUM_S"]

log = logging.getLogger(__name__)

PHYSICS_QUANTUM_S = DT_S
"""The MPC sample must be a whole number of these (250 Hz physics steps)."""

Vec3 = tuple[float, float, float]


def _check_vec3(name: str, v: Vec3, *, nonneg: bool = True) -> None:
    if len(v) != 3 or not all(isinstance(c, (int, float)) and math.isfinite(c) for c in v):
        raise ValueError(f"AttitudeMpcConfig.{name} must be 3 finite numbers, got {v!r}")
    if nonneg and min(v) < 0.0:
        raise ValueError(f"AttitudeMpcConfig.{name} must be >= 0, got {v!r}")


@dataclass(frozen=True, slots=True)
class AttitudeMpcConfig:
    """Settings of P4. Weights are diagonals. Defaults: the tuned preset (module docstring)."""

    sample_s: float = 0.04  # Tbar
    horizon: int = 10  # Nbar
    q_angle: Vec3 = (1.0, 1.0, 1.0)  # Q_ro
    p_angle: Vec3 = (1.0, 1.0, 1.0)  # P_ro (terminal)
    r_torque: Vec3 = (1.0, 1.0, 1.0)  # R_ro on (tau_x, tau_y, tau_z), 1/(N m)^2
    q_rate: Vec3 = (0.01, 0.01, 0.05)  # not in the paper: weight on predicted Euler rates
    thrust_headroom: float = 0.03  # fraction of the Omega^2 range kept free for torques
    schedule_tol: float = 1e-4  # re-factor only when an Abar22 entry moves by more than this
    eps_abs: float = 1e-4  # osqp's tolerances (daqp solves to its own 1e-6 primal tolerance)
    eps_rel: float = 1e-4
    max_iter: int = 500
    backend: QpBackend = QpBackend.DAQP  # daqp: the condensed QP (torques only); osqp: the sparse one

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sample_s) and self.sample_s > 0.0):
            raise ValueError(f"AttitudeMpcConfig.sample_s must be > 0, got {self.sample_s!r}")
        steps = self.sample_s / PHYSICS_QUANTUM_S
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            raise ValueError(f"AttitudeMpcConfig.sample_s = {self.sample_s} s is not a whole number "
                             f"of {PHYSICS_QUANTUM_S * 1e3:g} ms physics steps")
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"AttitudeMpcConfig.horizon must be an int >= 1, got {self.horizon!r}")
        for name in ("q_angle", "p_angle", "q_rate"):
            _check_vec3(name, getattr(self, name))
        _check_vec3("r_torque", self.r_torque)
        if min(self.r_torque) <= 0.0:
            raise ValueError(f"AttitudeMpcConfig.r_torque must be > 0, got {self.r_torque!r}")
        if not 0.0 < self.thrust_headroom < 0.5:
            raise ValueError(f"AttitudeMpcConfig.thrust_headroom must be in (0, 0.5), got {self.thrust_headroom!r}")
        if not (math.isfinite(self.schedule_tol) and self.schedule_tol >= 0.0):
            raise ValueError(f"AttitudeMpcConfig.schedule_tol must be >= 0, got {self.schedule_tol!r}")
        if not (self.eps_abs > 0.0 and self.eps_rel >= 0.0):
            raise ValueError("AttitudeMpcConfig: eps_abs must be > 0 and eps_rel >= 0")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"AttitudeMpcConfig.max_iter must be an int >= 1, got {self.max_iter!r}")
        if not isinstance(self.backend, QpBackend):
            raise ValueError(f"AttitudeMpcConfig.backend must be a QpBackend, got {self.backend!r}")

    @classmethod
    def paper(cls) -> AttitudeMpcConfig:
        """Example One's settings: Tbar = 0.1 s, Nbar = 3, Q = P = I3, R = I (no rate weight)."""
        return cls(sample_s=0.1, horizon=3, q_angle=(1.0, 1.0, 1.0), p_angle=(1.0, 1.0, 1.0),
                   r_torque=(1.0, 1.0, 1.0), q_rate=(0.0, 0.0, 0.0), schedule_tol=0.0)

    def hold_steps(self, physics_dt_s: float = PHYSICS_QUANTUM_S) -> int:
        """How many physics steps of ``physics_dt_s`` one MPC sample holds its output."""
        n = self.sample_s / physics_dt_s
        if not (physics_dt_s > 0.0 and abs(n - round(n)) < 1e-9 * max(1.0, n) and round(n) >= 1):
            raise ValueError(f"sample_s = {self.sample_s} s is not a whole number of {physics_dt_s} s steps")
        return int(round(n))


class AttitudeMpcStatus(enum.Enum):
    SOLVED = "solved"
    INACCURATE = "inaccurate"  # osqp's solved-inaccurate: the solution is used
    FAILED = "failed"  # anything else: a fallback is applied


class AttitudeMpcFallback(str, enum.Enum):
    """What was applied instead of a failed solve (a str, so it compares with names)."""

    SHIFTED_PLAN = "shifted-plan"  # the next stage of the last solved plan
    ZERO_TORQUE = "zero-torque"  # no usable plan left: level torque, thrust F_r


class AttitudeMpcResult(NamedTuple):
    """One P4 solve (a named tuple: it is made on every sample, a frozen dataclass costs
    several microseconds to build)."""

    tau_flu_nm: np.ndarray  # torques to apply now (body FLU)
    omega_cmd_rad_s: np.ndarray  # the 4 rotor speeds producing (thrust_n, tau), within limits
    thrust_n: float  # F_r after the headroom clip
    status: AttitudeMpcStatus
    fallback: AttitudeMpcFallback | None
    solve_time_s: float  # the whole solve call by the MPC's timer; without one, the QP back-end's own time
    iterations: int
    thrust_clipped: bool = False  # F_r was moved into the range that leaves torque authority
    qp_time_s: float = math.nan  # the QP back-end's own solve time (setup excluded)


_OK = {1: AttitudeMpcStatus.SOLVED, 2: AttitudeMpcStatus.INACCURATE}  # osqp's OSQP_SOLVED(_INACCURATE)
_Schedule = tuple[float, float, float, float, float, float]  # the off-diagonal entries of Abar22
_QP_OK = {QpStatus.SOLVED: AttitudeMpcStatus.SOLVED, QpStatus.SOLVED_INACCURATE: AttitudeMpcStatus.INACCURATE}
_OFFDIAG = ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))  # scheduled entries of Abar22


def _floats3(name: str, v) -> tuple[float, float, float]:
    """Three finite floats from any 3-sequence, or a ValueError naming the argument."""
    try:
        a, b, c = v
        a, b, c = float(a), float(b), float(c)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"AttitudeMpc.solve: {name} must be 3 finite numbers, got {v!r}") from exc
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        raise ValueError(f"AttitudeMpc.solve: {name} must be 3 finite numbers, got {v!r}")
    return a, b, c


class AttitudeMpc:
    """P4 for one vehicle: build once, then ``solve`` every ``config.sample_s``."""

    _CHECK_EVERY = 5  # osqp termination check period (its default 25 wastes iterations here)

    def __init__(self, params: QuadParams, config: AttitudeMpcConfig = AttitudeMpcConfig(), *,
                 timer: Callable[[], float] | None = None) -> None:
        """``timer`` (e.g. ``time.perf_counter``) times each whole solve call for the result's
        ``solve_time_s``; without one that is the QP back-end's own time."""
        self.params = params
        self.config = config
        self._timer = timer
        n, t = config.horizon, config.sample_s
        self._n = n
        nxs = 6 * n  # z = [x_1 .. x_N (6 each), tau_0 .. tau_N-1 (3 each)]
        self._u0 = nxs
        ix, iy, iz, jr = params.ix_kg_m2, params.iy_kg_m2, params.iz_kg_m2, params.jr_kg_m2
        # offdiag(Abar22) = T * (a_i * rate + g_i * Omega), eq. (23) plus the gyro term.
        self._a = (t * (iy - iz) / (2 * ix), t * (iz - ix) / (2 * iy), t * (ix - iy) / (2 * iz))
        self._g = (-t * jr / ix, t * jr / iy)

        # Cost: constant diagonal P; q = -diag * reference on the angle entries.
        diag = np.zeros(9 * n)
        for h in range(1, n + 1):
            r = 6 * (h - 1)
            diag[r:r + 3] = config.p_angle if h == n else config.q_angle
            diag[r + 3:r + 6] = config.q_rate
        diag[nxs:] = np.tile(config.r_torque, n)
        self._q = np.zeros(9 * n)
        self._q_angles = self._q[:nxs].reshape(n, 6)[:, :3]  # a view: written in place
        self._q_weight = -diag[:nxs].reshape(n, 6)[:, :3].copy()

        # Constraints: dynamics (6N equalities), then the rotor limits (4N rows).
        minv = np.linalg.inv(mixer_matrix(params))
        lo2, hi2 = params.omega_min_rad_s**2, params.omega_max_rad_s**2
        span = hi2 - lo2
        self._m0 = np.tile(minv[:, 0] / span, n)  # Omega^2 / span per newton of thrust
        self._m0_stage, self._minv_tau = minv[:, 0].copy(), minv[:, 1:].copy()  # Omega^2 = M^-1 [F, tau]
        self._mixer_rows = tuple((m0, *row) for m0, row in zip(self._m0_stage.tolist(), self._minv_tau.tolist()))
        self._lo2, self._hi2 = lo2, hi2
        self._lo2s, self._hi2s = lo2 / span, hi2 / span
        room = config.thrust_headroom * span
        self._f_lo = 4.0 * params.b_thrust * (lo2 + room)
        self._f_hi = 4.0 * params.b_thrust * (hi2 - room)
        bd = np.diag([t / ix, t / iy, t / iz])
        dense = np.zeros((10 * n, 9 * n))
        for h in range(n):  # rows 6h..6h+5: x_{h+1} - Ad x_h - Bd tau_h = 0
            r, cu = 6 * h, nxs + 3 * h
            dense[r:r + 6, r:r + 6] = np.eye(6)
            if h >= 1:
                c = r - 6
                dense[r:r + 3, c:c + 3] = -np.eye(3)
                dense[r:r + 3, c + 3:c + 6] = -t * np.eye(3)
                dense[r + 3:r + 6, c + 3:c + 6] = -np.eye(3)
                for i, j in _OFFDIAG:
                    dense[r + 3 + i, c + 3 + j] = 1.0  # sentinel: keeps the entry in the pattern
            dense[r + 3:r + 6, cu:cu + 3] = -bd
            dense[nxs + 4 * h:nxs + 4 * h + 4, cu:cu + 3] = minv[:, 1:] / span
        self._l = np.zeros(10 * n)
        self._u = np.zeros(10 * n)
        self._l_rot, self._u_rot = self._l[nxs:], self._u[nxs:]  # views
        self._thrust = math.nan
        self._sched = (0.0,) * 6  # the scheduled entries now in the solver

        self._plan: np.ndarray | None = None  # last solved torque plan, (N, 3)
        self._plan_age = 0
        if config.backend is QpBackend.DAQP:
            self._setup_condensed(diag, dense[nxs:, nxs:], bd)
            return
        self._setup_sparse(diag, dense)

    def _setup_sparse(self, diag: np.ndarray, dense: np.ndarray) -> None:
        """The sparse QP over [x_1..x_N, tau] for osqp (imported here: the default, daqp, needs neither
        osqp nor scipy.sparse)."""
        import osqp
        import scipy.sparse as sp

        n, config = self._n, self.config
        nz = np.flatnonzero(diag)
        p_mat = sp.csc_matrix((diag[nz], (nz, nz)), shape=(9 * n, 9 * n))
        a_mat = sp.csc_matrix(dense)
        a_mat.sort_indices()
        pos = {}
        for col in range(a_mat.shape[1]):
            for k in range(a_mat.indptr[col], a_mat.indptr[col + 1]):
                pos[(int(a_mat.indices[k]), col)] = k
        self._ax_idx = np.array([[pos[(6 * h + 3 + i, 6 * (h - 1) + 3 + j)] for i, j in _OFFDIAG]
                                 for h in range(1, n)], dtype=np.int64).reshape(-1, 6)
        self._ax = a_mat.data.copy()
        self._ax[self._ax_idx] = 0.0
        self._solver = osqp.OSQP()
        self._solver.setup(p_mat, self._q, a_mat, self._l, self._u, eps_abs=config.eps_abs,
                           eps_rel=config.eps_rel, max_iter=config.max_iter, warm_starting=True,
                           polishing=False, check_termination=self._CHECK_EVERY, verbose=False)
        self._solver.update(Ax=self._ax)

    # --- the condensed QP (daqp): decision tau_0..tau_N-1 only --------------------------------
    def _setup_condensed(self, diag: np.ndarray, a_rot: np.ndarray, bd: np.ndarray) -> None:
        """x_h = Phi_h x_0 + Gamma_h tau; H = Gamma' W Gamma + R, rebuilt when the schedule moves
        (:mod:`vehicles.attitude_condense`)."""
        n = self._n
        bmat = np.zeros((6, 3))
        bmat[3:] = bd
        amat = np.eye(6)
        amat[0:3, 3:6] = self.config.sample_s * np.eye(3)
        self._condenser = Condenser(amat, bmat, diag[:6 * n], diag[6 * n:], n)
        self._condenser((0.0,) * 6)
        self._g_lin = self._condenser.g  # f = G [x0, ref] (a view of the condenser's output)
        self._bounds_sent = math.nan  # the thrust whose rotor bounds the solver has
        self._f = np.zeros(3 * n)
        self._xr = np.zeros(9)  # [x0, ref] of the last solve
        big = np.full(3 * n, 1e30)
        self._solver = make_dense_solver(QpBackend.DAQP, self._condenser.h, np.zeros(3 * n), a_rot, -big, big,
                                         self._l[6 * n:], self._u[6 * n:], QpSettings(max_iter=self.config.max_iter))
        # The rotor rows' bounds are written straight into the back-end's arrays (solve sends them).
        self._l_rot, self._u_rot = self._solver.row_lower, self._solver.row_upper

    def reset(self) -> None:
        """Forget the warm start and the fallback plan (e.g. on disarm)."""
        self._cold_start()
        self._plan = None
        self._plan_age = 0

    def _cold_start(self) -> None:
        if self.config.backend is QpBackend.DAQP:
            self._solver.cold_start()
        else:
            self._solver.warm_start(x=np.zeros(9 * self._n), y=np.zeros(10 * self._n))

    def solve(self, euler_rad, rates_rad_s, euler_ref_rad, thrust_ref_n: float,
              omega_net_rad_s: float) -> AttitudeMpcResult:
        """One P4 step from the measured attitude and Euler-angle rates.

        ``omega_net_rad_s`` is eq. (3) of the last applied rotor speeds. Returns the torques
        and the rotor speeds to hold until the next sample. Raises ValueError on non-finite
        input (and then changes nothing).
        """
        t_start = self._timer() if self._timer is not None else 0.0
        try:
            # (an array's tolist() gives Python floats at once: unpacking it makes numpy scalars)
            phi, theta, psi = euler_rad.tolist() if type(euler_rad) is np.ndarray else euler_rad
            wp, wq, wr = rates_rad_s.tolist() if type(rates_rad_s) is np.ndarray else rates_rad_s
            ref_r, ref_p, ref_y = euler_ref_rad.tolist() if type(euler_ref_rad) is np.ndarray else euler_ref_rad
            phi, theta, psi, wp, wq, wr = float(phi), float(theta), float(psi), float(wp), float(wq), float(wr)
            ref_r, ref_p, ref_y = float(ref_r), float(ref_p), float(ref_y)
            f_ref, om = float(thrust_ref_n), float(omega_net_rad_s)
        except (TypeError, ValueError):
            self._check_input(euler_rad, rates_rad_s, euler_ref_rad, thrust_ref_n, omega_net_rad_s)
            raise
        if not math.isfinite(phi + theta + psi + wp + wq + wr + ref_r + ref_p + ref_y + f_ref + om):
            self._check_input(euler_rad, rates_rad_s, euler_ref_rad, thrust_ref_n, omega_net_rad_s)
        thrust = min(max(f_ref, self._f_lo), self._f_hi)
        if thrust != self._thrust:
            np.subtract(self._lo2s, self._m0 * thrust, out=self._l_rot)
            np.subtract(self._hi2s, self._m0 * thrust, out=self._u_rot)
            self._thrust = thrust
        # Yaw error wrapped to [-pi, pi): move the yaw reference next to the current yaw.
        ref_y = psi + (ref_y - psi + math.pi) % (2.0 * math.pi) - math.pi
        a, g, t = self._a, self._g, self.config.sample_s
        o = (a[0] * wr + g[0] * om, a[0] * wq, a[1] * wr + g[1] * om, a[1] * wp, a[2] * wq, a[2] * wp)
        sc, tol = self._sched, self.config.schedule_tol
        moved = (abs(o[0] - sc[0]) > tol or abs(o[1] - sc[1]) > tol or abs(o[2] - sc[2]) > tol
                 or abs(o[3] - sc[3]) > tol or abs(o[4] - sc[4]) > tol or abs(o[5] - sc[5]) > tol)
        if self.config.backend is QpBackend.DAQP:
            return self._solve_condensed((phi, theta, psi, wp, wq, wr, ref_r, ref_p, ref_y), o, moved, thrust,
                                         f_ref, t_start)
        np.multiply(self._q_weight, (ref_r, ref_p, ref_y), out=self._q_angles)
        x1 = (phi + t * wp, theta + t * wq, psi + t * wr,  # Ad x_0: the stage-0 equality
              wp + o[0] * wq + o[1] * wr, wq + o[2] * wp + o[3] * wr, wr + o[4] * wp + o[5] * wq)
        self._l[:6] = x1
        self._u[:6] = x1
        s = self._solver
        if moved:
            self._ax[self._ax_idx] = (-o[0], -o[1], -o[2], -o[3], -o[4], -o[5])
            self._sched = o
            s.update(q=self._q, l=self._l, u=self._u, Ax=self._ax)
        else:  # the model is unchanged within tol: no refactorisation
            s.update(q=self._q, l=self._l, u=self._u)
        res = s.solve(raise_error=False)
        info = res.info
        status = _OK.get(info.status_val, AttitudeMpcStatus.FAILED)
        plan = res.x[self._u0:].reshape(self._n, 3) if status is not AttitudeMpcStatus.FAILED else None
        return self._finish(plan, status, thrust, f_ref, float(info.run_time), int(info.iter), str(info.status),
                            t_start)

    @staticmethod
    def _check_input(euler_rad, rates_rad_s, euler_ref_rad, thrust_ref_n, omega_net_rad_s) -> None:
        """Raise the ValueError that names the bad argument (no error: all are finite)."""
        for name, v in (("euler_rad", euler_rad), ("rates_rad_s", rates_rad_s), ("euler_ref_rad", euler_ref_rad)):
            _floats3(name, v)
        try:
            f_ref, om = float(thrust_ref_n), float(omega_net_rad_s)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"AttitudeMpc.solve: thrust_ref_n ({thrust_ref_n!r}) and "
                             f"omega_net_rad_s ({omega_net_rad_s!r}) must be finite numbers") from exc
        if not (math.isfinite(f_ref) and math.isfinite(om)):
            raise ValueError(f"AttitudeMpc.solve: thrust_ref_n ({thrust_ref_n!r}) and "
                             f"omega_net_rad_s ({omega_net_rad_s!r}) must be finite")

    def _solve_condensed(self, xr: tuple[float, ...], o: _Schedule, moved: bool, thrust: float, f_ref: float,
                         t_start: float) -> AttitudeMpcResult:
        solver = self._solver
        if moved:
            self._condenser(o)
            self._sched = o
            solver.update(h=self._condenser.h)
        # Gamma' W (Phi x0 - ref): np.dot on a preallocated vector is the same BLAS gemv as
        # matmul of the tuple, without the ufunc's dispatch and the tuple's conversion.
        self._xr[:] = xr
        np.dot(self._g_lin, self._xr, out=self._f)
        if self._bounds_sent != self._thrust:
            solver.update_rows(self._f)  # the rotor rows' bounds are the back-end's own arrays
            self._bounds_sent = self._thrust
        else:
            solver.update_q(self._f)
        sol = solver.solve()
        if sol.status is QpStatus.SOLVED:  # the common case, in short
            x = sol.x
            z = x.tolist()  # the sum of Python floats: finite as x.sum() is, without numpy's dispatch
            if math.isfinite(sum(z)):
                self._plan, self._plan_age = x.reshape(self._n, 3), 0  # a fresh array from the solver
                tau = x[:3].copy()
                t0, t1, t2 = z[0], z[1], z[2]
                # The inverse mixer on floats (as _finish does on arrays), its 4 rows written out:
                # a list comprehension's frame costs more than the arithmetic.
                lo2, hi2, sqrt = self._lo2, self._hi2, math.sqrt
                (m0, a0, b0, c0), (m1, a1, b1, c1), (m2, a2, b2, c2), (m3, a3, b3, c3) = self._mixer_rows
                omega = np.array((sqrt(min(max(m0 * thrust + (a0 * t0 + b0 * t1 + c0 * t2), lo2), hi2)),
                                  sqrt(min(max(m1 * thrust + (a1 * t0 + b1 * t1 + c1 * t2), lo2), hi2)),
                                  sqrt(min(max(m2 * thrust + (a2 * t0 + b2 * t1 + c2 * t2), lo2), hi2)),
                                  sqrt(min(max(m3 * thrust + (a3 * t0 + b3 * t1 + c3 * t2), lo2), hi2))))
                wall = self._timer() - t_start if self._timer is not None else sol.solve_time_s
                return AttitudeMpcResult(tau, omega, thrust, AttitudeMpcStatus.SOLVED, None, wall, sol.iterations,
                                         thrust != f_ref, sol.solve_time_s)
        status = _QP_OK.get(sol.status, AttitudeMpcStatus.FAILED)
        plan = sol.x.reshape(self._n, 3) if status is not AttitudeMpcStatus.FAILED else None
        return self._finish(plan, status, thrust, f_ref, sol.solve_time_s, sol.iterations, sol.status.value, t_start)

    def _finish(self, plan: np.ndarray | None, status: AttitudeMpcStatus, thrust: float, f_ref: float,
                qp_time_s: float, iterations: int, why: str, t_start: float) -> AttitudeMpcResult:
        """The torques to apply: the plan's first, or a named fallback (the shifted plan, zero torque)."""
        fallback = None
        if plan is not None and math.isfinite(float(plan.sum())):
            self._plan, self._plan_age = plan, 0  # a fresh array from the solver
            tau = plan[0]
        else:
            status = AttitudeMpcStatus.FAILED
            self._plan_age += 1
            if self._plan is not None and self._plan_age < self._n:
                tau, fallback = self._plan[self._plan_age], AttitudeMpcFallback.SHIFTED_PLAN
            else:
                tau, fallback = np.zeros(3), AttitudeMpcFallback.ZERO_TORQUE
            log.debug("P4 failed (%s: %s); applying %s", self.config.backend.value, why, fallback.value)
            self._cold_start()
        # The inverse mixer (vehicles.dynamics.rotor_speeds_from_wrench) in two products: the QP's
        # rotor rows keep Omega^2 inside the limits up to its tolerance, the clip does the rest.
        sq = self._m0_stage * thrust + self._minv_tau @ tau
        omega = np.sqrt(np.minimum(np.maximum(sq, self._lo2), self._hi2))
        wall = self._timer() - t_start if self._timer is not None else qp_time_s
        return AttitudeMpcResult(tau.copy(), omega, thrust, status, fallback, wall, iterations, thrust != f_ref,
                                 qp_time_s)
