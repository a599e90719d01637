"""When the formation service samples its vehicles, and when its setpoints act: the lead D
(with lockstep 0: the sample at t_k itself, while the vehicles wait for u_k; else, or while
samples get lost, a whole number of telemetry periods covering the recent transport time:
20 ms, or the lean period a big swarm is asked for, gcs.service.streams), the step grid
t_0 lies on, and what every setpoint measured (docs/architecture.md, "Threads and time").
No sockets and no clocks here: the service passes simulated times in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["TELEMETRY_PERIOD_S", "SAMPLE_GRID_S", "MAX_AHEAD_S", "StepTiming"]

TELEMETRY_PERIOD_S = 0.02  # the vehicles' default 50 Hz position/attitude streams (sim time)
SAMPLE_GRID_S = 0.04  # the telemetry grid (20 ms) and P4's 40 ms samples
MARGIN_WALL_S = 0.003  # scheduling slack on top of the measured transport (wall seconds)
FIRST_GUESS_WALL_S = 0.008  # transport assumed before any is measured (solve + two hops, wall)
WINDOW = 40  # recent transport times the lead is judged on
MAX_AHEAD_S = 0.4  # below the vehicles' COM_OF_LOSS_T (0.5 s): a timed setpoint further ahead acts on arrival


@dataclass
class StepTiming:
    """The lead D and the step grid, and what every step's setpoints measured (sim s)."""

    sample_s: float  # T
    telemetry_period_s: float = TELEMETRY_PERIOD_S  # the position/attitude streams' period (sim s)
    transport_s: list[float] = field(default_factory=list)  # sample stamp -> setpoint at the vehicle
    _recent: list[float] = field(default_factory=list)  # the transport times the lead adapts to
    cold_solve_wall_s: float = 0.0  # the slowest solver's first (cold) solve, measured at warm-up
    applied_s: list[float] = field(default_factory=list)  # sample stamp -> setpoint acting
    offset_s: list[float] = field(default_factory=list)  # setpoint at the vehicle - t_k (> 0: late)
    step_late_s: list[float] = field(default_factory=list)  # per step: its latest setpoint past t_k, >= 0
    _step: list[float] = field(default_factory=list)
    late_samples: int = 0  # samples not in by t_k + slack (lost, late): the vehicle's latest was used
    exact: bool = False  # lockstep: sample at t_k (D = 0) while no sample was lost in the last WINDOW steps
    _steps: int = 0
    _lost_at: int = -WINDOW  # the step of the latest lost sample

    def lead_s(self, sim_rate: float, rtt_s: float | None, first: bool = False) -> float:
        """D: a whole number of telemetry periods covering the recent transport p95 + margin.
        ``first``: the first step after START/RESUME: its solves are cold (P1's first takes
        tens of ms, iterated to convergence from hover), so its lead covers twice the cold
        solve measured at warm-up, and at least T/2 (at rest on the ground nothing is
        predicted; in the air the prediction is good over that long).

        ``exact`` (lockstep), not the first step: 0, the sample at t_k. The vehicles wait at
        t_k for u_k, so nothing is predicted and a live run flies what the offline runner
        flies (the transport costs real time, not fidelity). While samples get lost (one in
        the last WINDOW steps) the lead is as without: a vehicle that waits at t_k sends no
        later sample, so each lost one would hold it for the lockstep sample wait."""
        if self.exact and not first and self._steps - self._lost_at >= WINDOW:
            return 0.0
        period = self.telemetry_period_s
        most = max(1, int(math.floor(0.5 * self.sample_s / period + 1e-9)))
        if first:
            need = (2.0 * self.cold_solve_wall_s + FIRST_GUESS_WALL_S + MARGIN_WALL_S) * sim_rate
            n = max(most, int(math.ceil(need / period - 1e-9)))
            return min(n, int(math.floor(MAX_AHEAD_S / period + 1e-9))) * period
        if self._recent:
            need = float(np.percentile(self._recent[-WINDOW:], 95))
        else:
            need = ((rtt_s or 0.0) + FIRST_GUESS_WALL_S) * sim_rate
        need += MARGIN_WALL_S * sim_rate
        n = min(most, max(1, int(math.ceil(need / period - 1e-9))))
        return n * period

    @property
    def grid_s(self) -> float:
        """t_0 lies on multiples of this: the shortest whole number of steps T that is also a
        multiple of the sample grid and of the telemetry period (0.6 s for T = 0.3 s). Every
        t_k is then on the vehicles' telemetry and P4 grids, and every process of a spread
        swarm steps at the same instants, whenever it started."""
        for n in range(1, 101):
            qs = (n * self.sample_s / SAMPLE_GRID_S, n * self.sample_s / self.telemetry_period_s)
            if all(abs(q - round(q)) < 1e-6 for q in qs):
                return round(n * self.sample_s, 9)
        return SAMPLE_GRID_S

    def first_step_at(self, now_sim_s: float, lead_s: float, sim_rate: float) -> float:
        """t_0: the first point of the step grid whose sample (t_0 - D) is still to come."""
        earliest = now_sim_s + lead_s + MARGIN_WALL_S * sim_rate
        g = self.grid_s
        return round(math.ceil(earliest / g - 1e-9) * g, 6)

    def transport_hat_s(self) -> float:
        """The median recent transport time (what an untimed vehicle's sample is predicted by)."""
        return float(np.median(self._recent)) if self._recent else 0.0

    def rate_changed(self, factor: float) -> None:
        """The vehicles' speed-up changed by ``factor``: a wall-clock transport now lasts that
        many more sim seconds, so the lead adapts at once, not over the next WINDOW steps."""
        self._recent = [t * factor for t in self._recent]

    def begin_step(self) -> None:
        self._step = []
        self._steps += 1

    def sample_lost(self) -> None:
        """A vehicle's sample was not in (lost, late): its latest was used."""
        self.late_samples += 1
        self._lost_at = self._steps

    def note(self, t_k: float, t_sample_s: float, at_vehicle_s: float, timed: bool, first: bool = False) -> float:
        """One setpoint: sampled at ``t_sample_s``, due at ``t_k``, at the vehicle (TIMESYNC
        estimate) at ``at_vehicle_s``; returns its end-to-end latency (sample -> acting). A
        first step's (cold) transport is recorded but not adapted to."""
        transport = max(0.0, at_vehicle_s - t_sample_s)
        if not first:
            self._recent.append(transport)
            del self._recent[:-WINDOW]
        acting = max(at_vehicle_s, t_k) if timed else at_vehicle_s
        self.transport_s.append(transport)
        self.applied_s.append(max(0.0, acting - t_sample_s))
        self.offset_s.append(at_vehicle_s - t_k)
        self._step.append(at_vehicle_s - t_k)
        return self.applied_s[-1]

    def end_step(self) -> None:
        if self._step:
            self.step_late_s.append(max(0.0, max(self._step)))
