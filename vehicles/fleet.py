"""N simulated vehicles on one physics clock: batched plants, autopilots woken only when due.

What one ``mavswarm vehicle`` runs (a plant stepped at 250 Hz by its onboard autopilot),
for many vehicles at once and without the per-step Python cost of each:

- physics: one :class:`~vehicles.batch.BatchPlant` per (dynamics model, parameter set), so
  a step is one compiled call for all vehicles of a kind;
- autopilots: updated only at the steps where :attr:`vehicles.autopilot.Autopilot.wake_s`
  has come or the vehicle's ground contact changed (which is exactly the same as updating
  at every step); between those their last rotor command is held;
- views (:class:`~vehicles.dynamics.KinematicView`) are built on demand, once per step.

The caller owns time: :meth:`Fleet.step` advances every vehicle by one physics step
(``DT_S``) and commands go in through :meth:`Fleet.handle` at the present step's time.
:attr:`Fleet.deaf_s` (the caller adds to it) is the simulated time in which the vehicles could
not have heard anything; their failsafe timers leave it out (:mod:`vehicles.autopilot`).
Used by the vehicle host (:mod:`vehicles.host`) and the offline runner (:mod:`sitl.offline`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from vehicles.autopilot import Autopilot
from vehicles.autopilot_config import AutopilotConfig
from vehicles.batch import BatchPlant
from vehicles.commands import Reply
from vehicles.dynamics import DynamicsModel, KinematicView
from vehicles.params import PAPER_QUAD, QuadParams
from vehicles.timebase import DT_S

__all__ = ["FleetVehicle", "Fleet"]


@dataclass(frozen=True)
class FleetVehicle:
    """One vehicle of a fleet: where it starts (ENU, at rest) and what it is."""

    p_enu_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    model: DynamicsModel = DynamicsModel.PAPER
    params: QuadParams = PAPER_QUAD
    config: AutopilotConfig = field(default_factory=AutopilotConfig)

    def __post_init__(self) -> None:
        p = tuple(float(v) for v in self.p_enu_m)
        if len(p) != 3 or not all(np.isfinite(p)) or not np.isfinite(self.yaw_rad):
            raise ValueError(f"a vehicle needs a finite ENU position and yaw, got {self.p_enu_m!r}, {self.yaw_rad!r}")
        if p[2] < 0.0:
            raise ValueError(f"a vehicle cannot start below the ground (z = {p[2]} m)")
        object.__setattr__(self, "p_enu_m", p)
        object.__setattr__(self, "model", DynamicsModel(self.model))


class Fleet:
    """Vehicles ``0..N-1`` (in the order given), stepped together from ``start_tick``."""

    def __init__(self, vehicles: Sequence[FleetVehicle], start_tick: int = 0, *,
                 cache_dir: str | None = None, timer: Callable[[], float] | None = None) -> None:
        """``timer`` (e.g. ``time.perf_counter``) times each P4 solve call (see :class:`Autopilot`)."""
        if not vehicles:
            raise ValueError("a fleet needs at least one vehicle")
        self.tick = int(start_tick)
        self.autopilots = [Autopilot(v.params, v.config, timer=timer) for v in vehicles]
        kinds: dict[tuple[DynamicsModel, QuadParams], list[int]] = {}
        for i, v in enumerate(vehicles):
            kinds.setdefault((v.model, v.params), []).append(i)
        self._batches: list[BatchPlant] = []
        self._members: list[np.ndarray] = []  # per batch: the fleet indices of its rows
        self._where: list[tuple[int, int]] = [(0, 0)] * len(vehicles)
        for g, ((model, params), idx) in enumerate(kinds.items()):
            self._batches.append(BatchPlant.at_rest(params, model, [(vehicles[i].p_enu_m, vehicles[i].yaw_rad)
                                                                     for i in idx], cache_dir=cache_dir))
            self._members.append(np.array(idx))
            for r, i in enumerate(idx):
                self._where[i] = (g, r)
        n = len(vehicles)
        self._cmd = [np.zeros((b.n_vehicles, 4)) for b in self._batches]
        self.on_ground = np.zeros(n, dtype=bool)  # per vehicle, after the last step
        self._gather_ground()
        self._seen_ground = ~self.on_ground  # forces every autopilot's first update
        self._wake = np.full(n, -np.inf)
        self._next_wake = -np.inf  # min(self._wake), kept up to date
        self._none = np.zeros(0, dtype=np.intp)
        self._views: dict[int, KinematicView] = {}
        self.updates = 0  # autopilot updates run so far (a cost figure)
        self.deaf_s = 0.0  # simulated s stepped that nobody could be heard in (a host replaying a stall)

    def __len__(self) -> int:
        return len(self.autopilots)

    @property
    def t_s(self) -> float:
        """Simulated time of the present step."""
        return self.tick * DT_S

    @property
    def compiled(self) -> bool:
        return all(b.compiled for b in self._batches)

    def model(self, i: int) -> DynamicsModel:
        return self._batches[self._where[i][0]].model

    def state(self, i: int) -> np.ndarray:
        """Vehicle ``i``'s state vector (a view; see :mod:`vehicles.dynamics` for the layout)."""
        g, r = self._where[i]
        return self._batches[g].x[r]

    def view(self, i: int) -> KinematicView:
        v = self._views.get(i)
        if v is None:
            g, r = self._where[i]
            v = self._views[i] = self._batches[g].view(r)
        return v

    def rotor_rad_s(self, i: int) -> np.ndarray:
        g, r = self._where[i]
        return self._batches[g].rotor_rad_s[r].copy()

    def rotors(self) -> np.ndarray:
        """Every vehicle's actual rotor speeds, (N, 4)."""
        if len(self._batches) == 1:
            return self._batches[0].rotor_rad_s
        out = np.empty((len(self), 4))
        for b, idx in zip(self._batches, self._members):
            out[idx] = b.rotor_rad_s
        return out

    def groups(self) -> list[tuple[DynamicsModel, np.ndarray, np.ndarray]]:
        """Per batch: its model, its states (rows, n) and the fleet indices of those rows."""
        return [(b.model, b.x, idx) for b, idx in zip(self._batches, self._members)]

    def handle(self, i: int, command: object) -> Reply:
        """Give vehicle ``i``'s autopilot a command or setpoint now (judged on the present state)."""
        ap = self.autopilots[i]
        ap.deaf_s = self.deaf_s
        ap.observe(self.t_s, self.view(i), bool(self.on_ground[i]))
        self._seen_ground[i] = self.on_ground[i]
        reply = ap.handle(self.t_s, command)
        self._wake[i] = self._next_wake = -np.inf
        return reply

    def gcs_heartbeat(self, i: int) -> None:
        self.autopilots[i].deaf_s = self.deaf_s
        self.autopilots[i].gcs_heartbeat(self.t_s)
        self._wake[i] = self._next_wake = -np.inf

    def set_config(self, i: int, config: AutopilotConfig) -> None:
        self.autopilots[i].config = config
        self._wake[i] = self._next_wake = -np.inf

    def due(self) -> np.ndarray:
        """Indices whose autopilot the next :meth:`step` updates."""
        t = self.t_s
        landed = self.on_ground != self._seen_ground
        if t < self._next_wake and not landed.any():
            return self._none
        return np.flatnonzero((self._wake <= t) | landed)

    def step(self) -> np.ndarray:
        """Update the autopilots that are due, then advance all physics by DT_S; returns the
        indices whose autopilot was updated (their events and P4 results may be new)."""
        t = self.t_s
        due = self.due()
        for i in due.tolist():
            g, r = self._where[i]
            b = self._batches[g]
            og = bool(self.on_ground[i])
            ap = self.autopilots[i]
            ap.deaf_s = self.deaf_s
            self._cmd[g][r] = ap.update(t, self.view(i), og, b.rotor_rad_s[r].copy())
            self._seen_ground[i] = og
            self._wake[i] = ap.wake_s
        if len(due):
            self._next_wake = float(self._wake.min())
        self.updates += len(due)
        for b, cmd in zip(self._batches, self._cmd):
            b.step(cmd)
        self.tick += 1
        self._views.clear()
        self._gather_ground()
        return due

    def _gather_ground(self) -> None:
        if len(self._batches) == 1:
            self.on_ground[:] = self._batches[0].on_ground
        else:
            for b, idx in zip(self._batches, self._members):
                self.on_ground[idx] = b.on_ground
