"""The service's part of a scenario's ``[[fault]]`` tables: kill or stop its agents and itself.

Called by the control loop at every turn with the scenario time (docs/faults.md, "Who
carries out what"):

- a fault on an agent this process flies alone (a spread swarm's ``mavswarm formation
  --agent S``), or on the service (the leader's process), is a real signal to this process:
  SIGKILL, or SIGSTOP with a small helper process that sends SIGCONT after ``duration_s``
  (simulated s, at the nominal speed-up); ``kill_in_process`` (``mavswarm demo``, whose
  process also holds the vehicle hosts) makes a service kill a dead stop instead: every
  socket closed at once, no landing, no parameter reset, which is all the vehicles can see
  of a SIGKILL;
- a fault on one of several agents of this process is carried out inside it: a killed agent
  stops for good (its vehicle gets no setpoint and no heartbeat, its liveliness token goes),
  a stopped one sends nothing (setpoints, bus) for ``duration_s``, as if frozen.

Loss windows and partitions are carried out by the link proxy and the neighbour inbox; the
leader's process records each in metrics.json when it begins and when it ends.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from typing import TYPE_CHECKING

from gcs.faults import FaultKind, FaultRecord, FaultTarget, ProcessFault
from gcs.links.impair import LossWindow, Partition
from gcs.service import lifecycle
from gcs.service.outcome import EventKind

if TYPE_CHECKING:
    from gcs.service.service import FormationService

__all__ = ["ServiceFaults", "ServiceKilled"]

log = logging.getLogger(__name__)


class ServiceKilled(Exception):
    """A [[fault]] killed the service in-process (``kill_in_process``): the run loop stops dead."""


class ServiceFaults:
    """The pending process faults this service carries out, and the agents it keeps frozen."""

    def __init__(self, svc: FormationService) -> None:
        hosted = frozenset(svc.hosted)
        plan = svc.config.faults
        mine = [f for f in plan.of(FaultTarget.AGENT, hosted)]
        if svc.leader_id in hosted:
            mine += plan.of(FaultTarget.SERVICE)
        self.pending = sorted(mine, key=lambda f: f.t_s)
        self.frozen: dict[int, float] = {}  # agent -> wall time it thaws
        links = plan.links
        windows: list[LossWindow | Partition] = [*links.windows, *links.partitions]
        self.link_faults = sorted(windows, key=lambda w: w.t0_s) if svc.leader_id in hosted else []
        self._link_open: list[tuple[LossWindow | Partition, FaultRecord]] = []

    def due(self, svc: FormationService, t_s: float) -> None:
        """Carry out every fault due at scenario time ``t_s``; thaw frozen agents."""
        now = time.monotonic()
        for s, until in list(self.frozen.items()):
            if now >= until:
                del self.frozen[s]
                svc.outcome.add(EventKind.FAULT, t_s, s, f"agent {s} thawed: it steps again")
        while self.pending and self.pending[0].t_s <= t_s + 1e-9:
            self._carry_out(svc, self.pending.pop(0), t_s)
        self._note_link_faults(svc, t_s)

    def _note_link_faults(self, svc: FormationService, t_s: float) -> None:
        """Record each loss window or partition as it begins, and its end in its effect."""
        for w, record in list(self._link_open):
            if t_s >= w.t1_s - 1e-9:
                self._link_open.remove((w, record))
                record.effect.append(f"over at t = {t_s:.2f} s")
                svc.write_fault_log()
        while self.link_faults and self.link_faults[0].t0_s <= t_s + 1e-9:
            w = self.link_faults.pop(0)
            about = w.agents if isinstance(w, LossWindow) else frozenset().union(*w.groups)
            by = "the neighbour inbox" if isinstance(w, Partition) or not w.mavlink else \
                "the link proxy" + (" and the neighbour inbox" if w.neighbour else "")
            record = svc.outcome.fault(FaultRecord(w.describe(), t_s, by, svc.sim_now(float("nan")), about))
            self._link_open.append((w, record))
            svc.write_fault_log()

    def _carry_out(self, svc: FormationService, f: ProcessFault, t_s: float) -> None:
        wall_s = (f.duration_s or 0.0) / max(0.1, svc.config.speedup_hint)
        alone = f.target is FaultTarget.SERVICE or set(svc.hosted) == {f.sysid}
        record = svc.outcome.fault(FaultRecord(f.describe(), t_s, "the service (in-process)" if not alone else
                                               "the service (a signal to its own process)",
                                               svc.sim_now(float("nan")),
                                               frozenset() if f.sysid is None else frozenset({f.sysid})))
        svc.write_fault_log()
        if alone and f.kind is FaultKind.KILL:
            if f.target is FaultTarget.SERVICE and svc.config.kill_in_process:
                record.effect.append("dead stop: every socket closed, no landing, no parameter reset")
                raise ServiceKilled(f.describe())
            log.critical("fault: SIGKILL to this process (pid %d)", os.getpid())
            os.kill(os.getpid(), signal.SIGKILL)
        if alone:  # STOP: a helper sends SIGCONT, then this process stops itself
            subprocess.Popen([sys.executable, "-c", "import os, signal, sys, time; time.sleep(float(sys.argv[2])); "
                              "os.kill(int(sys.argv[1]), signal.SIGCONT)", str(os.getpid()), repr(wall_s)],
                             stdin=subprocess.DEVNULL, close_fds=True)
            log.critical("fault: SIGSTOP to this process (pid %d) for %.2f s", os.getpid(), wall_s)
            t_wall = time.monotonic()
            os.kill(os.getpid(), signal.SIGSTOP)
            record.effect.append(f"SIGCONT after {time.monotonic() - t_wall:.2f} s wall")
            return
        assert f.sysid is not None
        if f.kind is FaultKind.STOP:
            self.frozen[f.sysid] = time.monotonic() + wall_s
            svc.setpoints.forget(f.sysid)  # nothing is sent for it meanwhile (the keep-alive too)
            return
        link = svc.links.get(f.sysid)
        lifecycle.withdraw(svc, f.sysid, EventKind.AGENT_LOST, f"agent {f.sysid} killed by a fault: its vehicle "
                                                                f"gets no setpoint and no heartbeat any more")
        if link is not None:
            link.close()  # its heartbeats stop, as with the process gone
