"""The leader's prediction model in casadi, and the compiled functions the MPC calls.

The equations are NOT re-typed here: :func:`vehicles.dynamics.paper_derivative` is called
with a casadi math namespace (:data:`CASADI_OPS`) and discretised with
:func:`vehicles.integrators.rk4_step` (or ``euler_step``, kept only to reproduce the
paper's eq. (10) and show that it does not settle at T = 0.3 s; ERRATA, "Discretisation").

Evaluation speed matters (the leader's target is a sub-millisecond solve), so the functions
the real-time loop calls every sample can be turned into C with ``Function.generate``,
compiled once with the system C compiler into a cache directory keyed by the source's hash,
and loaded back with ``casadi.external``. When no compiler is found, or compiling fails, the
casadi virtual machine is used instead (same results, slower) and a warning is logged.
"""

from __future__ import annotations

import enum
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from types import SimpleNamespace

import casadi as cs
import numpy as np

from vehicles.dynamics import paper_derivative
from vehicles.integrators import euler_step, rk4_step
from vehicles.params import QuadParams

__all__ = [
    "CASADI_OPS", "NX", "NU", "NY", "Discretisation", "discrete_step_function",
    "compile_functions", "default_cache_dir", "shooting_functions", "BufferedCall",
    "multiple_shooting_nlp",
]

_log = logging.getLogger(__name__)

NX, NU, NY = 12, 4, 6  # paper state, rotor speeds, y = [p, euler]

CASADI_OPS = SimpleNamespace(sin=cs.sin, cos=cs.cos, stack=lambda xs: cs.vertcat(*xs))
"""The math namespace that makes ``paper_derivative`` build casadi expressions."""


class Discretisation(enum.Enum):
    """How the continuous model (1)-(4) is turned into the prediction map of eq. (9)."""

    RK4 = "rk4"  # classical Runge-Kutta 4, ``substeps`` per sample (the default; Remark 2)
    EULER = "euler"  # explicit Euler as in eq. (10): for comparison only (does not settle)


def discrete_step_function(params: QuadParams, sample_s: float, substeps: int,
                           discretisation: Discretisation, sym=cs.SX) -> cs.Function:
    """``F(x, u) -> x_next``: the sample-to-sample map with u held over the sample."""
    if sample_s <= 0.0 or substeps < 1:
        raise ValueError(f"need sample_s > 0 and substeps >= 1, got {sample_s}, {substeps}")
    x = sym.sym("x", NX)
    u = sym.sym("u", NU)

    def f(xx, uu):
        return paper_derivative(xx, uu, params, CASADI_OPS)

    step = rk4_step if discretisation is Discretisation.RK4 else euler_step
    h = sample_s / substeps
    xn = x
    for _ in range(substeps):
        xn = step(f, xn, u, h)
    return cs.Function("F", [x, u], [xn], ["x", "u"], ["x_next"])


def default_cache_dir() -> str:
    """Where compiled model functions are kept between runs (per user, in the temp dir)."""
    return os.path.join(tempfile.gettempdir(), f"mavswarm-casadi-{os.getuid()}")


def _compile(fn: cs.Function, cache_dir: str, cc: str) -> cs.Function:
    """C-generate ``fn``, compile it (once per source hash) and load it as an external."""
    os.makedirs(cache_dir, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
        c_name = f"{fn.name()}.c"
        cg = cs.CodeGenerator(c_name, {"with_header": False})
        cg.add(fn)
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            cg.generate()
        finally:
            os.chdir(cwd)
        src_path = os.path.join(tmp, c_name)
        with open(src_path, "rb") as fh:
            digest = hashlib.sha256(fh.read()).hexdigest()[:16]
        so_path = os.path.join(cache_dir, f"{fn.name()}_{digest}.so")
        if not os.path.exists(so_path):
            tmp_so = os.path.join(tmp, "out.so")
            subprocess.run([cc, "-O2", "-fPIC", "-shared", src_path, "-o", tmp_so, "-lm"],
                           check=True, capture_output=True, timeout=300)
            os.replace(tmp_so, so_path)  # atomic: concurrent builders never see half a file
            _log.info("compiled %s into %s", fn.name(), so_path)
    return cs.external(fn.name(), so_path)


def compile_functions(fns: list[cs.Function], *, enabled: bool = True,
                      cache_dir: str | None = None) -> tuple[list[cs.Function], bool]:
    """Compiled versions of ``fns`` (or the originals, if compiling is off or impossible).

    Returns the functions and whether they are compiled.
    """
    if not enabled:
        return fns, False
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        _log.warning("no C compiler found: the leader MPC uses the casadi VM (slower)")
        return fns, False
    try:
        return [_compile(f, cache_dir or default_cache_dir(), cc) for f in fns], True
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        _log.warning("compiling the leader model failed (%s): using the casadi VM", exc)
        return fns, False


def shooting_functions(F: cs.Function, horizon: int, q_diag, p_diag, r_diag,
                       u_e: float) -> tuple[cs.Function, cs.Function]:
    """Single-shooting functions of the plan ``U`` (rotor speeds, stage-major, 4N long).

    ``lin(x0, U, Yr) -> (ry, Jy, X, Jz)``: weighted output residuals
    ``ry = [sqrt(Q)(y_1 - yr_1); ...; sqrt(P)(y_N - yr_N)]`` and their Jacobian in U
    (dense, 6N x 4N), the predicted states ``X`` ((N+1) x 12, row-major flattened) and the
    Jacobian of the predicted heights z_1..z_N (N x 4N). This is all a Gauss-Newton
    (RTI/SQP) step needs: the input term of eq. (12) is linear in U and added outside.

    ``rollout(x0, U, Yr) -> (X, cost)``: the prediction and the full cost (12) of a plan.
    ``Yr`` is the reference (N+1) x 6 row-major flattened, ``y = [p, euler]``.
    """
    sq = [cs.DM([float(v) ** 0.5 for v in w]) for w in (q_diag, p_diag)]
    x0 = cs.SX.sym("x0", NX)
    U = cs.SX.sym("U", NU * horizon)
    Yr = cs.SX.sym("Yr", NY * (horizon + 1))
    x = x0
    xs, res, zs = [x0], [], []
    for k in range(horizon):
        x = F(x, U[NU * k:NU * (k + 1)])
        xs.append(x)
        zs.append(x[2])
        w = sq[1] if k == horizon - 1 else sq[0]
        res.append(w * (x[:NY] - Yr[NY * (k + 1):NY * (k + 2)]))
    ry = cs.vertcat(*res)
    z = cs.vertcat(*zs)
    X = cs.vertcat(*xs)
    lin = cs.Function("leader_lin", [x0, U, Yr],
                      [ry, cs.densify(cs.jacobian(ry, U)), X, cs.densify(cs.jacobian(z, U))],
                      ["x0", "U", "Yr"], ["ry", "Jy", "X", "Jz"])
    e0 = sq[0] * (x0[:NY] - Yr[:NY])
    du = cs.DM([float(v) for v in r_diag] * horizon) * (U - u_e) ** 2
    cost = cs.sumsqr(e0) + cs.sumsqr(ry) + cs.sum1(du)
    rollout = cs.Function("leader_rollout", [x0, U, Yr], [X, cost], ["x0", "U", "Yr"], ["X", "cost"])
    return lin, rollout


class BufferedCall:
    """A casadi Function called through its buffer interface on fixed numpy arrays.

    ``Function.__call__`` converts every argument and result to ``DM`` and costs ~100 us
    per call here; the buffer interface reads and writes numpy memory in place (~1 us of
    overhead), which is what keeps the real-time iteration under a millisecond.
    """

    def __init__(self, fn: cs.Function) -> None:
        self._buf, self._trigger = fn.buffer()
        self.args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self, *args) -> list:
        for dst, src in zip(self.args, args):
            dst[:] = src.reshape(-1)
        self._trigger()
        return self.res


def multiple_shooting_nlp(F: cs.Function, horizon: int, q_diag, p_diag, r_diag,
                          u_e: float) -> dict:
    """Problem P1 as a multiple-shooting NLP for casadi's ``nlpsol`` (ipopt, fatrop).

    Variables are stage-interleaved ``w = [x_0, u_0, x_1, u_1, ..., x_N]`` and the
    constraints stage-ordered ``[x_0 - x0; x_1 - F(x_0, u_0); ...]``: the layout fatrop's
    automatic structure detection needs (and harmless for ipopt). Parameters
    ``p = [x0 (12); Yr ((N+1) x 6 row-major)]``.
    """
    Q, P = cs.diag(cs.DM(list(q_diag))), cs.diag(cs.DM(list(p_diag)))
    R = cs.diag(cs.DM(list(r_diag)))
    x0p = cs.SX.sym("x0", NX)
    Yr = cs.SX.sym("Yr", NY * (horizon + 1))
    xs = [cs.SX.sym(f"x{k}", NX) for k in range(horizon + 1)]
    us = [cs.SX.sym(f"u{k}", NU) for k in range(horizon)]
    w, g, J = [], [xs[0] - x0p], 0
    for k in range(horizon):
        e = xs[k][:NY] - Yr[NY * k:NY * (k + 1)]
        du = us[k] - u_e
        J += cs.bilin(Q, e, e) + cs.bilin(R, du, du)
        w += [xs[k], us[k]]
        g.append(xs[k + 1] - F(xs[k], us[k]))
    e = xs[horizon][:NY] - Yr[NY * horizon:]
    J += cs.bilin(P, e, e)
    w.append(xs[horizon])
    return {"x": cs.vertcat(*w), "p": cs.vertcat(x0p, Yr), "f": J, "g": cs.vertcat(*g)}
