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
from dataclasses import dataclass

import numpy as np

__all__ = ["SeparationConfig", "default_d_safe_m", "separation_rows"]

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
    were used), K <= ``config.max_vehicles``.
    """
    reach = d_safe_m + config.range_m
    paths = np.asarray(others)  # (V, N+1, 3)
    d_all = p_lin - paths
    d2 = np.einsum("vhk,vhk->vh", d_all, d_all)
    closest = d2[:, 1:].min(axis=1)
    near = np.flatnonzero(closest < reach * reach)
    if near.size == 0:
        return np.zeros((0, su3.shape[2])), np.zeros(0), []
    used = near[np.argsort(closest[near], kind="stable")][:config.max_vehicles]
    d, norm = d_all[used], np.sqrt(d2[used])  # (K, N+1, 3), (K, N+1)
    tiny = norm < 1e-6
    if tiny.any():  # on top of each other: separate along +x (any unit vector is safe)
        d[tiny] = (1.0, 0.0, 0.0)
        norm[tiny] = 1.0
    nrm = d / norm[..., None]
    c, s = math.cos(config.keep_right_rad), math.sin(config.keep_right_rad)
    rot = np.empty_like(nrm)
    rot[..., 0] = c * nrm[..., 0] - s * nrm[..., 1]
    rot[..., 1] = s * nrm[..., 0] + c * nrm[..., 1]
    rot[..., 2] = nrm[..., 2]
    sh = np.asarray(share, float)[used][:, None, None]
    pj = paths[used, 1:]
    gap = pj + (1.0 - sh) * (p_lin[None, 1:] - pj) - p_free[None]  # the kept-from point minus p_free (K, N, 3)
    k, n = len(used), su3.shape[0]
    rows = np.empty((k, 2 * n, su3.shape[2]))  # stage h with n_h (first N), then with n_{h-1}
    np.einsum("khc,hcu->khu", rot[:, 1:], su3, out=rows[:, :n])
    np.einsum("khc,hcu->khu", rot[:, :-1], su3, out=rows[:, n:])
    lower = np.empty((k, 2 * n))
    np.einsum("khc,khc->kh", rot[:, 1:], gap, out=lower[:, :n])
    np.einsum("khc,khc->kh", rot[:, :-1], gap, out=lower[:, n:])
    lower += sh[:, :, 0] * d_safe_m
    return rows.reshape(-1, su3.shape[2]), lower.ravel(), [int(i) for i in used]
