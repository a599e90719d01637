"""What the formation service records: the run log, the latency file and ``metrics.json``.

Step k's row is written at step k + 1 with each vehicle's state measured at t_k
(the telemetry sample stamped t_k), so live and offline logs compare at the same instants.

:class:`RunRecorder` holds step k's rows until then (:meth:`RunRecorder.due`), writes them
(:meth:`RunRecorder.write_due`, or :meth:`RunRecorder.flush_due` when the steps stop: hold,
land, the end) and computes each row's formation error there, against the leader's position
measured at t_k (in a follower-only process: the leader's t_k message). It also appends one
line per setpoint to ``latency.csv`` and writes ``metrics.json`` from the run log at the end.
The service decides when; the recorder knows only files and the links' telemetry.

One process for the whole swarm writes ``run.csv``; one agent (or a few) of a spread swarm
``run-<sysid>.csv`` (the ``suffix``), and likewise the other two files.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from gcs.agents import angle_error_rad
from gcs.control.follower_mpc import NeighbourData
from gcs.control.formation import Formation
from gcs.links.mavlink.link import MavlinkLink
from gcs.links.mavlink.types import LinkError
from gcs.metrics import compute_metrics, follower_entry, summary_ms, write_metrics
from gcs.runlog import RunLogWriter, make_row, read_run_log
from gcs.service.predict import advance_neighbour, view_of
from gcs.service.step import LogEntry
from gcs.service.timing import StepTiming
from vehicles.dynamics import DynamicsModel, KinematicView

__all__ = ["LATENCY_COLUMNS", "RunRecorder", "rebuild_metrics"]

log = logging.getLogger(__name__)

LATENCY_COLUMNS = ("t_sim_s", "sysid", "transport_ms", "latency_ms", "offset_from_t_k_ms")

# One step's decision per vehicle, as the service logs it: the entry, the predicted view, bytes published.
DueRow = tuple[LogEntry, KinematicView, int]


class RunRecorder:
    """The run log, the latency file and the rows of the step whose t_k sample is awaited.

    ``log_dir`` None: nothing is written, but rows are still evaluated so that ``on_error``
    (``(sysid, error_m, target)``, for the viewers) hears every step's formation error."""

    def __init__(self, log_dir: Path | None, suffix: str, leader_id: int, model: DynamicsModel,
                 on_error: Callable[[int, float, np.ndarray], None]) -> None:
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.suffix = suffix
        self.leader_id = leader_id
        self.model = model
        self._on_error = on_error
        self._out: RunLogWriter | None = None
        self._lat_file: IO[str] | None = None
        self._due: tuple[float, float, Mapping[int, DueRow]] | None = None  # (t_k, t_ref, rows)

    @property
    def run_log_path(self) -> Path | None:
        return self.log_dir / f"run{self.suffix}.csv" if self.log_dir is not None else None

    @property
    def recording(self) -> bool:
        """A run log is open (``open`` was called with a log directory)."""
        return self._out is not None

    @property
    def due_t_s(self) -> float | None:
        """t_k of the rows waiting for their sample, None if none wait."""
        return self._due[0] if self._due is not None else None

    def open(self) -> None:
        """Create ``run.csv`` and ``latency.csv`` (with their headers); nothing without a log dir."""
        if self.log_dir is None:
            return
        self._out = RunLogWriter(self.log_dir / f"run{self.suffix}.csv")
        self._lat_file = open(self.log_dir / f"latency{self.suffix}.csv", "w", buffering=1)
        self._lat_file.write(",".join(LATENCY_COLUMNS) + "\n")

    def roll(self, run: int) -> None:
        """A new run from t = 0 (START again): the files of the run before become
        ``run.<run>.csv`` and ``latency.<run>.csv``; ``run.csv`` and ``metrics.json`` are the new run's."""
        if self.log_dir is None or self._out is None:
            return
        self.close()
        for stem in ("run", "latency"):
            path = self.log_dir / f"{stem}{self.suffix}.csv"
            path.replace(self.log_dir / f"{stem}{self.suffix}.{run}.csv")
        self.open()

    def due(self, t_k: float, t_ref: float, rows: Mapping[int, DueRow]) -> None:
        """Step k's rows (sysid -> (row, predicted view, bytes)), written once its t_k sample is in."""
        self._due = (t_k, t_ref, rows)

    def flush_due(self, links: Mapping[int, MavlinkLink], formation: Formation, heard: Mapping[int, NeighbourData],
                  wait_s: float) -> None:
        """The steps stop (hold, land, the end): wait (at most ``wait_s`` for all vehicles together)
        for the last step's t_k sample, log it."""
        if self._due is None:
            return
        end = time.monotonic() + wait_s
        for link in links.values():
            try:
                link.wait_telemetry_after(self._due[0] - 1e-4, max(0.0, end - time.monotonic()))
            except (LinkError, RuntimeError) as e:  # a vanished vehicle: its row gets the predicted state
                log.debug("last row: %s", e)
        self.write_due(links, formation, heard)

    def write_due(self, links: Mapping[int, MavlinkLink], formation: Formation,
                  heard: Mapping[int, NeighbourData]) -> None:
        """Log the last step's rows with each vehicle's state measured at its t_k (the sample
        stamped t_k, as the offline runner logs; the predicted state if that datagram was
        lost), so live and offline logs compare at the same instants."""
        if self._due is None:
            return
        t_k, t_ref, rows = self._due
        self._due = None
        views, snaps = {}, {}
        for s, (_row, pv, _n) in rows.items():
            snap = snaps[s] = links[s].telemetry_at(t_k)  # (its rotors and P4 time: the latest)
            views[s] = view_of(snap, self.model) if snap is not None else pv
        lead = views.get(self.leader_id)
        if lead is None and self.leader_id in heard:  # a follower-only process: the leader's t_k message
            p_lead = advance_neighbour(heard[self.leader_id], t_k - heard[self.leader_id].t_s).x_tr[:3]
        else:
            p_lead = lead.p_enu_m if lead is not None else np.full(3, math.nan)
        for s, (entry, _pv, nbytes) in rows.items():
            v, euler_ref = views[s], entry.euler_ref_rad
            if entry.leader and entry.target_enu_m is not None:
                target = entry.target_enu_m
                err, att = float(np.linalg.norm(v.p_enu_m - target)), angle_error_rad(v.euler_rad, euler_ref)
            else:
                target = p_lead + formation.slot(s)
                err = float(np.linalg.norm(v.p_enu_m - target))
                att = angle_error_rad(v.euler_rad, lead.euler_rad) if lead is not None else math.nan
            self._on_error(s, err, target)
            if self._out is None:
                continue
            sn = snaps[s] or links[s].telemetry()
            w = np.array(sn.rotor_rad_s) if sn is not None and sn.rotor_rad_s is not None else np.full(4, math.nan)
            lower = sn.p4_solve_ms if sn is not None and sn.p4_solve_ms is not None else math.nan  # P4, onboard
            role = "leader" if entry.leader else "follower"
            self._out.write(make_row(t_ref, s, role, v, w, float(np.min(w)), float(np.max(w)), target, euler_ref,
                                     err, att, entry.solve_s, lower, entry.status, entry.fallback, nbytes))
        if self._out is not None:
            self._out.flush_step()

    def latency(self, t_k: float, sysid: int, t_sample_s: float, at_vehicle_s: float, acting_s: float) -> None:
        """One setpoint's line of ``latency.csv`` (sim s in, ms out; see LATENCY_COLUMNS)."""
        if self._lat_file is not None:
            self._lat_file.write(f"{t_k!r},{sysid},{1e3 * (at_vehicle_s - t_sample_s)!r},{1e3 * acting_s!r},"
                                 f"{1e3 * (at_vehicle_s - t_k)!r}\n")

    def write_faults(self, outcome: Mapping[str, Any]) -> None:
        """``faults.json``: the run's events and faults so far (atomically; nothing without a log dir)."""
        if self.log_dir is not None:
            write_metrics(self.log_dir / f"faults{self.suffix}.json", outcome)

    def close(self) -> None:
        """Close both files (the run log first: ``write_metrics`` reads it back)."""
        if self._out is not None:
            self._out.close()
        if self._lat_file is not None:
            self._lat_file.close()

    def write_metrics(self, *, scenario: str, info: str, duration_s: float,
                      omega_limits_rad_s: tuple[float, float], timing: StepTiming, control_steps: int,
                      timed: Mapping[int, bool], counters: Mapping[str, Any]) -> None:
        """``metrics.json`` (docs/metrics.md) from the closed run log, with the live extras: the
        setpoints' timing (``timing``), which vehicles took timed setpoints, and the service's
        ``counters`` (appended as given)."""
        path = self.run_log_path
        assert path is not None and self.log_dir is not None, "write_metrics needs a log directory"
        rlog = read_run_log(path)
        tm, T = timing, timing.sample_s
        late = np.array(tm.step_late_s) * 1e3
        extra = {"live": True, "control_steps": control_steps,
                 # sample -> setpoint acting at the vehicle (with timed setpoints: the lead D, or later if late)
                 "latency_ms": summary_ms(np.array(tm.applied_s) * 1e3),
                 # sample -> setpoint at the vehicle: solve + link (what D must cover)
                 "transport_ms": summary_ms(np.array(tm.transport_s) * 1e3),
                 "timed_setpoints": sorted(s for s, on in timed.items() if on),
                 "setpoint_offset_from_t_k_ms": summary_ms(np.array(tm.offset_s) * 1e3),
                 # per step, how long after t_k its last setpoint reached its vehicle (0 = on time)
                 "control_step_late_ms": summary_ms(late),
                 "control_steps_late_fraction": {
                     f"over_{f:g}T": float(np.mean(late > f * T * 1e3)) if len(late) else None
                     for f in (0.1, 0.5, 1.0)},
                 **counters}
        if self.leader_id in rlog.vehicles:
            metrics = compute_metrics(rlog, scenario=scenario, info=info, duration_s=duration_s,
                                      omega_limits_rad_s=omega_limits_rad_s, extra=extra)
        else:  # a follower-only process of a spread swarm: its followers' part of docs/metrics.md
            metrics = {"scenario": scenario, "info": info, "duration_s": duration_s,
                       "leader": None, "followers": [follower_entry(s, rlog.vehicles[s])
                                                     for s in sorted(rlog.vehicles)], **extra}
        write_metrics(self.log_dir / f"metrics{self.suffix}.json", metrics)



def rebuild_metrics(log_dir: Path, suffix: str = "", *, scenario: str | None = None, info: str | None = None,
                    duration_s: float | None = None, omega_limits_rad_s: tuple[float, float] = (0.0, 600.0),
                    extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``metrics<suffix>.json`` again from ``run<suffix>.csv`` (and ``latency<suffix>.csv``,
    ``faults<suffix>.json`` when there), e.g. after a SIGKILL left none: what the run log holds,
    without the counters only the live service knew. Returns (and writes) the metrics."""
    log_dir = Path(log_dir)
    old_path = log_dir / f"metrics{suffix}.json"
    old: dict[str, Any] = {}
    if old_path.exists():
        try:
            old = json.loads(old_path.read_text())
        except (OSError, ValueError):
            old = {}
    rlog = read_run_log(log_dir / f"run{suffix}.csv")
    if not rlog.vehicles:
        raise ValueError(f"{log_dir / f'run{suffix}.csv'}: no complete row to compute metrics from")
    span = max(float(c["t_s"][-1]) for c in rlog.vehicles.values()) if rlog.vehicles else 0.0
    scenario = scenario or old.get("scenario") or log_dir.name
    info = info or old.get("info") or "full"
    duration_s = duration_s if duration_s is not None else float(old.get("duration_s") or span)
    more: dict[str, Any] = {"live": True, "rebuilt_from_run_log": True,
                            "control_steps": max(len(c["t_s"]) for c in rlog.vehicles.values())}
    lat = log_dir / f"latency{suffix}.csv"
    if lat.exists():
        cols = _read_latency(lat)
        more["latency_ms"] = summary_ms(cols["latency_ms"])
        more["transport_ms"] = summary_ms(cols["transport_ms"])
        more["setpoint_offset_from_t_k_ms"] = summary_ms(cols["offset_from_t_k_ms"])
    faults = log_dir / f"faults{suffix}.json"
    if faults.exists():
        try:
            more.update(json.loads(faults.read_text()))
        except ValueError as e:
            log.warning("%s unreadable: %s", faults, e)
    more.update(extra or {})
    if any(c["role"][0] == "leader" for c in rlog.vehicles.values() if len(c["role"])):
        metrics = compute_metrics(rlog, scenario=scenario, info=info, duration_s=duration_s,
                                  omega_limits_rad_s=omega_limits_rad_s, extra=more)
    else:
        metrics = {"scenario": scenario, "info": info, "duration_s": duration_s, "leader": None,
                   "followers": [follower_entry(s, rlog.vehicles[s]) for s in sorted(rlog.vehicles)], **more}
    write_metrics(old_path, metrics)
    return metrics


def _read_latency(path: Path) -> dict[str, np.ndarray]:
    """latency.csv's columns (a torn last line of a killed run is skipped)."""
    rows: list[list[float]] = []
    with open(path) as f:
        header = f.readline().strip().split(",")
        if tuple(header) != LATENCY_COLUMNS:
            raise ValueError(f"{path}: not a mavswarm latency log (columns differ)")
        for line in f:
            parts = line.strip().split(",")
            if len(parts) != len(LATENCY_COLUMNS):
                continue
            try:
                rows.append([float(p) for p in parts])
            except ValueError:
                continue
    a = np.array(rows, dtype=float).reshape(-1, len(LATENCY_COLUMNS))
    return {c: a[:, k] for k, c in enumerate(LATENCY_COLUMNS)}
