"""The run's time-series log: one CSV row per vehicle per control step, flushed as it goes.

Both the offline runner (``mavswarm simulate``) and the live service (``mavswarm demo
--log-dir``) write this file, and :mod:`gcs.metrics` computes ``metrics.json`` from it,
so one recorded series gives one set of figures and numbers whichever way it was flown.

Columns (SI units, world ENU, body FLU; one row per vehicle and control step):

===================  =====================================================================
t_s                  simulated time of the control step, s
sysid                MAVLink system id (1 = leader)
role                 ``leader`` or ``follower``
x_m y_m z_m          position, ENU
vx_m_s vy_m_s vz_m_s velocity, ENU
roll_rad pitch_rad   attitude, ZYX Euler angles (ENU/FLU)
yaw_rad
target_x_m ...       what the vehicle should be at: the reference (leader) or its slot
target_z_m           p_leader + d_i (follower)
target_roll_rad ...  attitude reference (leader: the reference; follower: eq. (21) output)
error_m              leader: |p - p_ref|; follower: |p_i - (p_leader + d_i)| (docs/metrics.md)
attitude_error_rad   leader: |euler - euler_ref|; follower: |euler_i - euler_leader|
omega1..4_rad_s      rotor speeds at the step, rad/s (1 front, 2 right, 3 back, 4 left)
omega_min_rad_s      lowest / highest rotor speed seen since the previous row (includes the
omega_max_rad_s      onboard attitude loop's faster updates)
solve_ms             upper-layer solve time (P1 for the leader, P2/P3 for followers), ms
lower_solve_ms       onboard attitude MPC (P4) solve time, ms (median since previous row)
status               solver status of the upper layer (enum name)
fallback             named fallback used this step, empty if none
neighbour_bytes      bytes this agent published to its neighbours this step
===================  =====================================================================
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

__all__ = ["COLUMNS", "RunLogWriter", "RunLog", "read_run_log", "make_row"]

COLUMNS = (
    "t_s", "sysid", "role",
    "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "roll_rad", "pitch_rad", "yaw_rad",
    "target_x_m", "target_y_m", "target_z_m", "target_roll_rad", "target_pitch_rad", "target_yaw_rad",
    "error_m", "attitude_error_rad",
    "omega1_rad_s", "omega2_rad_s", "omega3_rad_s", "omega4_rad_s", "omega_min_rad_s", "omega_max_rad_s",
    "solve_ms", "lower_solve_ms", "status", "fallback", "neighbour_bytes",
)
_TEXT = {"role", "status", "fallback"}


class RunLogWriter:
    """Append rows to ``path``; every :meth:`flush_step` reaches the disk (an interrupted
    run keeps what it recorded)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[str] = open(self.path, "w", newline="", buffering=1 << 16)
        self._writer = csv.writer(self._file)
        self._writer.writerow(COLUMNS)

    def write(self, row: Mapping[str, object]) -> None:
        missing = [c for c in COLUMNS if c not in row]
        if missing:
            raise ValueError(f"run log row lacks columns {missing}")
        self._writer.writerow([_fmt(row[c]) for c in COLUMNS])

    def flush_step(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _fmt(v: object) -> str:
    if v is None:
        return ""
    if isinstance(v, (float, np.floating)):
        return repr(float(v))  # repr of np.float64 is "np.float64(...)": convert first
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return str(v)


@dataclass(frozen=True)
class RunLog:
    """A run log read back: per vehicle, a dict of column -> numpy array (text as str arrays)."""

    vehicles: Mapping[int, Mapping[str, np.ndarray]]

    @property
    def leader_sysid(self) -> int:
        for sysid, cols in self.vehicles.items():
            if len(cols["role"]) and cols["role"][0] == "leader":
                return sysid
        raise ValueError("the run log has no leader rows")

    @property
    def follower_sysids(self) -> list[int]:
        return sorted(s for s in self.vehicles if s != self.leader_sysid)


def read_run_log(path: Path) -> RunLog:
    rows: dict[int, dict[str, list]] = {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if tuple(reader.fieldnames or ()) != COLUMNS:
            raise ValueError(f"{path}: not a mavswarm run log (columns differ)")
        for rec in reader:
            if None in rec.values() or None in rec:
                continue  # a torn last line of an interrupted run
            try:
                sysid = int(rec["sysid"])
            except (TypeError, ValueError):
                continue  # a torn last line of an interrupted run
            cols = rows.setdefault(sysid, {c: [] for c in COLUMNS})
            for c in COLUMNS:
                cols[c].append(rec[c] if c in _TEXT else _num(rec[c]))
    return RunLog({s: {c: np.asarray(v) for c, v in cols.items()} for s, cols in rows.items()})


def _num(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def rows_from(iterable: Iterable[Mapping[str, object]]) -> list[dict[str, object]]:
    """Complete partial rows with empty values (helper for writers that know less)."""
    return [{c: r.get(c) for c in COLUMNS} for r in iterable]


def make_row(t_s: float, sysid: int, role: str, view, rotor_rad_s, omega_min_rad_s: float,
             omega_max_rad_s: float, target_p, target_eul, error_m: float, att_err_rad: float,
             solve_s: float, lower_solve_ms: float, status: str, fallback, nbytes: int) -> dict[str, object]:
    """One row from a vehicle's kinematic view (``vehicles.dynamics.KinematicView``-like) and
    what its agent decided; the one row builder of the offline runner and the live service.
    ``fallback`` is an enum (``NONE`` or None logs as empty) or a name."""
    r = rotor_rad_s
    fb = "" if fallback is None or getattr(fallback, "name", "") == "NONE" else getattr(fallback, "name", str(fallback))
    return {
        "t_s": t_s, "sysid": sysid, "role": role,
        "x_m": view.p_enu_m[0], "y_m": view.p_enu_m[1], "z_m": view.p_enu_m[2],
        "vx_m_s": view.v_enu_m_s[0], "vy_m_s": view.v_enu_m_s[1], "vz_m_s": view.v_enu_m_s[2],
        "roll_rad": view.euler_rad[0], "pitch_rad": view.euler_rad[1], "yaw_rad": view.euler_rad[2],
        "target_x_m": target_p[0], "target_y_m": target_p[1], "target_z_m": target_p[2],
        "target_roll_rad": target_eul[0], "target_pitch_rad": target_eul[1], "target_yaw_rad": target_eul[2],
        "error_m": error_m, "attitude_error_rad": att_err_rad,
        "omega1_rad_s": r[0], "omega2_rad_s": r[1], "omega3_rad_s": r[2], "omega4_rad_s": r[3],
        "omega_min_rad_s": omega_min_rad_s, "omega_max_rad_s": omega_max_rad_s,
        "solve_ms": 1e3 * solve_s, "lower_solve_ms": lower_solve_ms,
        "status": status, "fallback": fb, "neighbour_bytes": nbytes,
    }
