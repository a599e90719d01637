"""Collision avoidance in P2/P3: keep d_safe from every vehicle the follower knows of.

The paper has none. Each follower gets, besides its neighbours' data, the latest
:class:`~gcs.control.follower_mpc.NeighbourData` of any other vehicle it hears of (the
caller decides which: the offline runner passes every vehicle, the live service what it
hears). Every such vehicle j is predicted over the horizon like a neighbour (eq. (16)-(17):
its plan under P2, its first input extrapolated under P3) and, if its predicted path comes
within ``d_safe + range_m`` of the follower's own linearisation path, it contributes one
pair of half-spaces per stage h = 1..N::

    n . (p_i(h) - c_j(h)) + s >= share_j d_safe,      s >= 0 (one slack per follower)

with n = n_h and n = n_{h-1}, so the whole interval between two samples lies in one
half-space. ``n_h`` is the unit vector from p_j(h) to the follower's position at h under its
previous plan shifted by one sample (recomputed from the measured state), rotated by
``keep_right_rad`` about +z. Any unit n gives ``|p_i - p_j| >= n . (p_i - p_j)``, so each row
is a conservative (inner) approximation of the ball constraint; the rotation breaks the
symmetry of a head-on encounter (both vehicles then pass each other on their right instead
of stopping face to face). A vehicle that avoids too (another follower: ``cooperative``)
shares the work: share 1/2 and c_j the midpoint of the two previous plans, so the two halves
add up to d_safe whatever the other's new plan; any other vehicle (the leader, a stranger)
gets share 1 and c_j = p_j. The slack, priced by an exact L1 penalty plus a small quadratic, keeps the QP
feasible when the constraint cannot be met (a start inside d_safe); it is zero whenever
the hard constraint can be met. Details: ``docs/follower-control.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as cs
import numpy as np

from vehicles.compiled import BufferCall, compiled_cached

__all__ = ["SeparationConfig", "default_d_safe_m", "separation_rows", "SeparationRows", "rows_expr",
           "rows_geometry", "row_function", "vehicle_rows_function"]

_SAFE_ARM_LENGTHS = 4.0


def default_d_safe_m(arm_m: float) -> float:
    """The default minimum separation: four arm lengths (0.9 m for the paper's quad)."""
    return _SAFE_ARM_LENGTHS * arm_m


@dataclass(frozen=True, slots=True)
class SeparationConfig:
    """Settings of the separation constraints (``enabled=False`` drops them from the QP)."""

    enabled: bool = True
    d_safe_m: float | None = None  # None: default_d_safe_m(params.arm_m)
    range_m: float = 1.5  # a vehicle whose predicted path comes within d_safe + this is constrained
    max_vehicles: int = 3  # at most this many (the nearest) per solve
    keep_right_rad: float = math.radians(10.0)
    slack_l1: float = 100.0  # the slack's price per metre (above the usual multipliers: exact when feasible)
    slack_l2: float = 1000.0  # and per square metre: a small violation costs little, a large one a lot
    max_age_s: float = 1.0  # data older than this (by its stamp) is not used

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError("SeparationConfig.enabled must be a bool")
        if self.d_safe_m is not None and not (isinstance(self.d_safe_m, (int, float))
                                              and math.isfinite(self.d_safe_m) and self.d_safe_m > 0.0):
            raise ValueError(f"SeparationConfig.d_safe_m must be > 0 m (or None), got {self.d_safe_m!r}")
        for name in ("range_m", "slack_l1", "slack_l2", "max_age_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0.0:
                raise ValueError(f"SeparationConfig.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.keep_right_rad, (int, float)) and 0.0 <= self.keep_right_rad < math.pi / 3):
            raise ValueError(f"SeparationConfig.keep_right_rad must be in [0, pi/3), got {self.keep_right_rad!r}")
        if isinstance(self.max_vehicles, bool) or not isinstance(self.max_vehicles, int) or self.max_vehicles < 1:
            raise ValueError(f"SeparationConfig.max_vehicles must be an int >= 1, got {self.max_vehicles!r}")


def rows_geometry(p_lin: cs.SX, paths: cs.SX, share: cs.SX, active: cs.SX, p_free: cs.SX,
                  par: cs.SX) -> tuple[cs.SX, cs.SX]:
    """The normals and lower bounds of :func:`separation_rows` for the k columns of
    ``paths``, as casadi expressions: (normals (3, 2kN), each row's n; lower (2kN)).

    ``paths`` column j is vehicle j's (N+1, 3) path (stage-major), ``share``/``active`` per
    column, ``p_lin`` (3N+3) and ``p_free`` (3N) as in :func:`separation_rows`, ``par`` =
    [d_safe, cos, sin] of keep-right; an inactive column's rows get lower bound -1e30.
    Vehicle j's rows are 2N j .. 2N (j + 1): stages h = 1..N with n_h, then with n_{h-1}."""
    n = (p_lin.shape[0] - 3) // 3
    d_safe, c, s = par[0], par[1], par[2]
    normals, lows = [], []
    for j in range(paths.shape[1]):
        rot = []
        for h in range(n + 1):
            d = [p_lin[3 * h + i] - paths[3 * h + i, j] for i in range(3)]
            norm = cs.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            tiny = norm < 1e-6  # on top of each other: separate along +x (any unit vector is safe)
            nx, ny, nz = (cs.if_else(tiny, 1.0, d[0] / norm), cs.if_else(tiny, 0.0, d[1] / norm),
                          cs.if_else(tiny, 0.0, d[2] / norm))
            rot.append((c * nx - s * ny, s * nx + c * ny, nz))
        for first in (True, False):  # stage h with n_h, then with n_{h-1}
            for h in range(1, n + 1):
                nr = rot[h] if first else rot[h - 1]
                normals.append(cs.vertcat(*nr))
                pj = [paths[3 * h + i, j] for i in range(3)]
                gap = [pj[i] + (1.0 - share[j]) * (p_lin[3 * h + i] - pj[i]) - p_free[3 * (h - 1) + i]
                       for i in range(3)]
                bound = share[j] * d_safe + nr[0] * gap[0] + nr[1] * gap[1] + nr[2] * gap[2]
                lows.append(cs.if_else(active[j] > 0.5, bound, -1e30))
    return cs.horzcat(*normals), cs.vertcat(*lows)


def row_function(n: int) -> cs.Function:
    """One separation row of stage h with the slack's column: (n (3), Su_h' (3N, 3), active)
    -> [active n . Su_h, 1] (3N + 1), Su_h the positions' sensitivity at h (3 x 3N)."""
    nr, su_h, act = cs.SX.sym("n", 3), cs.SX.sym("su_h", 3 * n, 3), cs.SX.sym("active")
    row = nr[0] * su_h[:, 0] + nr[1] * su_h[:, 1] + nr[2] * su_h[:, 2]
    return cs.Function(f"separation_row_n{n}", [nr, su_h, act], [cs.vertcat(act * row, 1.0)],
                       ["n", "su_h", "active"], ["row"])


def rows_expr(p_lin: cs.SX, paths: cs.SX, share: cs.SX, active: cs.SX, p_free: cs.SX, su_t: cs.SX,
              par: cs.SX) -> tuple[cs.SX, cs.SX]:
    """:func:`rows_geometry` with the rows themselves: (block (3N+1, 2kN), the rows with the
    slack's column transposed; lower (2kN)); ``su_t`` is Su transposed (what a C-ordered Su
    (3N, 3N) reads as); an inactive column's rows are 0 but for the slack."""
    n = (p_lin.shape[0] - 3) // 3
    normals, lows = rows_geometry(p_lin, paths, share, active, p_free, par)
    row = row_function(n)
    cols = [row(normals[:, 2 * n * j + h], su_t[:, 3 * (h % n):3 * (h % n) + 3], active[j])
            for j in range(paths.shape[1]) for h in range(2 * n)]
    return cs.horzcat(*cols), lows


def vehicle_rows_function(n: int, slots: int) -> cs.Function:
    """The rows of one vehicle picked from ``slots``, computed only when one is picked:
    (picked, sel, paths, share, p_lin, p_free, su_t, par) -> (block (3N+1, 2N), lower (2N)),
    :func:`rows_expr`'s for the one column of ``paths`` (3N+3, slots) whose ``sel`` is 1 (its
    ``share`` too); ``picked`` 0 gives the empty rows (0 but the slack, lower bound -1e30)
    without computing them (a casadi conditional)."""
    n3 = 3 * n
    sym = [cs.SX.sym("sel", slots), cs.SX.sym("paths", n3 + 3, slots), cs.SX.sym("share", slots),
           cs.SX.sym("p_lin", n3 + 3), cs.SX.sym("p_free", n3), cs.SX.sym("su_t", n3, n3), cs.SX.sym("par", 3)]
    sel, paths, share, p_lin, p_free, su_t, par = sym
    names, outs = ["sel", "paths", "share", "p_lin", "p_free", "su_t", "par"], ["block", "lower"]
    path = sum((cs.if_else(sel[j], paths[:, j], 0.0) for j in range(1, slots)), cs.if_else(sel[0], paths[:, 0], 0.0))
    part = sum((cs.if_else(sel[j], share[j], 0.0) for j in range(1, slots)), cs.if_else(sel[0], share[0], 0.0))
    block, lower = rows_expr(p_lin, path, part, cs.SX(1.0), p_free, su_t, par)
    rows = cs.Function(f"separation_vehicle_n{n}_s{slots}", sym, [block, lower], names, outs)
    empty = cs.Function(f"separation_none_n{n}_s{slots}", sym,
                        [cs.vertcat(cs.SX.zeros(n3, 2 * n), cs.SX.ones(1, 2 * n)), cs.SX.ones(2 * n) * -1e30],
                        names, outs)
    return cs.Function.conditional(f"separation_if_n{n}_s{slots}", [empty], rows)


def _rows_function(n: int, k: int, name: str) -> cs.Function:
    """:func:`rows_expr` for k vehicles as a function (p_lin, paths, share, active, p_free,
    su_t, par) -> (block, lower), ``paths`` a C-ordered (k, 3N+3) array."""
    n3 = 3 * n
    p_lin = cs.SX.sym("p_lin", n3 + 3)
    paths = cs.SX.sym("paths", n3 + 3, k)
    share, active = cs.SX.sym("share", k), cs.SX.sym("active", k)
    p_free = cs.SX.sym("p_free", n3)
    su_t = cs.SX.sym("su_t", n3, n3)
    par = cs.SX.sym("par", 3)
    block, lower = rows_expr(p_lin, paths, share, active, p_free, su_t, par)
    return cs.Function(name, [p_lin, paths, share, active, p_free, su_t, par], [block, lower],
                       ["p_lin", "paths", "share", "active", "p_free", "su_t", "par"], ["block", "lower"])


class SeparationRows:
    """:func:`separation_rows` of one follower's QP, compiled (:mod:`vehicles.compiled`) and
    written straight into the QP's arrays: ``block`` (2 K N, 3N + 1), the separation rows of
    A with the slack's column, and ``lower``, their lower bounds (K = ``max_vehicles``)."""

    def __init__(self, su3: np.ndarray, d_safe_m: float, config: SeparationConfig, block: np.ndarray,
                 lower: np.ndarray, cache_dir: str | None = None) -> None:
        n, nu = su3.shape[0], su3.shape[2]
        k = config.max_vehicles
        if nu != 3 * n or block.shape != (2 * k * n, nu + 1) or lower.shape != (2 * k * n,):
            raise ValueError(f"SeparationRows: su3 {su3.shape}, block {block.shape}, lower {lower.shape} do not fit")
        name = f"separation_rows_n{n}_k{k}"
        fn, self.compiled = compiled_cached(name, (n, k), lambda: _rows_function(n, k, name),
                                            packages=("gcs.control.separation",), cache_dir=cache_dir)
        self._call = BufferCall(fn)
        self._call.bind_res(0, block.reshape(-1))
        self._call.bind_res(1, lower)
        self._k = k
        self._reach2 = (d_safe_m + config.range_m) ** 2
        a = self._call.args
        a[5][:] = su3.reshape(3 * n, 3 * n).ravel()  # C-ordered Su: read as Su' (column-major)
        a[6][:] = (d_safe_m, math.cos(config.keep_right_rad), math.sin(config.keep_right_rad))
        self._paths = a[1].reshape(k, 3 * n + 3)

    def __call__(self, p_lin: np.ndarray, paths: np.ndarray | list[np.ndarray], d2: np.ndarray,
                 share: Sequence[float] | np.ndarray, p_free: np.ndarray) -> list[int]:
        """Fill the rows for the nearest vehicles of ``paths`` in range (each (N+1, 3); ``d2``
        their smallest squared distance to ``p_lin`` over h = 1..N, ``share`` their part of
        the separation); returns which of them were used (none: nothing written)."""
        near = np.flatnonzero(np.asarray(d2) < self._reach2)
        if near.size == 0:
            return []
        used = [int(i) for i in near[np.argsort(np.asarray(d2)[near], kind="stable")][:self._k]]
        a = self._call.args
        a[0][:] = p_lin.reshape(-1)
        for slot, i in enumerate(used):
            self._paths[slot] = np.asarray(paths[i]).reshape(-1)
            a[2][slot] = share[i]
        a[3][:] = 0.0
        a[3][:len(used)] = 1.0
        a[4][:] = p_free.reshape(-1)
        self._call.trigger()
        return used


def separation_rows(p_lin: np.ndarray, others: np.ndarray | list[np.ndarray], share: np.ndarray, su3: np.ndarray,
                    p_free: np.ndarray, d_safe_m: float,
                    config: SeparationConfig) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The rows ``n . Su_h U + s >= bound`` for the nearest vehicles in range.

    ``p_lin`` (N+1, 3) the follower's linearisation path at h = 0..N (row 0: now); ``others``
    each (N+1, 3), another vehicle's predicted positions; ``share`` per vehicle, the part of
    the separation this follower takes on (1: all of it, 0.5: half, the other avoids too);
    ``su3`` (N, 3, 3N) the positions' sensitivity to U at h = 1..N and ``p_free`` (N, 3) the
    positions with U = 0. Every stage h = 1..N gets two rows, with the normal of h and of
    h - 1, so both ends of each interval lie in one half-space (and so does the straight
    segment between them). Returns (rows (2 K N, 3N), lower bounds, which of ``others``
    were used), K <= ``config.max_vehicles``. (A follower's QP makes the same choice and
    rows inside its compiled step data, :mod:`gcs.control.follower_data`, from the same
    expressions; this, through :class:`SeparationRows`, is what tests compare it with.)
    """
    n = su3.shape[0]
    paths = np.asarray(others, dtype=float).reshape(-1, n + 1, 3)
    gap = paths[:, 1:] - p_lin[1:]
    d2 = np.einsum("vhk,vhk->vh", gap, gap).min(axis=1)
    block = np.zeros((2 * config.max_vehicles * n, su3.shape[2] + 1))
    lower = np.zeros(2 * config.max_vehicles * n)
    used = SeparationRows(su3, d_safe_m, config, block, lower)(p_lin, paths, d2, share, p_free)
    m = 2 * n * len(used)
    return block[:m, :-1].copy(), lower[:m].copy(), used
