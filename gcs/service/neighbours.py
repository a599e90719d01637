"""What an agent hears of its neighbours: bus messages -> NeighbourData, and the inbox the
Zenoh thread fills and the control thread reads (the paper's synchronous scheme)."""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable, Collection, Mapping
from typing import cast

import numpy as np

from gcs.control.follower_mpc import InfoPattern, NeighbourData
from gcs.links.impair import DelayLine, FaultSchedule, Impairer
from gcs.links.wire import StateFull, StateLimited

__all__ = ["neighbour_data", "merge_heard", "Inbox", "StateMessage"]

StateMessage = StateFull | StateLimited


def neighbour_data(msg: StateMessage, info: InfoPattern) -> NeighbourData:
    """A decoded state message as the follower MPC takes it (a P2 plan or P3 first input)."""
    if isinstance(msg, StateFull):
        plan = np.array(msg.plan_tr_m_s2) if info is InfoPattern.FULL else np.array(msg.u_tr_first_m_s2)
    else:
        plan = np.array(msg.u_tr_first_m_s2)
    return NeighbourData(msg.sysid, np.array(msg.x_tr), plan, msg.t_sim_s)


def merge_heard(table: dict[int, NeighbourData], msgs: Mapping[int, StateMessage], info: InfoPattern) -> None:
    """Keep in ``table`` each sender's newest data of ``msgs`` (what it holds stays when a
    sender falls silent: its data ages)."""
    for j, m in msgs.items():
        if j not in table or m.t_sim_s >= table[j].t_s:
            table[j] = neighbour_data(m, info)


class Inbox:
    """Each agent's last few state messages; thread-safe (the bus's thread puts).

    With a :class:`~gcs.links.impair.FaultSchedule` whose neighbour links are impaired, each
    hosted ``receiver`` also gets its own copy of what reaches it: every message is lost,
    delayed (simulated seconds, on ``sim_clock``) or cut by a partition per sender -> receiver
    link, drawn from the schedule's seed (docs/faults.md). ``before(t_k)`` is what arrived
    unimpaired (the run log's view), ``before(t_k, receiver)`` what that agent heard."""

    def __init__(self, depth: int = 4, schedule: FaultSchedule | None = None, receivers: Collection[int] = (),
                 sim_clock: Callable[[], float] | None = None, scenario_clock: Callable[[], float] | None = None
                 ) -> None:
        self._depth = depth
        self._lock = threading.Lock()
        self._msgs: dict[int, collections.deque[StateMessage]] = {}
        impaired = schedule is not None and schedule.neighbour_active and bool(receivers)
        self._schedule = schedule if impaired else None
        self._receivers = frozenset(receivers) if impaired else frozenset()
        self._sim_clock = sim_clock or (lambda: 0.0)
        self._scenario_clock = scenario_clock or (lambda: 0.0)
        self._heard: dict[int, dict[int, collections.deque[StateMessage]]] = {r: {} for r in self._receivers}
        self._line = DelayLine()  # (receiver, message) due at a sim time
        self._impairers: dict[tuple[int, int], Impairer] = {}
        self.lost = 0  # messages a simulated neighbour link lost (or a partition cut)

    @property
    def impaired(self) -> bool:
        return self._schedule is not None

    def put(self, msg: StateMessage) -> None:
        with self._lock:
            self._msgs.setdefault(msg.sysid, collections.deque(maxlen=self._depth)).append(msg)
            if self._schedule is None:
                return
            now, t_sc = self._sim_clock(), self._scenario_clock()
            for r in self._receivers:
                if r == msg.sysid:
                    continue
                imp = self._schedule.neighbour_at(t_sc, msg.sysid, r)
                key = (msg.sysid, r)
                if key not in self._impairers:
                    self._impairers[key] = Impairer(f"{self._schedule.seed}:neighbour:{msg.sysid}->{r}")
                delay = self._impairers[key].fate(imp) if imp is not None else None
                if delay is None:
                    self.lost += 1
                elif delay <= 0.0:
                    self._deliver(r, msg)
                else:
                    self._line.put(now + delay, (r, msg))

    def _deliver(self, receiver: int, msg: StateMessage) -> None:
        self._heard[receiver].setdefault(msg.sysid, collections.deque(maxlen=self._depth)).append(msg)

    def last_seq(self, sysid: int) -> int | None:
        """The sequence number of agent ``sysid``'s latest state (its count of states published)."""
        with self._lock:
            msgs = self._msgs.get(sysid)
            return msgs[-1].seq if msgs else None

    def stamps(self, sysid: int) -> list[float]:
        with self._lock:
            return [m.t_sim_s for m in self._msgs.get(sysid, ())]

    def before(self, t_k: float, receiver: int | None = None) -> dict[int, StateMessage]:
        """Each agent's latest message stamped before t_k: what it published at t_{k-1} (or
        earlier), also when another process already published its step k (all processes step
        on one grid). ``receiver``: what reached that hosted agent (impaired links)."""
        with self._lock:
            if receiver is not None and self._schedule is not None:
                for item in self._line.pop_due(self._sim_clock()):
                    r, due = cast(tuple[int, StateMessage], item)
                    self._deliver(r, due)
                store = self._heard.get(receiver, {})
            else:
                store = self._msgs
            out = {}
            for j, msgs in store.items():
                m = next((m for m in reversed(msgs) if m.t_sim_s < t_k - 1e-6), None)
                if m is not None:
                    out[j] = m
            return out

    def clear(self) -> None:
        """Forget every message (a new run from t = 0: the last run's plans are not its neighbours')."""
        with self._lock:
            self._msgs.clear()

    def callback(self) -> Callable[[StateMessage], None]:
        return self.put
