"""P4's condensing as one compiled function of the scheduled entries of Abar22.

:meth:`AttitudeMpc <vehicles.attitude_mpc.AttitudeMpc>` (daqp back-end) decides the torques
only: ``x_h = Phi_h x_0 + Gamma_h tau`` with ``Phi_h = A^h`` and Gamma's blocks ``A^k B``,
where A holds the six scheduled entries ``o`` (the measured rates and rotor speeds). When
``o`` moves, the Hessian ``H = Gamma' W Gamma + R`` and the linear map ``G`` (``f = G [x0,
ref]``) are rebuilt; here that is one call of a casadi function compiled to C
(:mod:`vehicles.compiled`) on fixed buffers instead of a few dozen numpy operations.
"""

from __future__ import annotations

import casadi as cs
import numpy as np

from vehicles.compiled import BufferCall, compiled_cached

__all__ = ["Condenser"]


def _function(a0: np.ndarray, bmat: np.ndarray, w_state: np.ndarray, r_diag: np.ndarray, n: int,
              name: str) -> cs.Function:
    o = cs.SX.sym("o", 6)
    a = cs.SX(cs.DM(a0))
    a[3, 4], a[3, 5], a[4, 3], a[4, 5], a[5, 3], a[5, 4] = o[0], o[1], o[2], o[3], o[4], o[5]
    b = cs.DM(bmat)
    powers = [cs.SX.eye(6)]
    for _ in range(n):
        powers.append(cs.mtimes(a, powers[-1]))
    ms = [cs.mtimes(powers[k], b) for k in range(n)]  # A^k B
    zero = cs.SX.zeros(6, 3)
    gamma = cs.vertcat(*[cs.horzcat(*[ms[h - m] if m <= h else zero for m in range(n)]) for h in range(n)])
    wg = cs.mtimes(cs.diag(cs.DM(w_state)), gamma)
    h_mat = cs.mtimes(gamma.T, wg) + cs.diag(cs.DM(r_diag))
    e_angle = cs.DM(np.tile(np.vstack([np.eye(3), np.zeros((3, 3))]), (n, 1)))
    g_lin = cs.horzcat(cs.mtimes(wg.T, cs.vertcat(*powers[1:])), -cs.mtimes(wg.T, e_angle))
    return cs.Function(name, [o], [h_mat, g_lin.T], ["o"], ["h", "g_t"])  # G' column-major = G row-major


class Condenser:
    """``H`` (3N x 3N) and ``G`` (3N x 9) for a schedule ``o``, written into fixed arrays."""

    def __init__(self, a0: np.ndarray, bmat: np.ndarray, w_state: np.ndarray, r_diag: np.ndarray, n: int) -> None:
        name = f"p4_condense_n{n}"
        spec = (a0.tolist(), bmat.tolist(), w_state.tolist(), r_diag.tolist(), n)
        fn, self.compiled = compiled_cached(name, spec, lambda: _function(a0, bmat, w_state, r_diag, n, name),
                                            packages=("vehicles",))
        self._call = BufferCall(fn)
        self._o = self._call.args[0]
        h, g = self._call.res
        # casadi's buffers are column-major: H (symmetric up to rounding) is read transposed,
        # G is computed transposed so that it reads as a C-ordered (3N, 9) array.
        self.h = h.reshape(3 * n, 3 * n).T
        self.g = g.reshape(3 * n, 9)

    def __call__(self, o: tuple[float, ...]) -> None:
        self._o[:] = o
        self._call.trigger()
