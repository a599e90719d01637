"""What a run cost in real time: each vehicle's real-time factor, and this process's CPU.

A vehicle's real-time factor over the run is the simulated time it advanced between the
first and the last control step's samples, over the wall time between their arrivals, over
the speed-up asked for (1.0: as fast as asked; below: the swarm slowed down, e.g. lockstep
waiting for a late solve or a starved vehicle host). The process's CPU is its CPU time over
the same wall span, in percent of one core; so is that of every other process named to it
by kind (the vehicle hosts a demo started, say). docs/metrics.md, "Real time and CPU".
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import psutil

from gcs.links.mavlink.telemetry import VehicleTelemetry

__all__ = ["RunClock", "MIN_SPAN_WALL_S"]

MIN_SPAN_WALL_S = 1.0  # a vehicle's factor needs samples at least this far apart


@dataclass
class RunClock:
    """Notes every step's samples; ``figures`` gives the metrics.json entries."""

    first: dict[int, tuple[float, float]] = field(default_factory=dict)  # sysid -> (sim s, wall s)
    last: dict[int, tuple[float, float]] = field(default_factory=dict)
    cpu_first_s: float | None = None
    wall_first_s: float | None = None
    others: Mapping[str, tuple[int, ...]] = field(default_factory=dict)  # kind -> pids, e.g. "vehicle_host"
    _others_first: dict[str, float] = field(default_factory=dict)

    def note(self, snaps: Mapping[int, VehicleTelemetry]) -> None:
        """One step's samples (their stamps and arrival times)."""
        if self.cpu_first_s is None:
            self.cpu_first_s, self.wall_first_s = time.process_time(), time.monotonic()
            self._others_first = {kind: _cpu_s(pids) for kind, pids in self.others.items()}
        for s, sn in snaps.items():
            entry = (sn.t_sim_s, sn.received_wall_s)
            self.first.setdefault(s, entry)
            self.last[s] = entry

    def factors(self, speedup: float) -> dict[int, float]:
        """sysid -> its real-time factor over the run (vehicles sampled long enough)."""
        out = {}
        for s, (t0, w0) in self.first.items():
            t1, w1 = self.last[s]
            if w1 - w0 >= MIN_SPAN_WALL_S:
                out[s] = (t1 - t0) / (w1 - w0) / speedup
        return out

    def figures(self, speedup: float) -> dict[str, Any]:
        """``real_time_factor`` (min, median over the vehicles, and how many) and this process's
        ``cpu`` entry (``service``: percent of one core over the run)."""
        f = self.factors(speedup)
        rtf = {"min": min(f.values()) if f else None, "median": statistics.median(f.values()) if f else None,
               "vehicles": len(f)}
        cpu: dict[str, float | None] = {"service": None, **{kind: None for kind in self.others}}
        if self.cpu_first_s is not None and self.wall_first_s is not None:
            wall = time.monotonic() - self.wall_first_s
            if wall > 0.0:
                cpu["service"] = 100.0 * (time.process_time() - self.cpu_first_s) / wall
                for kind, pids in self.others.items():
                    cpu[kind] = 100.0 * (_cpu_s(pids) - self._others_first[kind]) / wall
        count = {"service": 1, **{kind: len(pids) for kind, pids in self.others.items()}}
        return {"real_time_factor": rtf,
                "cpu": {kind: {"processes": count[kind],
                               "percent": None if v is None or not math.isfinite(v) else round(v, 2)}
                        for kind, v in cpu.items()}}


def _cpu_s(pids: tuple[int, ...]) -> float:
    """The CPU seconds (user + system) these processes used so far (NaN once one is gone)."""
    total = 0.0
    for pid in pids:
        try:
            t = psutil.Process(pid).cpu_times()
        except psutil.Error:
            return math.nan
        total += t.user + t.system
    return total
