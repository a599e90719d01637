"""The launcher's side of a live run (``mavswarm demo``): it watches the vehicle hosts, tells the
service which vehicles' processes exited, gives the link proxy the scenario's t = 0, and
carries out the ``[[fault]]`` tables aimed at vehicles (SIGKILL, or SIGSTOP then SIGCONT, to
the vehicle's own host process) at their scenario time (docs/faults.md).
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from typing import Protocol

from gcs.faults import FaultKind, FaultPlan, FaultRecord, FaultTarget, ProcessFault
from gcs.service.outcome import RunOutcome
from sitl.launcher import Swarm

__all__ = ["FaultRunner"]

log = logging.getLogger(__name__)

_PERIOD_S = 0.02


class _Service(Protocol):
    outcome: RunOutcome

    def scenario_time(self) -> float: ...

    @property
    def scenario_t0_sim(self) -> float | None: ...

    def vehicles_gone(self, sysids: tuple[int, ...], why: str) -> None: ...

    def write_fault_log(self) -> None: ...

    def sim_now(self, default: float) -> float: ...


class FaultRunner:
    """A thread beside the service; ``start()``, ``stop()`` (which also SIGCONTs what it stopped)."""

    def __init__(self, plan: FaultPlan, swarm: Swarm, service: _Service, speedup: float) -> None:
        self.swarm, self.service, self.speedup = swarm, service, max(0.1, float(speedup))
        self.pending = list(plan.of(FaultTarget.VEHICLE))
        self.exits: list[str] = []  # what the launcher reported
        self._conts: list[tuple[float, int, FaultRecord]] = []  # (wall time, pid, record)
        self._t0: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-runner", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        for _, pid, _rec in self._conts:  # nothing stays stopped
            _signal(pid, signal.SIGCONT)
        self._conts.clear()

    def _run(self) -> None:
        while not self._stop.wait(_PERIOD_S):
            for e in self.swarm.poll():
                text = e.describe()
                self.exits.append(text)
                log.error("%s: the others fly on", text)
                self.service.vehicles_gone(e.sysids, text)
            t0 = self.service.scenario_t0_sim
            if t0 is not None and (self._t0 is None or abs(t0 - self._t0) > 1e-6):
                self._t0 = t0
                self.swarm.set_scenario_t0(t0)
            now = time.monotonic()
            for due in [c for c in self._conts if c[0] <= now]:
                self._conts.remove(due)
                _signal(due[1], signal.SIGCONT)
                due[2].effect.append(f"SIGCONT to pid {due[1]}")
            if t0 is None:
                continue
            t_s = self.service.scenario_time()
            while self.pending and self.pending[0].t_s <= t_s + 1e-9:
                self._carry_out(self.pending.pop(0), t_s)

    def _carry_out(self, f: ProcessFault, t_s: float) -> None:
        assert f.sysid is not None
        pid = self.swarm.pids.get(f.sysid)
        record = self.service.outcome.fault(FaultRecord(f.describe(), t_s, "the launcher (a signal to the "
                                                        "vehicle's host process)", self.service.sim_now(float("nan")),
                                                        frozenset({f.sysid})))
        if pid is None:
            record.effect.append("not carried out: the vehicle has no process")
        elif f.kind is FaultKind.KILL:
            _signal(pid, signal.SIGKILL)
            record.effect.append(f"SIGKILL to pid {pid}")
        else:
            _signal(pid, signal.SIGSTOP)
            record.effect.append(f"SIGSTOP to pid {pid}")
            self._conts.append((time.monotonic() + (f.duration_s or 0.0) / self.speedup, pid, record))
        self.service.write_fault_log()


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        log.warning("pid %d is gone (%s not sent)", pid, signal.Signals(sig).name)
