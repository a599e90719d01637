"""metrics.json (docs/metrics.md), computed from a run log (:mod:`gcs.runlog`)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from gcs.control.convergence import CONVERGED_BELOW_M, time_to_converge
from gcs.runlog import RunLog

__all__ = ["CONVERGED_BELOW_M", "time_to_converge", "summary_ms", "compute_metrics", "follower_entry", "write_metrics",
           "min_separation"]

GROUND_TOLERANCE_M = -0.01  # below this height a row counts as a constraint violation


def summary_ms(values_ms: np.ndarray) -> dict[str, float | None]:
    v = np.asarray(values_ms, float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def _rotor_extremes(cols: Mapping[str, np.ndarray]) -> tuple[float, float]:
    inst = np.column_stack([cols[f"omega{i}_rad_s"] for i in range(1, 5)])
    lo = np.nanmin(np.concatenate([inst.ravel(), cols["omega_min_rad_s"]]))
    hi = np.nanmax(np.concatenate([inst.ravel(), cols["omega_max_rad_s"]]))
    return float(lo), float(hi)


def compute_metrics(log: RunLog, *, scenario: str, info: str, duration_s: float,
                    omega_limits_rad_s: tuple[float, float] = (0.0, 600.0),
                    extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The docs/metrics.md dictionary (plus extra keys) for one recorded run."""
    lead = log.vehicles[log.leader_sysid]
    lo_lim, hi_lim = omega_limits_rad_s
    violations = 0
    span_s = 0.0
    for cols in log.vehicles.values():
        inst = np.column_stack([cols[f"omega{i}_rad_s"] for i in range(1, 5)])
        over = (inst < lo_lim - 1e-6) | (inst > hi_lim + 1e-6)
        over |= ((cols["omega_min_rad_s"] < lo_lim - 1e-6) | (cols["omega_max_rad_s"] > hi_lim + 1e-6))[:, None]
        violations += int(np.count_nonzero(over.any(axis=1)))
        violations += int(np.count_nonzero(cols["z_m"] < GROUND_TOLERANCE_M))
        if len(cols["t_s"]) > 1:
            span_s = max(span_s, float(cols["t_s"][-1] - cols["t_s"][0]))
    lmin, lmax = _rotor_extremes(lead)
    out: dict[str, Any] = {
        "scenario": scenario, "info": info, "duration_s": float(duration_s),
        "leader": {
            "sysid": log.leader_sysid,
            "time_to_track_s": time_to_converge(lead["t_s"], lead["error_m"]),
            "tracking_error_final_m": float(lead["error_m"][-1]),
            "rotor_min_rad_s": lmin, "rotor_max_rad_s": lmax,
            "solve_ms": summary_ms(lead["solve_ms"]),
        },
        "followers": [],
        "constraint_violations": violations,
    }
    total_bytes = 0.0
    for cols in log.vehicles.values():
        total_bytes += float(np.nansum(cols["neighbour_bytes"]))
    out["followers"] = [follower_entry(sysid, log.vehicles[sysid]) for sysid in log.follower_sysids]
    out["neighbour_bytes_per_s"] = total_bytes / span_s if span_s > 0 else 0.0
    out.update(min_separation(log))
    if extra:
        out.update(extra)
    return out


_SUBSTEPS = 16  # points per logged interval at which the separation is evaluated


def _pair_min(t: np.ndarray, r: np.ndarray, v: np.ndarray) -> tuple[float, float]:
    """Smallest |r| over the rows and the cubic Hermite curves between them, and when."""
    dist = np.linalg.norm(r, axis=1)
    k = int(np.argmin(dist))
    best, when = float(dist[k]), float(t[k])
    if len(t) > 1:
        s = np.linspace(0.0, 1.0, _SUBSTEPS + 1)[1:-1, None, None]  # interior points of each interval
        dt = np.diff(t)[None, :, None]
        seg = ((2 * s**3 - 3 * s**2 + 1) * r[None, :-1] + (s**3 - 2 * s**2 + s) * dt * v[None, :-1]
               + (-2 * s**3 + 3 * s**2) * r[None, 1:] + (s**3 - s**2) * dt * v[None, 1:])
        d = np.linalg.norm(seg, axis=2)
        j, m = np.unravel_index(int(np.argmin(d)), d.shape)
        if d[j, m] < best:
            best, when = float(d[j, m]), float(t[m] + s[j, 0, 0] * (t[m + 1] - t[m]))
    return best, when


def _pair_rows(cols: Mapping[int, Mapping[str, np.ndarray]], a: int, b: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The rows of vehicles a and b matched by time: t, relative position and velocity
    (rows with a non-finite value dropped); None if none match."""
    ta, tb = np.round(cols[a]["t_s"], 6), np.round(cols[b]["t_s"], 6)
    t, ia, ib = np.intersect1d(ta, tb, return_indices=True)
    if len(t) == 0:
        return None
    r = np.column_stack([cols[a][c][ia] - cols[b][c][ib] for c in ("x_m", "y_m", "z_m")])
    v = np.column_stack([cols[a][c][ia] - cols[b][c][ib] for c in ("vx_m_s", "vy_m_s", "vz_m_s")])
    if not (np.isfinite(r).all() and np.isfinite(v).all()):
        keep = np.isfinite(r).all(axis=1) & np.isfinite(v).all(axis=1)
        t, r, v = t[keep], r[keep], v[keep]
        if len(t) == 0:
            return None
    return t, r, v


def _lower_bounds(t: np.ndarray, p: np.ndarray, vel: np.ndarray, a: int) -> np.ndarray:
    """For vehicles on one common time grid (``p``, ``vel`` (V, T, 3), all finite): a lower
    bound of ``_pair_min`` of vehicle a with each of a+1.. (each Hermite curve lies within
    |r1 - r0| / 2 + 4/27 dt (|v0| + |v1|) of the nearer end of its interval)."""
    r, v = p[a] - p[a + 1:], vel[a] - vel[a + 1:]  # (V', T, 3)
    dist = np.sqrt(np.einsum("vtk,vtk->vt", r, r))
    if len(t) < 2:
        return dist.min(axis=1)
    dr = r[:, 1:] - r[:, :-1]
    speed = np.sqrt(np.einsum("vtk,vtk->vt", v, v))
    reach = 0.5 * np.sqrt(np.einsum("vtk,vtk->vt", dr, dr)) + (4.0 / 27.0) * np.diff(t) * (speed[:, 1:] + speed[:, :-1])
    return (np.minimum(dist[:, 1:], dist[:, :-1]) - reach).min(axis=1) - 1e-9


def min_separation(log: RunLog) -> dict[str, Any]:
    """The smallest distance between any two vehicles of the log, with the pair and the time.

    Rows of two vehicles are matched by time; between two matched rows (normally one control
    sample apart) each relative position is the cubic Hermite curve through the logged
    positions and velocities, evaluated at ``_SUBSTEPS`` points, so a close pass between
    samples is not missed. All three keys are None for a log with fewer than two vehicles.
    When every vehicle has a row at every time (the usual log), a pair whose lower bound
    (``_lower_bounds``) is no closer than the best so far is not evaluated: the same result,
    in O(N) Python steps instead of O(N^2) for a big swarm.
    """
    ids = sorted(log.vehicles)
    out: dict[str, Any] = {"min_separation_m": None, "min_separation_pair": None, "min_separation_t_s": None}
    value = math.inf
    cols = {i: log.vehicles[i] for i in ids}
    grid = None
    if ids:
        t0 = np.round(cols[ids[0]]["t_s"], 6)
        keys = ("x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s")
        if len(np.unique(t0)) == len(t0) and all(np.array_equal(np.round(cols[i]["t_s"], 6), t0) for i in ids):
            stack = np.array([[cols[i][c] for c in keys] for i in ids]).transpose(0, 2, 1)  # (V, T, 6)
            order = np.argsort(t0)
            if np.isfinite(stack).all():
                grid = (t0[order], stack[:, order, :3], stack[:, order, 3:])
    for k, a in enumerate(ids):
        bounds = _lower_bounds(*grid, k) if grid is not None else None
        for m, b in enumerate(ids[k + 1:]):
            if bounds is not None and bounds[m] >= value:
                continue
            rows = _pair_rows(cols, a, b)
            if rows is None:
                continue
            dist, when = _pair_min(*rows)
            if dist < value:
                value = dist
                out = {"min_separation_m": round(dist, 4), "min_separation_pair": [a, b],
                       "min_separation_t_s": round(when, 3)}
    return out


def follower_entry(sysid: int, cols: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """One follower's docs/metrics.md entry from its run-log columns (also what a
    follower-only process of a spread swarm writes, with no leader in its log)."""
    fmin, fmax = _rotor_extremes(cols)
    return {
        "sysid": sysid,
        "time_to_formation_s": time_to_converge(cols["t_s"], cols["error_m"]),
        "formation_error_final_m": float(cols["error_m"][-1]),
        "rotor_min_rad_s": fmin, "rotor_max_rad_s": fmax,
        "upper_solve_ms": summary_ms(cols["solve_ms"]),
        "lower_solve_ms": summary_ms(cols["lower_solve_ms"]),
    }


def write_metrics(path: Path, metrics: Mapping[str, Any]) -> None:
    """Write atomically (temp file + rename): a crash never leaves half a file."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(metrics, indent=2, allow_nan=False, default=_json_default) + "\n")
    tmp.replace(path)


def _json_default(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")
