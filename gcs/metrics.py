"""metrics.json (DESIGN.md section 7), computed from a run log (:mod:`gcs.runlog`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from gcs.runlog import RunLog

__all__ = ["CONVERGED_BELOW_M", "time_to_converge", "summary_ms", "compute_metrics", "follower_entry", "write_metrics"]

CONVERGED_BELOW_M = 0.1  # DESIGN.md 7: "stays below 0.1 m to the end of the run"
GROUND_TOLERANCE_M = -0.01


def time_to_converge(t_s: np.ndarray, error: np.ndarray, below: float = CONVERGED_BELOW_M) -> float | None:
    """The first time after which ``error`` stays below ``below`` to the end (None if never)."""
    t_s, error = np.asarray(t_s, float), np.asarray(error, float)
    if len(t_s) == 0 or not error[-1] < below:
        return None
    above = np.nonzero(~(error < below))[0]
    return round(float(t_s[0] if len(above) == 0 else t_s[min(above[-1] + 1, len(t_s) - 1)]), 6)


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
    """The DESIGN.md section 7 dictionary (plus extra keys) for one recorded run."""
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
    if extra:
        out.update(extra)
    return out


def follower_entry(sysid: int, cols: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """One follower's DESIGN.md section 7 entry from its run-log columns (also what a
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
