"""P2/P3's per-step QP data as one compiled function: the cost's linear term, the bounds and
the separation rows, from the measured state and the other vehicles' assumed paths.

:class:`FollowerMpc <gcs.control.follower_mpc.FollowerMpc>` builds its condensed QP once;
what changes every step is computed here in one call of a casadi function compiled to C
(:mod:`vehicles.compiled`) on fixed numpy buffers:

- inputs: ``x0`` (the follower's state), ``paths`` (``slots`` rows, each a vehicle's
  assumed positions at h = 0..N, stage-major: the neighbours first, then other vehicles
  to keep d_safe from), ``weights`` (per slot: 1/n for each of the n cost neighbours, 0 for
  a vehicle that is only avoided), ``last`` (the last solved plan, zeros before the first),
  ``par`` = [mean offset d (3), n, z_min, slots in use]; with separation rows also
  ``share`` (per slot, its part of the separation), ``sep`` = [d_safe, cos, sin of
  keep-right, (d_safe + range)^2, the first slot the choice looks at (0, or past the cost
  neighbours' slots when their paths to keep from are given again, after them)] and
  ``su_t`` (Su, C-ordered: set once);
- outputs: ``q`` (the linear term, with the slack's price), ``lower``/``upper`` (the rows:
  z(h) | v(h) | separation), ``p_lin`` (the follower's positions under its previous plan
  shifted, h = 0..N, from the measured state), ``p_free`` (its positions with U = 0,
  h = 1..N), ``d2`` (per slot, the smallest squared distance between p_lin and that path
  over h = 1..N), ``finite`` (a sum of x0, q and the bounds: finite iff they all are); with
  separation rows also ``block`` (A's separation rows with the slack's column, C-ordered),
  ``pick`` (the slots of the K nearest slots in use within reach from ``sep[4]`` on,
  nearest first, ties to the lower slot) and ``used`` (how many: the rows of the others are empty).

The formulas are those of ``docs/follower-control.md`` (the relaxed z and X_tr bounds) and
:mod:`gcs.control.separation` (the linearisation path, the rows), written once in casadi.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as cs
import numpy as np

from gcs.control.separation import vehicle_rows_function
from vehicles.compiled import BufferCall, compiled_cached

__all__ = ["StepMatrices", "StepData", "PAR_SIZE", "SEP_SIZE"]

PAR_SIZE = 6  # [d_x, d_y, d_z, n_neighbours, z_min, slots in use]
SEP_SIZE = 5  # [d_safe, cos, sin of keep-right, (d_safe + range)^2, the first slot chosen from]


@dataclass(frozen=True)
class StepMatrices:
    """The constant maps of one follower's QP (``n`` = horizon, ``nx`` = state size).

    ``sx``/``su``: positions h = 1..N from x0 / U (3N x nx, 3N x 3N); ``sv`` velocities;
    ``sz`` heights (N x nx); ``g0 = 2 Su' W`` (the cost's gradient per neighbour);
    ``v_max``, ``dv_min_m``, ``dv_max_m`` (N x 3) and ``dv_max_z`` (N), ``z_of_dv`` (N x N)
    the relaxations of docs/follower-control.md; ``slack_l1`` the separation slack's price
    (None: no separation rows); ``n_sep`` separation rows; ``big`` infinity."""

    sx: np.ndarray
    su: np.ndarray
    sv: np.ndarray
    sz: np.ndarray
    g0: np.ndarray
    v_max: np.ndarray
    dv_min_m: np.ndarray
    dv_max_m: np.ndarray
    dv_max_z: np.ndarray
    z_of_dv: np.ndarray
    z_margin_m: float
    slack_l1: float | None
    n_sep: int
    big: float

    @property
    def horizon(self) -> int:
        return self.sz.shape[0]


def _function(m: StepMatrices, slots: int, name: str) -> cs.Function:
    n, nx = m.horizon, m.sx.shape[1]
    n3 = 3 * n
    x0 = cs.SX.sym("x0", nx)
    paths = cs.SX.sym("paths", n3 + 3, slots)  # column j: slot j (a C-ordered (slots, 3N+3) array)
    weights = cs.SX.sym("weights", slots)
    last = cs.SX.sym("last", n3)
    par = cs.SX.sym("par", PAR_SIZE)
    p_free = cs.mtimes(cs.DM(m.sx), x0)
    v_free = cs.mtimes(cs.DM(m.sv), x0)
    z_free = cs.mtimes(cs.DM(m.sz), x0)
    # The cost's linear term: g (p_free - mean_j p_j(1..N) - d), g = n g0.
    err = p_free - cs.mtimes(paths[3:, :], weights) - cs.repmat(par[0:3], n, 1)
    q = par[3] * cs.mtimes(cs.DM(m.g0), err)
    if m.slack_l1 is not None:
        q = cs.vertcat(q, m.slack_l1)
    # X_tr, widened to full braking when the free motion already breaks it; z >= z_min relaxed
    # to the highest reachable z (climbing at full u_z up to the relaxed speed cap).
    v_hi = cs.fmax(cs.DM(m.v_max.ravel()) - v_free, cs.DM(m.dv_min_m.ravel()))
    v_lo = cs.fmin(cs.DM(-m.v_max.ravel()) - v_free, cs.DM(m.dv_max_m.ravel()))
    dz_top = cs.fmin(cs.DM(m.dv_max_z), v_hi[2::3])
    z_lo = cs.fmin(par[4] - z_free, cs.mtimes(cs.DM(m.z_of_dv), dz_top) - m.z_margin_m)
    lower = cs.vertcat(z_lo, v_lo)  # (the separation rows' bounds: _rows_function's)
    upper = cs.vertcat(cs.DM.ones(n) * m.big, v_hi)
    # The linearisation path: now, then the last plan one sample on (its last stage held).
    shifted = cs.vertcat(last[3:], last[n3 - 3:])
    p_lin = cs.vertcat(x0[0:3], p_free + cs.mtimes(cs.DM(m.su), shifted))
    d2 = []
    for j in range(slots):
        gap = paths[3:, j] - p_lin[3:]
        sq = [gap[3 * h] * gap[3 * h] + gap[3 * h + 1] * gap[3 * h + 1] + gap[3 * h + 2] * gap[3 * h + 2]
              for h in range(n)]
        best = sq[0]
        for s in sq[1:]:
            best = cs.fmin(best, s)
        d2.append(best)
    ins, names = [x0, paths, weights, last, par], ["x0", "paths", "weights", "last", "par"]
    # Finite iff the state is and the data derived from it did not overflow (the bounds' +-big cancel).
    outs = [q, lower, upper, p_lin, p_free, cs.vertcat(*d2), cs.sum1(x0) + cs.sum1(q) + cs.sum1(lower) + cs.sum1(upper)]
    out_names = ["q", "lower", "upper", "p_lin", "p_free", "d2", "finite"]
    if m.n_sep:
        # The separation's choice: the K nearest slots in use within reach from slot sep[4] on
        # (ties: the lower slot), as a 0/1 selection of the slots per rank (nearest first) and
        # their indices.
        sep = cs.SX.sym("sep", SEP_SIZE)
        k = m.n_sep // (2 * n)
        inr = [cs.logic_and(cs.logic_and(par[5] > j, sep[4] <= j), d2[j] < sep[3]) for j in range(slots)]
        rank = [sum((inr[i] * (d2[i] <= d2[j] if i < j else d2[i] < d2[j]) for i in range(slots) if i != j),
                    cs.SX(0.0)) for j in range(slots)]
        sel = [[cs.logic_and(inr[j], rank[j] == r) for j in range(slots)] for r in range(k)]
        ins, names = [*ins, sep], [*names, "sep"]
        outs += [cs.horzcat(*[cs.vertcat(*col) for col in sel]),
                 cs.vertcat(*[sum((col[j] * j for j in range(1, slots)), cs.SX(0.0)) for col in sel]),
                 cs.fmin(sum(inr[1:], inr[0]), k)]
        out_names += ["sel", "pick", "used"]
    return cs.Function(name, ins, outs, names, out_names)


def _rows_function(n: int, slots: int, k: int, name: str) -> cs.Function:
    """The separation rows of the step's choice: (used, sel, paths, share, p_lin, p_free,
    su_t, sep) -> (block (3N+1, 2KN), lower (2KN)), each rank's rows computed only when it is
    in use (gcs.control.separation.vehicle_rows_function)."""
    n3 = 3 * n
    used, sel, paths = cs.MX.sym("used"), cs.MX.sym("sel", slots, k), cs.MX.sym("paths", n3 + 3, slots)
    share, p_lin, p_free = cs.MX.sym("share", slots), cs.MX.sym("p_lin", n3 + 3), cs.MX.sym("p_free", n3)
    su_t, sep = cs.MX.sym("su_t", n3, n3), cs.MX.sym("sep", SEP_SIZE)
    rows = vehicle_rows_function(n, slots)
    per_rank = [rows(used > r, sel[:, r], paths, share, p_lin, p_free, su_t, sep[0:3]) for r in range(k)]
    return cs.Function(name, [used, sel, paths, share, p_lin, p_free, su_t, sep],
                       [cs.horzcat(*[b for b, _ in per_rank]), cs.vertcat(*[lo for _, lo in per_rank])],
                       ["used", "sel", "paths", "share", "p_lin", "p_free", "su_t", "sep"], ["block", "lower"])


class StepData:
    """The compiled step data of one follower, on fixed buffers (see the module doc).

    ``spec`` names what ``matrices`` were built from (the compiled function is cached under it).
    With separation rows, ``rows()`` fills them for the last ``trigger``'s choice (a second
    compiled function on the same buffers: most steps constrain no vehicle and skip it).
    """

    def __init__(self, matrices: StepMatrices, slots: int, spec: object, cache_dir: str | None = None) -> None:
        n = matrices.horizon
        name = f"follower_step_n{n}_x{matrices.sx.shape[1]}_s{slots}_r{matrices.n_sep}"
        fn, self.compiled = compiled_cached(name, (spec, slots), lambda: _function(matrices, slots, name),
                                            packages=("vehicles", "gcs.control"), cache_dir=cache_dir)
        self._call = BufferCall(fn)
        self.trigger = self._call.trigger  # evaluate on what the inputs hold
        self.slots = slots
        args, res = self._call.args, self._call.res
        self.x0, self.weights, self.last, self.par = args[0], args[2], args[3], args[4]
        self.paths = args[1].reshape(slots, 3 * n + 3)
        self.paths3 = args[1].reshape(slots, n + 1, 3)  # (the same, by stage)
        self.path_rows = list(self.paths)  # (and each slot's row)
        self.last2 = args[3].reshape(n, 3)  # (last by stage)
        self.q, self.lower, self.upper, self.d2, self.finite = res[0], res[1], res[2], res[5], res[6]
        self.p_lin, self.p_free = res[3].reshape(n + 1, 3), res[4].reshape(n, 3)
        self.has_rows = bool(matrices.n_sep)
        if self.has_rows:
            k = matrices.n_sep // (2 * n)
            rname = f"follower_rows_n{n}_s{slots}_k{k}"
            rfn, _ = compiled_cached(rname, (n, slots, k), lambda: _rows_function(n, slots, k, rname),
                                     packages=("vehicles", "gcs.control"), cache_dir=cache_dir)
            self._rows = BufferCall(rfn)
            self.rows = self._rows.trigger
            self.sep, self.pick, self.used = args[5], res[8], res[9]
            for i, a in enumerate((res[9], res[7], args[1], None, res[3], res[4], None, args[5])):
                if a is not None:  # the step's own buffers: nothing is copied
                    self._rows.bind_arg(i, a)
            self.share = self._rows.args[3]
            self._rows.args[6][:] = matrices.su.ravel()  # C-ordered Su: read as Su' (column-major)

    def bind_bounds(self, lower: np.ndarray, upper: np.ndarray) -> None:
        """Write the bounds of the z and X_tr rows into ``lower``/``upper`` from now on (a QP
        back-end's own row bounds, or their first 4N)."""
        self._call.bind_res(1, lower)
        self._call.bind_res(2, upper)
        self.lower, self.upper = lower, upper

    def bind_rows(self, block: np.ndarray, lower: np.ndarray) -> None:
        """Write the separation rows (2 K N, 3N + 1) into ``block`` and their lower bounds into
        ``lower`` from now on (A's own rows and the back-end's row bounds)."""
        self._rows.bind_res(0, block.reshape(-1))
        self._rows.bind_res(1, lower)
