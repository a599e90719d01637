"""P1's settings and outcome names, apart from the solver code so that
:mod:`gcs.control.leader_nmpc` and :mod:`gcs.control.leader_backends` both import them
(and not each other)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from gcs.control.casadi_model import NU, NY, Discretisation

__all__ = ["LeaderScheme", "LeaderMpcStatus", "Fallback", "LeaderMpcConfig"]


class LeaderScheme(enum.Enum):
    """How P1 is solved each sample (see :mod:`gcs.control.leader_nmpc`)."""

    RTI_DAQP = "rti-daqp"  # one Gauss-Newton QP per sample (daqp, dense active set), compiled Jacobians
    SQP_DAQP = "sqp-daqp"  # Gauss-Newton SQP to convergence (daqp)
    RTI_OSQP = "rti-osqp"  # one Gauss-Newton QP per sample (osqp, sparse ADMM)
    SQP_OSQP = "sqp-osqp"  # Gauss-Newton SQP to convergence (osqp)
    IPOPT = "ipopt"  # casadi nlpsol ipopt, multiple shooting
    FATROP = "fatrop"  # casadi nlpsol fatrop, multiple shooting, structure detected

    @property
    def gauss_newton(self) -> bool:
        """Solved by the condensed Gauss-Newton QP (else by a casadi nlpsol)."""
        return self in (LeaderScheme.RTI_DAQP, LeaderScheme.SQP_DAQP, LeaderScheme.RTI_OSQP,
                        LeaderScheme.SQP_OSQP)

    @property
    def rti(self) -> bool:
        """One Gauss-Newton iteration per sample (real-time iteration)."""
        return self in (LeaderScheme.RTI_DAQP, LeaderScheme.RTI_OSQP)

    @property
    def osqp(self) -> bool:
        """The Gauss-Newton QP goes to osqp (else daqp)."""
        return self in (LeaderScheme.RTI_OSQP, LeaderScheme.SQP_OSQP)


class LeaderMpcStatus(enum.Enum):
    SOLVED = "solved"  # converged (SQP, NLP) or the RTI step's QP solved
    NOT_CONVERGED = "not-converged"  # SQP stopped at max_iter; every QP solved, iterate used
    FAILED = "failed"  # the solver gave up or returned garbage: a fallback was applied
    INFEASIBLE = "infeasible"  # the solver proved the problem infeasible: a fallback was applied


class Fallback(enum.Enum):
    SHIFTED_PLAN = "shifted-plan"  # the previous plan shifted by one sample (last input repeated)
    HOVER = "hover"  # u_e on all rotors (no previous plan, or it ran out)


def _diag(n: int, v: float) -> tuple[float, ...]:
    return (v,) * n


@dataclass(frozen=True)
class LeaderMpcConfig:
    """Settings of P1. Defaults are Example One of the paper (with the errata)."""

    sample_s: float = 0.3  # T
    horizon: int = 10  # N
    scheme: LeaderScheme = LeaderScheme.RTI_DAQP
    discretisation: Discretisation = Discretisation.RK4
    rk4_substeps: int = 1  # integration steps per sample (RK4 or Euler)
    q_diag: tuple[float, ...] = field(default_factory=lambda: _diag(NY, 1.0))  # Q_l on [p, euler]
    p_diag: tuple[float, ...] = field(default_factory=lambda: _diag(NY, 1.0))  # P_l (terminal)
    r_diag: tuple[float, ...] = field(default_factory=lambda: _diag(NU, 1e-5))  # R_l on u - u_e
    z_min_m: float = 0.0  # X_l: predicted height >= z_min_m
    tilt_max_rad: float = math.radians(25.0)  # predicted |roll|, |pitch| <= this (and <= what holds the weight)
    # Gauss-Newton schemes: exact penalty per metre of the largest height violation below
    # z_min_m (and per radian of the largest tilt beyond tilt_max_rad)
    z_slack_l1: float = 1e3
    z_slack_l2: float = 1e2  # ... plus a small quadratic term (keeps the QP strictly convex)
    step_reg: float = 1e-4  # Levenberg-Marquardt damping on the Gauss-Newton step, per (rad/s)^2
    line_search_steps: int = 8  # Gauss-Newton schemes: step halvings on the merit (0: always full steps)
    reinit_ratio: float = 2.0  # restart cold when the shifted plan's merit exceeds this x hover's
    max_iter: int = 100  # SQP / NLP iterations (RTI does one, except when cold); 0 forces a failure (tests)
    sqp_tol_rad_s: float = 1e-2  # SQP_OSQP stops when max |du| falls below this
    qp_eps: float = 1e-4  # osqp eps_abs = eps_rel
    qp_max_iter: int = 4000  # osqp iterations per QP
    nlp_tol: float = 1e-6  # ipopt / fatrop tolerance
    compile_c: bool = True  # C-generate + compile the Gauss-Newton schemes' functions (falls back to the VM)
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
        if not (math.isfinite(self.tilt_max_rad) and 0.0 < self.tilt_max_rad < math.pi / 2):
            raise ValueError(f"LeaderMpcConfig.tilt_max_rad must be in (0, pi/2), got {self.tilt_max_rad}")
        if not math.isfinite(self.z_min_m):
            raise ValueError(f"LeaderMpcConfig.z_min_m must be finite, got {self.z_min_m}")
