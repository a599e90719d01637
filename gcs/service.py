"""The formation service: the agents of :mod:`gcs.agents` flown over MAVLink and Zenoh.

What :func:`sitl.offline.run_offline` does in lock-step, this does live: each vehicle is a
``mavswarm vehicle`` process reached by a :class:`~gcs.links.mavlink_link.MavlinkLink`, and the
agents hear each other only through Zenoh (:class:`~gcs.links.zenoh_bus.ZenohBus`): every agent
publishes on its own ``agent/<sysid>/state`` key and every follower reads its neighbours from
the bus's latest-value table, also when they live in the same process. ``agents`` selects
which agents this process runs (all by default; ``mavswarm formation --agent S`` runs one).

One control loop steps every hosted agent (not a thread per agent): the solves are short
(P1 ~1 ms, P2/P3 ~0.1 ms) and Python threads would serialise on the GIL anyway; one loop
keeps the paper's synchronous scheme exact (at step k every follower uses what its
neighbours published at k-1: the bus table is read before anyone publishes at k) and
costs one wake-up per step instead of N.

Time. Steps follow the vehicles' simulated time: step k is due at t_k = t_0 + k T, and runs
as soon as every hosted vehicle's telemetry is stamped at or after t_k, so the loop runs as
fast as the vehicles' ``--speedup``. The first step is solved before the OFFBOARD switch
(the vehicle, armed in HOLD, remembers its setpoint), so u_0 acts from the switch on, as in
the offline runner from t = 0; t_0 is the switch.

Latency compensation: a setpoint computed from a sample stamped t_s acts from t_s + L
(telemetry age + solve + link, in sim time). Every step measures L (the link's TIMESYNC
estimate of the vehicle's sim time when the setpoint is sent, plus half the round trip,
minus the sample's stamp: ``latency.csv``, ``metrics.json`` ``latency_ms``). Before each
solve the expected L^ is the larger of the running median and what has already elapsed
since the sample plus the median solve time (capped at T; zero on the ground, which the
models do not know). The sample is predicted forward by L^ with the model (the leader's
12-state eq. (1)-(4) under the rotor speeds being applied; a follower's x_tr under its
commanded u_tr), the leader's reference is read at t_ref + L^, and a follower's neighbour
states are moved by L^ along their first planned input so that it compares positions at
one time.

Staleness. Ages are sim time: the follower's own vehicle clock minus the message's stamp
(the sender's vehicle clock; the swarm's one epoch makes them comparable). A neighbour
whose data is older than ``stale_after_samples`` T is reported (log, telemetry failsafe
NEIGHBOUR_STALE) while its last plan is extrapolated (``FollowerMpc.solve(now_s=)`` ages it
by whole samples); older than ``hold_after_samples`` T the follower is put in HOLD over
MAVLink and stops sending setpoints. It recovers by itself: once every neighbour is younger
than the stale age again, it solves, streams that setpoint (the vehicle in HOLD keeps it)
and then switches back to OFFBOARD, as PX4 requires (:func:`gcs.service_support.freshness`).

A process without the leader (a spread swarm) does not arm until every neighbour of its
followers (and the leader) has been heard FRESH relative to its own vehicle's clock
(``fresh_timeout_s`` wall, then exit code 1 with the ages): a late starter may find old
messages in the bus table, and judging those would hold it at its first step. Its step
solved before the OFFBOARD switch never holds. It finishes like the leader's process: after
the scenario's steps, or as soon as the leader's liveliness token goes away.

Commands from viewers are decided by :func:`gcs.service_commands.decide` on the Zenoh thread
and carried out here, on the control thread. SET_INFO_PATTERN while RUNNING takes effect at the
step boundary named in its reply (:meth:`FormationService._switch_info`).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from gcs.agents import (FollowerAgent, LeaderAgent, angle_error_rad, initial_neighbour_data, leader_state,
                        translational_state)
from gcs.control.follower_mpc import FollowerMpcConfig, InfoPattern, NeighbourData
from gcs.control.formation import Formation
from gcs.control.leader_nmpc import LeaderMpcConfig
from gcs.control.references import Reference
from gcs.links import codec
from gcs.links.bus_config import BusConfig
from gcs.links.command_codec import Command, ReplyStatus
from gcs.links.keys import Role
from gcs.links.mavlink_link import LinkConfig, LinkError, MavlinkLink
from gcs.links.mavlink_telemetry import FlightMode, LandedState
from gcs.links.tlog import RecordingLink, TlogWriter
from gcs.links.zenoh_bus import ZenohBus
from gcs.metrics import compute_metrics, summary_ms, time_to_converge, write_metrics
from gcs.runlog import RunLogWriter, make_row, read_run_log
from gcs.service_setpoints import SetpointStream
from gcs.service_commands import Action, ActionKind, CommandContext, Phase, decide
from gcs.service_status import build_status, same_status
from gcs.service_support import (FreshVerdict, advance_neighbour, freshness, neighbour_data, predict_leader_view,
                                 predict_translational_view, view_of, viewer_telemetry)
from vehicles.dynamics import DynamicsModel
from vehicles.params import PAPER_QUAD, QuadParams

__all__ = ["ServiceConfig", "FormationService", "Phase"]

log = logging.getLogger(__name__)
_TELEMETRY_PERIOD_S = 0.02  # the vehicles' 50 Hz position/attitude streams (sim time)
_WIRE = {InfoPattern.FULL: codec.InfoPattern.FULL, InfoPattern.LIMITED: codec.InfoPattern.LIMITED}


@dataclass(frozen=True)
class ServiceConfig:
    """One formation flight, live. ``ports``: sysid -> UDP port of each vehicle flown here."""

    reference: Reference
    formation: Formation
    ports: Mapping[int, int]
    bus: BusConfig
    info: InfoPattern = InfoPattern.FULL
    duration_s: float = 30.0
    scenario_name: str = "custom"
    agents: tuple[int, ...] | None = None  # None: every agent of the formation
    model: DynamicsModel = DynamicsModel.PAPER
    params: QuadParams = PAPER_QUAD
    leader: LeaderMpcConfig = field(default_factory=LeaderMpcConfig)
    follower: FollowerMpcConfig = field(default_factory=FollowerMpcConfig)
    log_dir: Path | None = None
    autostart: bool = True  # arm, offboard and start at once (else wait for START)
    exit_when_done: bool = True  # return after the scenario (else keep serving commands)
    land_at_end: bool = False
    land_on_exit: bool = True  # Ctrl-C / SIGTERM: land (else hold)
    stale_after_samples: float = 3.0
    hold_after_samples: float = 6.0
    compensate_latency: bool = True
    speedup_hint: float = 1.0
    connect_timeout_s: float = 30.0
    fresh_timeout_s: float = 120.0  # wall: a leaderless process waits this long for fresh neighbour data
    # SET_SCENARIO's lookup, injected (gcs may not import sitl): see gcs.service_commands.ScenarioResolver
    scenario_resolver: Callable[[str], Any] | None = None

    def __post_init__(self) -> None:
        agents = tuple(self.formation.agents) if self.agents is None else tuple(int(a) for a in self.agents)
        unknown = [a for a in agents if a not in self.formation.agents]
        if unknown or not agents:
            raise ValueError(f"agents {unknown or agents} are not in the formation {self.formation.agents}")
        missing = [a for a in agents if a not in self.ports]
        if missing:
            raise ValueError(f"no vehicle port for agent(s) {missing}")
        object.__setattr__(self, "agents", agents)
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration must be > 0 s, got {self.duration_s}")
        if not 0 < self.stale_after_samples < self.hold_after_samples:
            raise ValueError("need 0 < stale_after_samples < hold_after_samples")
        if not (math.isfinite(self.fresh_timeout_s) and self.fresh_timeout_s > 0):
            raise ValueError(f"fresh_timeout_s must be > 0, got {self.fresh_timeout_s}")
        object.__setattr__(self, "follower", replace(self.follower, info=self.info))


class FormationService:
    """Connect, arm, offboard, fly the scenario, hold/land; ``run()`` blocks until done."""

    def __init__(self, config: ServiceConfig) -> None:
        self.config = c = config
        self.T = c.leader.sample_s
        self.formation = c.formation
        self.info = c.info
        self.leader_id = c.formation.leader
        self.hosted = c.agents
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._actions: queue.Queue[Action] = queue.Queue()
        self.phase = Phase.IDLE
        self.latency_s: list[float] = []  # sample stamp -> setpoint at the vehicle, sim s
        self.offset_s: list[float] = []  # setpoint at the vehicle - t_k (the grid), sim s
        self.step_late_s: list[float] = []  # per step: the latest setpoint's arrival past t_k (>= 0), sim s
        self._step_offsets: list[float] = []
        self.stale_events: list[tuple[float, int, int]] = []  # (t_sim, follower, neighbour)
        self.held_followers: set[int] = set()
        self.holds = 0  # follower HOLDs on stale data, and recoveries from them
        self.resumes = 0
        self._leader_seen_alive = False
        self._resumed_at: dict[int, float] = {}  # vehicle -> t_k of its last OFFBOARD re-entry or resume
        self.reengaged = 0
        self._stale: dict[int, set[int]] = {}
        self._last: dict[int, dict] = {}  # per agent: solve_s, error_m, target for viewers
        self._build_agents()
        self.links: dict[int, MavlinkLink] = {}
        self.bus = ZenohBus(c.bus)
        self._ports: dict = {}
        self._out: RunLogWriter | None = None
        self._lat_file = None
        self._steps = 0
        self._heard: dict[int, NeighbourData] = {}
        self._info_next: tuple[InfoPattern, int] | None = None  # a RUNNING SET_INFO: (info, from step)
        self._k_ref, self._t_next = 0, None  # steps flown and the next one's sim time (see _loop)
        self._pre_step = False
        self.exit_code = 0
        self._solve_s: list[float] = []  # the leader's P1 wall times (for the latency estimate)
        # One process for the whole swarm writes run.csv; one agent of a spread swarm run-<sysid>.csv.
        self._suffix = "" if set(self.hosted) == set(c.formation.agents) else \
            "-" + "-".join(str(a) for a in self.hosted)
        self.setpoints = SetpointStream(c.params, c.speedup_hint)
        self._status_sent = None  # the last ServiceStatus put (viewers), and when (wall)
        self._status_wall_s = -math.inf

    # ------------------------------------------------------------ set-up
    def _build_agents(self) -> None:
        c = self.config
        fcfg = replace(c.follower, info=self.info)
        self.leader = LeaderAgent(self.leader_id, c.params, c.reference, self.info, c.leader) \
            if self.leader_id in self.hosted else None
        self.followers = {i: FollowerAgent(i, c.params, self.formation.offsets(i), fcfg)
                          for i in self.formation.followers if i in self.hosted}

    def request_stop(self) -> None:
        """Safe from a signal handler: the loop lands/holds the vehicles and returns."""
        self._stop.set()

    def handle_command(self, cmd: Command) -> tuple[ReplyStatus, str]:
        """The Zenoh queryable's handler: decide under the lock, queue the action."""
        with self._lock:
            snap = self.links[self.leader_id].telemetry() if self.leader_id in self.links else None
            leader_z = float(snap.p_enu_m[2]) if snap is not None else math.nan
            on_ground = all((s := l.telemetry()) is not None and s.landed_state is LandedState.ON_GROUND
                            for l in self.links.values())
            t_next = self._t_next  # step _k_ref is due (or being flown) at t_next: a switch starts after it
            switch_at = (self._k_ref + 1, t_next + self.T) if t_next is not None else None
            ctx = CommandContext(self.formation, self.info, leader_z, on_ground, tuple(self.followers),
                                 resolve=self.config.scenario_resolver, switch_at=switch_at,
                                 agents_here=tuple(self.hosted))
            d = decide(self.phase, cmd, ctx)
            if d.accepted:
                self.phase = d.phase
                if d.action is not None:
                    self._actions.put(d.action)
        log.info("command %s: %s (%s)", cmd.code.name, d.status.name, d.message)
        return d.status, d.message

    def _connect(self) -> None:
        c = self.config
        lcfg = LinkConfig(sim_rate_hint=c.speedup_hint)
        for s in self.hosted:
            if c.log_dir is not None:
                link = RecordingLink(s, c.ports[s], config=lcfg, params=c.params,
                                     tlog=TlogWriter(Path(c.log_dir) / f"vehicle-{s}.tlog"))
            else:
                link = MavlinkLink(s, c.ports[s], config=lcfg, params=c.params)
            self.links[s] = link
        deadline = time.monotonic() + c.connect_timeout_s
        for s, link in self.links.items():
            link.wait_connected(max(0.1, deadline - time.monotonic()))
            link.wait_telemetry_after(-1.0, max(0.1, deadline - time.monotonic()))
        log.info("connected to vehicles %s", sorted(self.links))
        self._warm_up()

    def _warm_up(self) -> None:
        """One solve of each hosted agent on the start state, then forgotten: the first call
        of a solver costs tens of ms (allocation, caches), which would otherwise land on the
        first control step after OFFBOARD entry."""
        c = self.config
        views = {s: view_of(l.telemetry(), c.model) for s, l in self.links.items()}
        if self.leader is not None:
            self.leader.mpc.solve(leader_state(views[self.leader_id]),
                                  c.reference.stacked(0.0, self.T, c.leader.horizon))
            self.leader.mpc.reset()

    def _open_bus(self) -> None:
        self.bus.open()
        self.bus.subscribe_states(None)
        self.bus.watch_alive()
        for s in self.hosted:
            self._ports[s] = self.bus.declare_agent(s, Role.LEADER if s == self.leader_id else Role.FOLLOWER)
        if self.leader_id in self.hosted:  # the leader's process serves the viewers' commands
            self.bus.serve_commands(self.handle_command)
            self.bus.declare_presence(Role.SERVICE, 0)
            self._publish_status(force=True)

    # ------------------------------------------------------------ run
    def run(self) -> int:
        """Fly until the scenario ends (then hold or land) or ``request_stop``; exit code."""
        c = self.config
        try:
            self._open_bus()
            self._connect()
            if c.log_dir is not None:
                self._out = RunLogWriter(Path(c.log_dir) / f"run{self._suffix}.csv")
                self._lat_file = open(Path(c.log_dir) / f"latency{self._suffix}.csv", "w", buffering=1)
                self._lat_file.write("t_sim_s,sysid,latency_ms,offset_from_t_k_ms\n")
            threading.Thread(target=self._telemetry_loop, name="viewer-telemetry", daemon=True).start()
            if c.autostart:
                self._autostart()
            self._loop()
            return self.exit_code
        finally:
            self._shutdown()

    def _autostart(self) -> None:
        if self.leader is None and not self._wait_fresh_neighbours():
            return
        with self._lock:
            self.phase = Phase.RUNNING
        self._actions.put(Action(ActionKind.START))

    def _needed_remote(self) -> set[int]:
        """Agents this process needs data from and does not host: its followers' neighbours
        and the leader (whose position the logged formation error is measured from)."""
        need = {j for a in self.followers.values() for j in a.neighbours} | {self.leader_id}
        return need - set(self.hosted)

    def _wait_fresh_neighbours(self) -> bool:
        """A leaderless process: wait (``fresh_timeout_s`` wall) until every needed remote
        agent has a message on the bus stamped within the stale age of this process's own
        vehicle clock; False (exit code 1, reason logged) if not."""
        need, c = self._needed_remote(), self.config
        fresh_s = c.stale_after_samples * self.T
        log.info("waiting for fresh data from agents %s on the bus (up to %.0f s)", sorted(need), c.fresh_timeout_s)
        deadline = time.monotonic() + c.fresh_timeout_s
        ages: dict[int, float] = {}
        while not self._stop.is_set():
            t_now = max(l.telemetry().t_sim_s for l in self.links.values())
            states = self.bus.latest_states()
            ages = {j: t_now - states[j].t_sim_s if j in states else math.inf for j in need}
            if all(a <= fresh_s for a in ages.values()):
                log.info("fresh data from %s (ages %s s sim): starting", sorted(need),
                         {j: round(a, 3) for j, a in ages.items()})
                return True
            if time.monotonic() > deadline:
                log.error("no fresh data from agent(s) %s within %.0f s (ages in sim s, inf = never heard: %s; "
                          "fresh = under %.2f s): not starting", sorted(j for j, a in ages.items() if a > fresh_s),
                          c.fresh_timeout_s, {j: round(a, 3) for j, a in ages.items()}, fresh_s)
                print(f"mavswarm: error: no fresh neighbour data within {c.fresh_timeout_s:.0f} s "
                      f"(ages {ages})", flush=True)
                self.exit_code = 1
                self._stop.set()
                return False
            self._stop.wait(0.05)
        return False

    def _leader_gone(self) -> bool:
        """A leaderless process: the leader's liveliness token was seen and is gone now."""
        if self.leader is not None:
            return False
        alive = (Role.LEADER, self.leader_id) in self.bus.alive()
        self._leader_seen_alive |= alive
        return self._leader_seen_alive and not alive

    def _loop(self) -> None:
        self._k_ref = 0  # scenario steps flown (the reference clock; paused while held)
        self._t_next: float | None = None
        while not self._stop.is_set():
            try:
                action = self._actions.get(timeout=0.0 if self.phase is Phase.RUNNING else 0.05)
                self._execute(action)
                continue
            except queue.Empty:
                pass
            if self.phase is Phase.RUNNING and self._t_next is not None:
                if self._leader_gone():
                    log.warning("the leader's process is gone (liveliness token): finishing")
                    self._finish()
                    continue
                try:
                    self._step(self._t_next, self._k_ref * self.T)
                except LinkError as e:  # a vehicle fell silent: land/hold the others and stop
                    log.error("stopping the run: %s", e)
                    self.exit_code = 1
                    self._stop.set()
                    return
                with self._lock:  # handle_command reads the pair
                    self._k_ref += 1
                    self._t_next += self.T
                if self._k_ref >= int(math.floor(self.config.duration_s / self.T + 1e-9)) + 1:  # SET_SCENARIO may change it
                    self._finish()
            elif self.phase is Phase.FINISHED and self.config.exit_when_done:
                return

    def _finish(self) -> None:
        land = self.config.land_at_end
        log.info("scenario done after %d steps: %s", self._k_ref, "landing" if land else "holding")
        for link in self.links.values():
            (link.land if land else (lambda l=link: l.set_mode(FlightMode.HOLD)))()
        with self._lock:
            self.phase = Phase.LANDING if land else Phase.FINISHED
        if land and self.config.exit_when_done:
            self._stop.set()

    def _execute(self, a: Action) -> None:
        log.info("action %s", a.kind.name)
        k = a.kind
        try:
            if k is ActionKind.ARM:
                for link in self.links.values():
                    link.arm()
            elif k is ActionKind.TAKEOFF:
                for link in self.links.values():
                    link.takeoff(a.altitude_m)
            elif k in (ActionKind.START, ActionKind.RESUME):
                self._enter_offboard(arm=k is ActionKind.START)
            elif k is ActionKind.HOLD:
                for link in self.links.values():
                    link.set_mode(FlightMode.HOLD)
                self._t_next = None
            elif k is ActionKind.LAND:
                for link in self.links.values():
                    link.land()
                self._t_next = None
            elif k is ActionKind.DISARM:
                for link in self.links.values():
                    link.disarm()
            elif k is ActionKind.SET_INFO and a.from_step is not None:  # RUNNING: at that step boundary
                self._info_next = (a.info, a.from_step)
            elif k is ActionKind.SET_INFO:
                self._info_next = None
                self.info = a.info
                self._build_agents()
            elif k is ActionKind.SET_FORMATION:
                self.formation = a.formation
                for i, agent in self.followers.items():
                    agent.mpc.set_offsets(self.formation.offsets(i))
            elif k is ActionKind.SET_SCENARIO:
                self._set_scenario(a)
            elif k is ActionKind.SET_SPEEDUP:
                self._set_speedup(a.speedup)
        except Exception as e:  # a refused MAVLink command: report, keep the service up
            log.error("action %s failed: %s", k.name, e)
            if k is ActionKind.START and self.config.autostart and self.config.exit_when_done:
                self.exit_code = 1  # unattended: nobody would send START again; do not idle forever
                self._stop.set()

    def _set_speedup(self, speedup: float) -> None:
        """Every vehicle's SIM_SPEEDUP, one after the other (each rebases its own clock, so sim
        time stays continuous; between the first and the last set, a few ms of wall time, the
        vehicles run at different rates). Then the wall-clock pacing follows: the links re-fit
        their sim-rate estimate, the setpoint keep-alive and the status use the new factor."""
        old = self.config.speedup_hint
        for s, link in self.links.items():
            link.set_param("SIM_SPEEDUP", speedup)
            link.rate_changed(speedup)
        self.config = replace(self.config, speedup_hint=speedup)
        self.setpoints.max_age_wall_s *= max(0.1, old) / max(0.1, speedup)
        log.info("speed-up %g -> %g on vehicles %s", old, speedup, sorted(self.links))

    def _set_scenario(self, a: Action) -> None:
        """Not RUNNING (decide refuses it then): swap reference, formation and duration,
        rebuild the agents on them, and restart the reference clock, so the next START/RESUME
        flies the new scenario from its t = 0 from wherever the vehicles are now."""
        kw = {"duration_s": a.duration_s} if a.duration_s is not None else {}
        self.config = replace(self.config, reference=a.reference, formation=a.formation,
                              scenario_name=a.scenario, **kw)
        self.formation = a.formation
        if self._info_next is not None:  # a switch pending from the run before: its step numbers restart
            self.info = self._info_next[0]
            self._info_next = None
        self._build_agents()
        self._k_ref, self._t_next = 0, None
        self._warm_up()  # the new P1's first (cold) solve, not on the first step
        log.info("scenario %s set: %s, %d steps", a.scenario, type(a.reference).__name__,
                 int(math.floor(self.config.duration_s / self.T + 1e-9)) + 1)

    def _switch_info(self, info: InfoPattern) -> None:
        """P2 <-> P3 in place at a step boundary (warm starts and P1's state kept): a follower's
        pattern changes only how it predicts its neighbours, and from this step every hosted
        agent publishes the new kind. What was heard in the old kind stays usable (the bus
        table is re-read with the new pattern this step): a StateLimited input under P2 is a
        (1, 3) plan whose one stage repeats; a StateFull plan under P3 is read by its first row."""
        was, self.info = self.info, info
        self._info_next = None
        if self.leader is not None:
            self.leader.info = info
        for agent in self.followers.values():
            agent.config = replace(agent.config, info=info)
            agent.mpc.config = replace(agent.mpc.config, info=info)
        log.info("information pattern %s -> %s from step %d", was.value, info.value, self._k_ref)

    def _enter_offboard(self, arm: bool) -> None:
        """Arm, stream the first step's setpoints, then switch to OFFBOARD (as PX4 requires).

        The first step is solved BEFORE the switch, on the state there (armed in HOLD the
        vehicle remembers the setpoint without applying it), so u_0 acts from the switch on,
        as in the offline runner where it acts from t = 0. Solving it after the switch would
        leave the vehicle on the previous (idle) command for a solve + link time: 40 ms of a
        0.3 s torque pulse is a quarter less pitch, enough to change Example One's take-off.
        """
        for link in self.links.values():
            if arm:
                link.arm()
        self.held_followers.clear()
        t_k = max(l.telemetry().t_sim_s for l in self.links.values())
        self._pre_step = True
        try:
            self._step(t_k, self._k_ref * self.T)
        finally:
            self._pre_step = False
        switched = self._switch_all(FlightMode.OFFBOARD)
        first = self.leader_id if self.leader_id in switched else min(switched)
        t_sw = switched[first]
        self._k_ref += 1
        self._t_next = max(t_sw, t_k) + self.T
        log.info("OFFBOARD at t_sim = %.3f s (step %d solved at %.3f s; switches %s)", t_sw, self._k_ref - 1, t_k,
                 {s: round(1e3 * (t - t_sw), 1) for s, t in switched.items()})

    def _switch_all(self, mode: FlightMode) -> dict[int, float]:
        """Switch every hosted vehicle at once (one thread per link: offline they all switch
        at t = 0, one after the other would stagger them by a round trip each) and return
        each one's estimated sim time of the switch: the midpoint, on the vehicle's TIMESYNC
        clock, of sending the command and receiving its ACK. The step grid starts there: the
        latest telemetry stamp before the switch is up to a stream period plus a round trip
        early, which shortened u_0's action before the first sample by ~10 % (less pitch at
        t = T in Example One's take-off, a different take-off after)."""
        out: dict[int, float] = {}
        errors: list[Exception] = []

        def one(s: int) -> None:
            link = self.links[s]
            try:
                before = link.sim_time_now_estimate()
                link.set_mode(mode)
                after = link.sim_time_now_estimate()
                snap = link.telemetry()
                out[s] = 0.5 * (before + after) if before is not None and after is not None else snap.t_sim_s
            except Exception as e:  # raised below on this thread, as a serial switch would
                errors.append(e)

        threads = [threading.Thread(target=one, args=(s,), name=f"switch-{s}") for s in self.links]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise errors[0]
        return out

    # ------------------------------------------------------------ one control step
    def _latency_hat(self, sysid: int | None = None, t_sample_s: float | None = None) -> float:
        """Expected sample -> setpoint latency (sim s): the running median of the measured
        ones, but at least what has already elapsed since this sample (the link's TIMESYNC
        clock) plus the median solve time, so that the first steps and a late sample are
        covered too. Capped at T: a burst of lag is not a model."""
        if not self.config.compensate_latency or self._pre_step:  # pre-step: applied at the switch
            return 0.0
        snap = self.links[sysid].telemetry() if sysid is not None else None
        if snap is not None and snap.landed_state is LandedState.ON_GROUND and snap.p_enu_m[2] < 0.01 \
                and float(np.linalg.norm(snap.v_enu_m_s)) < 0.05:
            return 0.0  # at rest on the ground: the models know no ground, a prediction would sink into it
        # (not the land detector alone: at step 1 of Example One the leader is 3 cm up, pitching
        # at ~2 rad/s, still "on ground"; P1 on its unpredicted, 10-20 ms old state commanded
        # 104 rad/s on one rotor where offline commands 499, and the leader fell back)
        hat = float(np.median(self.latency_s[-20:])) if self.latency_s else 0.0
        if sysid is not None and t_sample_s is not None:
            link = self.links[sysid]
            now = link.sim_time_now_estimate()
            if now is not None:
                solve = float(np.median(self._solve_s[-20:])) if self._solve_s else 0.0
                hat = max(hat, now - t_sample_s + solve * link.sim_rate)
        return min(max(0.0, hat), self.T)

    def _expected_lead_s(self) -> float:
        if self.latency_s:
            return float(np.median(self.latency_s[-20:]))
        # Not the pre-step's solve time: that cold solve takes tens of ms, a warm one ~1 ms;
        # sampling 57 ms early at step 1 cut u_0's pulse short (measured, Example One).
        rtts = [l.rtt_s * l.sim_rate for l in self.links.values() if l.rtt_s is not None]
        return 0.5 * max(rtts) if rtts else 0.0

    def _step(self, t_k: float, t_ref: float) -> None:
        self._step_offsets = []
        if self._info_next is not None and self._k_ref >= self._info_next[1]:
            self._switch_info(self._info_next[0])
        # Sample early by the expected latency, so the setpoint acts from about t_k (as offline);
        # the half stream period centres the sample's stamp (on the vehicle's 20 ms grid) on
        # t_k - lead instead of always after it. Before any latency is measured (step 1) the
        # lead is the link's half round trip.
        lead = 0.0 if self._pre_step or not self.config.compensate_latency else \
            min(self._expected_lead_s(), 0.5 * self.T)
        t_wait = t_k - lead - (0.0 if self._pre_step else 0.5 * _TELEMETRY_PERIOD_S)
        snaps = {s: link.wait_telemetry_after(t_wait - 1e-6, 5.0 + 5.0 * self.T) for s, link in self.links.items()}
        views = {s: view_of(sn, self.config.model) for s, sn in snaps.items()}
        for j, m in self.bus.latest_states().items():  # kept here too: a vanished agent's data ages
            if j not in self._heard or m.t_sim_s >= self._heard[j].t_s:
                self._heard[j] = neighbour_data(m, self.info)
        heard = dict(self._heard)
        if self._k_ref == 0:  # before anyone published: neighbours at rest (as offline)
            for s, v in views.items():
                heard.setdefault(s, initial_neighbour_data(s, v, t_k, self.T, self.config.follower.horizon, self.info))
        lat = self._latency_hat()
        published: dict[int, tuple] = {}
        lead_view = views.get(self.leader_id)
        yaw_ref = float(self.config.reference.stacked(t_ref + lat, self.T, 1)[0, 5])
        ls = None
        if self.leader is not None:
            late = snaps[self.leader_id].t_sim_s - t_k  # the sample's own delay past t_k
            rotors = snaps[self.leader_id].rotor_rad_s
            last_w = self._last.get(self.leader_id, {}).get(
                "omega", np.array(rotors) if rotors is not None else np.zeros(4))
            lat = self._latency_hat(self.leader_id, snaps[self.leader_id].t_sim_s)
            pv = predict_leader_view(lead_view, last_w, lat, self.config.params, self.config.model)
            try:
                ls = self.leader.step(t_k, pv, time.perf_counter, t_ref_s=t_ref + late + lat)
                self._solve_s.append(ls.solve_s)
                if ls.result.fallback is not None:
                    log.warning("leader P1 fallback %s at t = %.2f s from x0 = %s", ls.result.fallback,
                                t_ref, np.round(leader_state(pv), 4).tolist())
            except ValueError as e:  # e.g. a non-finite plan: the keep-alive holds the last setpoint
                log.error("leader P1 at t = %.2f s failed: %s; re-initialising P1", t_ref, e)
                self.leader.mpc.reset()
                ls = None
        if self.leader is not None and ls is not None:
            ls_pub = NeighbourData.publish(self.leader_id, translational_state(pv), ls.published.u_plan,
                                           t_k, self.info)
            self.setpoints.rotors(self.links[self.leader_id], ls.omega_rad_s)
            self._note_latency(t_k, self.leader_id, snaps[self.leader_id].t_sim_s)
            yaw_ref = float(ls.euler_ref_rad[2])
            err = float(np.linalg.norm(lead_view.p_enu_m - ls.p_ref_enu_m))
            self._last[self.leader_id] = {"omega": ls.omega_rad_s, "solve_s": ls.solve_s, "error_m": err,
                                          "target": ls.p_ref_enu_m}
            published[self.leader_id] = (ls_pub, ("leader", ls.p_ref_enu_m, ls.euler_ref_rad, err,
                                                  angle_error_rad(lead_view.euler_rad, ls.euler_ref_rad),
                                                  ls.solve_s, ls.result.status.name, ls.result.fallback))
        # A follower-only process knows the leader from its t_{k-1} message: moved to t_k along
        # its plan, or the logged formation error would carry the leader's motion over one T.
        p_lead = lead_view.p_enu_m if lead_view is not None else \
            (advance_neighbour(heard[self.leader_id], t_k - heard[self.leader_id].t_s).x_tr[:3]
             if self.leader_id in heard else np.full(3, math.nan))
        resume: list[int] = []
        for i, agent in self.followers.items():
            verdict = self._freshness(i, agent, heard, t_k)
            if verdict is FreshVerdict.RESUME:
                resume.append(i)
            elif verdict is not FreshVerdict.STEP:
                continue
            v = views[i]
            u_last = self._last.get(i, {}).get("u_tr", np.zeros(3))
            lat = self._latency_hat(i, snaps[i].t_sim_s)
            ahead = snaps[i].t_sim_s + lat - t_k  # where past t_k the predicted state is (~0)
            near = {j: advance_neighbour(heard[j], ahead) for j in agent.neighbours} if ahead > 0 else heard
            pv_i = predict_translational_view(v, u_last, lat)
            fs = agent.step(t_k, pv_i, near, yaw_ref, time.perf_counter, now_s=t_k)
            self.setpoints.attitude(self.links[i], fs.q_wxyz_enu_flu, fs.thrust_n)
            self._note_latency(t_k, i, snaps[i].t_sim_s)
            target = p_lead + self.formation.slot(i)
            err = float(np.linalg.norm(v.p_enu_m - target))
            att = angle_error_rad(v.euler_rad, lead_view.euler_rad) if lead_view is not None else math.nan
            self._last[i] = {"u_tr": fs.result.u_tr, "solve_s": fs.solve_s, "error_m": err, "target": target}
            pub = NeighbourData.publish(i, translational_state(pv_i), fs.result.plan, t_k, self.info)
            published[i] = (pub, ("follower", target, fs.euler_ref_rad, err, att, fs.solve_s,
                                  fs.result.status.name, fs.result.fallback))
        if not self._pre_step:
            self._reengage(snaps, published, t_k)
            self._resume(resume, t_k)
        for s, (pub, row) in published.items():  # publish after every solve: k-1 data for all
            nbytes = self._ports[s].publish_state(_WIRE[self.info], pub.t_s, pub.x_tr, pub.u_plan)
            if self._out is not None:
                sn = snaps[s]
                w = np.array(sn.rotor_rad_s) if sn.rotor_rad_s is not None else np.full(4, math.nan)
                self._out.write(make_row(t_ref, s, row[0], views[s], w, float(np.min(w)), float(np.max(w)),
                                         row[1], row[2], row[3], row[4], row[5], math.nan, row[6], row[7], nbytes))
        if self._out is not None:
            self._out.flush_step()
        if self._step_offsets:
            self.step_late_s.append(max(0.0, max(self._step_offsets)))
        self._steps += 1

    def _reengage(self, snaps, published, t_k: float) -> None:
        """A vehicle that its onboard failsafe put in HOLD (setpoints late, e.g. a stall of
        this machine) while the run goes on is switched back to OFFBOARD: this step's setpoint
        was just sent, so the switch is accepted."""
        for s in published:
            sn = snaps[s]
            # the mode comes with the 1 Hz (sim) HEARTBEAT: just after a resume it still says HOLD
            recent = t_k - self._resumed_at.get(s, -math.inf) < 1.5
            if sn.armed and sn.mode is FlightMode.HOLD and s not in self.held_followers and not recent:
                log.warning("vehicle %d left OFFBOARD (onboard failsafe): re-entering OFFBOARD", s)
                try:
                    self.links[s].set_mode(FlightMode.OFFBOARD)
                    self._resumed_at[s] = t_k  # not again on the next steps' stale HEARTBEAT mode
                    self.reengaged += 1
                except Exception as e:
                    log.error("vehicle %d: OFFBOARD re-entry failed: %s", s, e)

    def _resume(self, followers: list[int], t_k: float) -> None:
        """Held followers whose data is fresh again: this step's setpoint was just streamed
        (the vehicle in HOLD keeps it), so OFFBOARD is accepted; the keep-alive takes over."""
        for i in followers:
            try:
                self.links[i].set_mode(FlightMode.OFFBOARD)
            except Exception as e:  # stays held; the next fresh step tries again
                log.error("follower %d: OFFBOARD after HOLD failed: %s", i, e)
                continue
            self.held_followers.discard(i)
            self._resumed_at[i] = t_k
            self.resumes += 1
            log.warning("follower %d: neighbour data fresh again: setpoint streamed, back in OFFBOARD", i)

    def _keep_alive(self) -> None:
        if self.phase is Phase.RUNNING:
            self.setpoints.keep_alive(self.links, skip=self.held_followers)

    def _note_latency(self, t_k: float, sysid: int, t_sample_s: float) -> None:
        if self._pre_step:  # applied at the OFFBOARD switch, not when sent
            return
        link = self.links[sysid]
        now = link.sim_time_now_estimate()
        if now is None:
            return
        rtt = link.rtt_s or 0.0  # + the one-way trip to the vehicle, in its sim seconds
        at_vehicle = now + 0.5 * rtt * link.sim_rate
        lat = max(0.0, at_vehicle - t_sample_s)
        self.latency_s.append(lat)
        self.offset_s.append(at_vehicle - t_k)
        self._step_offsets.append(at_vehicle - t_k)
        if self._lat_file is not None:
            self._lat_file.write(f"{t_k!r},{sysid},{1e3 * lat!r},{1e3 * (at_vehicle - t_k)!r}\n")

    def _freshness(self, i: int, agent: FollowerAgent, heard: Mapping[int, NeighbourData],
                   t_now_s: float) -> FreshVerdict:
        """Follower i's staleness verdict by sim-time age on its own vehicle's clock; reports
        newly stale neighbours and carries out a HOLD."""
        c = self.config
        f = freshness(agent.neighbours, {j: d.t_s for j, d in heard.items()}, t_now_s,
                      c.stale_after_samples * self.T, c.hold_after_samples * self.T,
                      held=i in self.held_followers, starting=self._pre_step)
        for j in f.stale - self._stale.get(i, set()):
            log.warning("follower %d: neighbour %d stale (age %.2f s sim > %.2f s): extrapolating its plan",
                        i, j, t_now_s - heard[j].t_s if j in heard else math.inf, c.stale_after_samples * self.T)
            self.stale_events.append((t_now_s, i, j))
        self._stale[i] = set(f.stale)
        if f.verdict is FreshVerdict.HOLD:
            log.error("follower %d: neighbour data %.2f s old (> %.2f s): HOLD until it is fresh again", i,
                      f.worst_age_s, c.hold_after_samples * self.T)
            self.held_followers.add(i)
            self.holds += 1
            self._last.setdefault(i, {})["u_tr"] = np.zeros(3)  # HOLD hovers: no commanded acceleration
            try:
                self.links[i].set_mode(FlightMode.HOLD)
            except Exception as e:
                log.error("follower %d: HOLD failed: %s", i, e)
        return f.verdict

    # ------------------------------------------------------------ viewers and shutdown
    def _telemetry_loop(self) -> None:
        n = 0
        while not self._stop.wait(0.02):
            try:
                self._keep_alive()
            except Exception as e:  # e.g. a closed link at shutdown
                log.debug("keep-alive: %s", e)
            n += 1
            if n % 5:
                continue
            self._publish_status()
            for s, link in list(self.links.items()):
                snap = link.telemetry()
                if snap is None or s not in self._ports:
                    continue
                last = self._last.get(s, {})
                fs = codec.Failsafe.NEIGHBOUR_STALE if (self._stale.get(s) or s in self.held_followers) \
                    else codec.Failsafe.NONE
                try:
                    self._ports[s].publish_telemetry(viewer_telemetry(
                        snap, Role.LEADER if s == self.leader_id else Role.FOLLOWER, fs, last.get("solve_s"),
                        last.get("error_m"), last.get("target")))
                except (RuntimeError, ValueError) as e:
                    log.debug("telemetry of %d not sent: %s", s, e)

    def _publish_status(self, force: bool = False) -> None:
        """The leader's process (the one viewers command) puts its ServiceStatus (phase, info,
        speed-up, scenario, formation) when it changed, and at 1 Hz (docs/zenoh.md)."""
        if self.leader_id not in self.hosted:
            return
        try:
            link = self.links.get(self.leader_id)
            snap = link.telemetry() if link is not None else None
            st = build_status(self.phase, self.info, self.config.speedup_hint, self.config.scenario_name,
                              self.formation, snap.t_sim_s if snap is not None else 0.0)
            now = time.monotonic()
            if force or not same_status(st, self._status_sent) or now - self._status_wall_s >= 1.0:
                self.bus.publish_service_status(st)
                self._status_sent, self._status_wall_s = st, now
        except Exception as e:  # e.g. the bus closed at shutdown: viewers lose a status, not the flight
            log.debug("service status not sent: %s", e)

    def _shutdown(self) -> None:
        c = self.config
        interrupted = self._stop.is_set() and self.phase in (Phase.RUNNING, Phase.HELD)
        if interrupted:
            for s, link in self.links.items():
                snap = link.telemetry()
                if snap is None or not snap.armed:
                    continue
                try:
                    link.land() if c.land_on_exit else link.set_mode(FlightMode.HOLD)
                except Exception as e:
                    log.error("vehicle %d: %s on exit failed: %s", s, "LAND" if c.land_on_exit else "HOLD", e)
        self._stop.set()
        if self._out is not None:
            self._out.close()
            if self._steps:
                self._write_metrics()
        if self._lat_file is not None:
            self._lat_file.close()
        for link in self.links.values():
            link.close()
        self.bus.close()

    def _write_metrics(self) -> None:
        c = self.config
        rlog = read_run_log(Path(c.log_dir) / f"run{self._suffix}.csv")
        lat = np.array(self.latency_s) * 1e3
        late = np.array(self.step_late_s) * 1e3
        extra = {"live": True, "control_steps": self._steps, "latency_ms": summary_ms(lat),
                 "setpoint_offset_from_t_k_ms": summary_ms(np.abs(np.array(self.offset_s)) * 1e3),
                 # per step, how long after t_k its last setpoint reached its vehicle (0 = on time)
                 "control_step_late_ms": summary_ms(late),
                 "control_steps_late_fraction": {
                     f"over_{f:g}T": float(np.mean(late > f * self.T * 1e3)) if len(late) else None
                     for f in (0.1, 0.5, 1.0)},
                 "stale_events": len(self.stale_events), "offboard_reentries": self.reengaged,
                 "setpoint_keepalives": self.setpoints.resent, "held_followers": sorted(self.held_followers),
                 "follower_holds": self.holds, "follower_resumes": self.resumes,
                 "latency_compensation": c.compensate_latency}
        if self.leader_id in rlog.vehicles:
            metrics = compute_metrics(
                rlog, scenario=c.scenario_name, info=self.info.value, duration_s=c.duration_s,
                omega_limits_rad_s=(c.params.omega_min_rad_s, c.params.omega_max_rad_s), extra=extra)
        else:  # a follower-only process of a spread swarm: its followers' part of DESIGN.md 7
            metrics = {"scenario": c.scenario_name, "info": self.info.value, "duration_s": c.duration_s,
                       "leader": None, "followers": [follower_metrics(s, rlog.vehicles[s])
                                                     for s in sorted(rlog.vehicles)], **extra}
        write_metrics(Path(c.log_dir) / f"metrics{self._suffix}.json", metrics)


def follower_metrics(sysid: int, cols: Mapping[str, np.ndarray]) -> dict:
    """One follower's DESIGN.md 7 entry from its run-log columns (no leader in this log)."""
    return {"sysid": sysid, "time_to_formation_s": time_to_converge(cols["t_s"], cols["error_m"]),
            "formation_error_final_m": float(cols["error_m"][-1]),
            "upper_solve_ms": summary_ms(cols["solve_ms"])}

