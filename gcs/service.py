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

Time. Steps follow the vehicles' simulated time on a grid t_k = t_0 + k T, and every
setpoint acts at its t_k, as in the offline runner (:mod:`gcs.service_timing`): step k
samples the telemetry stamped t_k - D (D a whole number of 20 ms stream periods that covers
the measured solve + link time), predicts it to t_k, and sends u_k stamped t_k; the vehicles
run with timed setpoints (``COM_OF_TIMED`` = 2, lockstep, or 1; set at connect, back to 0 at
exit) and apply it at the physics step of t_k. The loop runs as fast as the vehicles'
``--speedup``. At START (or RESUME) each vehicle gets a neutral setpoint (on the ground
rotors still / no thrust, in the air hover) and is switched to OFFBOARD; t_0 is a point of
the step grid (multiples of 2 T = 0.6 s, on the stream and P4 sample grids; every process of
a spread swarm uses the same). In the air t_0 is the next grid point whose sample is still
to come, and step 0 is an ordinary step. From rest step 0 is solved first (on the latest
sample: nothing moves until u_0 acts), t_0 is the next grid point at least the first lead
later, and u_0 goes out once t_0 is within 0.4 s (a vehicle refuses stamps further ahead
than COM_OF_LOSS_T). The neutral setpoint is restated stamped t_0 - T, so a lockstep
vehicle knows the stream's period from u_0 on. At step k
each follower uses its neighbours' latest messages stamped before t_k (their k-1), also
when another process has already published step k.

Latency compensation, i.e. how the service makes up for telemetry age and its own solve
time: the prediction from the sample at t_k - D to t_k, with the model, under the setpoint
that acts until t_k (timed, so known exactly): the leader with its own plant (eq. (1)-(4),
RK4 in the vehicle's 4 ms steps, ground contact), a follower's x_tr at the acceleration of
eq. (5) at its measured attitude and commanded thrust. Everyone's state and data are then
at t_k, so neighbours need no shifting. Measured per setpoint (``latency.csv``,
``metrics.json``): ``transport_ms`` (sample stamp -> setpoint at the vehicle, the link's
TIMESYNC estimate plus half the round trip), ``latency_ms`` (sample -> setpoint acting: D,
or later when late) and ``control_step_late_ms``. A vehicle that refuses ``COM_OF_TIMED``
applies on arrival; its sample is predicted by the median transport time instead.
``--no-latency-compensation`` skips the prediction (the sample at t_k - D is used as is).

Lockstep (default; ``--no-lockstep`` turns it off): ``COM_OF_TIMED`` = 2, so a vehicle whose
setpoint for t_k is late does not step past t_k until it is in (at most 0.25 s of wall
time each; :meth:`vehicles.autopilot.Autopilot.lockstep_due`), as PX4 SITL's lockstep keeps
simulator and autopilot in step. A slow solve (a cold P1 restart takes up to ~0.1 s; at
``--speedup 4`` that is 0.4 s of sim time) then costs real time, not fidelity: live runs
fly what ``mavswarm simulate`` flies, and the vehicles' real-time factor shows the cost.

Logging (run log, ``latency.csv``, ``metrics.json``): :mod:`gcs.service_record`.

Staleness. Ages are sim time: the follower's own vehicle clock minus the message's stamp
(the sender's vehicle clock; the swarm's one epoch makes them comparable). A neighbour
whose data is older than ``stale_after_samples`` T is reported (log, telemetry failsafe
NEIGHBOUR_STALE) while its last plan is extrapolated (``FollowerMpc.solve(now_s=)`` ages it
by whole samples); older than ``hold_after_samples`` T the follower is put in HOLD over
MAVLink and stops sending setpoints. It recovers by itself: once every neighbour is younger
than the stale age again, it solves, streams that setpoint (the vehicle in HOLD keeps it)
and then switches back to OFFBOARD, as PX4 requires (:func:`gcs.service_support.freshness`).

A spread swarm starts together, from t = 0 as offline (:mod:`gcs.service_spread`): the
leader's process waits for every follower's process, each follower process takes the
leader's t_0. The first step never holds. A leaderless process finishes like the leader's:
after the scenario's steps, or as soon as the leader's liveliness token goes away.

Commands from viewers are decided by :func:`gcs.service_commands.decide` on the Zenoh thread
and carried out here, on the control thread. SET_INFO_PATTERN while RUNNING takes effect at the
step boundary named in its reply (:meth:`FormationService._switch_info`).
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from gcs.agents import FollowerAgent, LeaderAgent, initial_neighbour_data, leader_state, translational_state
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
from gcs.service_setpoints import SetpointStream
from gcs.service_commands import Action, ActionKind, CommandContext, Phase, decide
from gcs.service_record import RunRecorder
from gcs.service_status import build_status, same_status
from gcs.service_support import (FreshVerdict, advance_neighbour, freshness, neighbour_data, predict_follower_view,
                                 predict_leader_view, view_of, viewer_telemetry)
from gcs.service_spread import at_rest_states, wait_for_followers, wait_leader_step
from gcs.service_timing import MAX_AHEAD_S, StepTiming
from vehicles import frames
from vehicles.dynamics import DynamicsModel
from vehicles.param_table import TIMED_PARAM
from vehicles.params import PAPER_QUAD, QuadParams

__all__ = ["ServiceConfig", "FormationService", "Phase"]

log = logging.getLogger(__name__)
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
    lockstep: bool = True  # COM_OF_TIMED = 2: a vehicle waits (bounded) for a late setpoint
    speedup_hint: float = 1.0
    connect_timeout_s: float = 30.0
    fresh_timeout_s: float = 120.0  # wall: a leaderless process waits this long for the leader's data
    followers_wait_s: float = 10.0  # wall: the leader's process of a spread swarm waits this long for them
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
        if not (math.isfinite(self.followers_wait_s) and self.followers_wait_s >= 0):
            raise ValueError(f"followers_wait_s must be >= 0, got {self.followers_wait_s}")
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
        self.timing = StepTiming(self.T)  # the lead, the step grid and what the setpoints measured
        self._timed: dict[int, bool] = {}  # vehicle -> takes timed setpoints (COM_OF_TIMED)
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
        self._steps = 0
        self._heard: dict[int, NeighbourData] = {}
        self._inbox: dict[int, collections.deque] = {}  # agent -> its last state messages (_on_state)
        self._inbox_lock = threading.Lock()
        self._info_next: tuple[InfoPattern, int] | None = None  # a RUNNING SET_INFO: (info, from step)
        self._k_ref, self._t_next = 0, None  # steps flown and the next one's sim time (see _loop)
        self._first_step = False  # the step after a START/RESUME (its neighbours may still be silent)
        self._from_rest = False  # that step starts from rest on the ground: solved before t_0 is set
        self._neutral: dict[int, tuple] = {}  # per vehicle: the setpoint it holds until t_0
        self._t0_given: float | None = None  # a follower process's t_0: the leader's (_wait_leader_step)
        self.exit_code = 0
        # One process for the whole swarm writes run.csv; one agent of a spread swarm run-<sysid>.csv.
        self._suffix = "" if set(self.hosted) == set(c.formation.agents) else \
            "-" + "-".join(str(a) for a in self.hosted)
        # step k's log rows (written once the sample at t_k is in), latency.csv, metrics.json
        self.record = RunRecorder(c.log_dir, self._suffix, self.leader_id, c.model, self._note_error)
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
        self._set_timed(True)
        self._warm_up()

    def _set_timed(self, on: bool) -> None:
        """COM_OF_TIMED on every link (module docstring of gcs.service_timing); a vehicle that
        refuses it gets its setpoints on arrival. Set back to 0 at shutdown, so a ground
        station flying it afterwards is not read as timed."""
        for s, link in self.links.items():
            try:
                value = (2.0 if self.config.lockstep else 1.0) if on else 0.0
                link.set_param(TIMED_PARAM, value, tries=None if on else 1)  # exit: no retries
                self._timed[s] = on
            except (LinkError, ValueError, RuntimeError) as e:  # RuntimeError: a closed link
                self._timed[s] = False
                if on:
                    log.warning("vehicle %d refused %s (%s): its setpoints act on arrival", s, TIMED_PARAM, e)

    def _warm_up(self) -> None:
        """One solve of each hosted agent on the start state, then forgotten: the first call
        of a solver costs tens of ms (allocation, caches), which would otherwise land on the
        first control step after OFFBOARD entry."""
        c = self.config
        views = {s: view_of(l.telemetry(), c.model) for s, l in self.links.items()}
        if self.leader is not None:
            t0 = time.perf_counter()
            self.leader.mpc.solve(leader_state(views[self.leader_id]),
                                  c.reference.stacked(0.0, self.T, c.leader.horizon))
            self.timing.cold_solve_wall_s = time.perf_counter() - t0  # what step 0 (cold again) costs
            self.leader.mpc.reset()

    def _open_bus(self) -> None:
        self.bus.open()
        self.bus.subscribe_states(None, on_state=self._on_state)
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
            self.record.open()
            threading.Thread(target=self._telemetry_loop, name="viewer-telemetry", daemon=True).start()
            if c.autostart:
                self._autostart()
            self._loop()
            return self.exit_code
        finally:
            self._shutdown()

    def _autostart(self) -> None:
        if self.leader is not None:  # a spread swarm starts together (gcs.service_spread)
            wait_for_followers(set(self.formation.followers) - set(self.hosted), self.bus.alive,
                               self.config.followers_wait_s, self._stop)
        with self._lock:
            self.phase = Phase.RUNNING
        self._actions.put(Action(ActionKind.START))

    def _wait_leader_step(self) -> float | None:
        """A leaderless process, armed in OFFBOARD at rest: its t_0, the leader's next step
        (gcs.service_spread); None (exit code 1) if none comes within ``fresh_timeout_s``."""
        c = self.config

        def stamps():
            with self._inbox_lock:
                return [m.t_sim_s for m in self._inbox.get(self.leader_id, ())]

        t0 = wait_leader_step(self.leader_id, stamps,
                              lambda: self._sim_now(max(l.telemetry().t_sim_s for l in self.links.values())),
                              self._publish_at_rest, c.fresh_timeout_s, self._stop)
        if t0 is None and not self._stop.is_set():
            print(f"mavswarm: error: no data from the leader (agent {self.leader_id}) within "
                  f"{c.fresh_timeout_s:.0f} s", flush=True)
            self.exit_code = 1
            self._stop.set()
        return t0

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
                    self._step(None if self._from_rest else self._t_next, self._k_ref * self.T)
                    self._from_rest = False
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
        self._flush_due_rows()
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
                self._flush_due_rows()
                for link in self.links.values():
                    link.set_mode(FlightMode.HOLD)
                self._t_next = None
            elif k is ActionKind.LAND:
                self._flush_due_rows()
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
        self.timing.rate_changed(speedup / old if old > 0 else 1.0)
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
        """Arm, stream a neutral setpoint, switch to OFFBOARD (as PX4 requires), and time the
        first step (gcs.service_timing): u_0 is stamped t_0, so it acts from t_0 as in the
        offline runner from t = 0. Until then each vehicle holds the neutral setpoint: on the
        ground rotors still / zero thrust (the offline vehicles' state at t = 0), in the air
        hover. From rest t_0 is chosen after step 0's solve (``_step(None, ...)``); in the air
        before it, and step 0 samples and predicts as every step does."""
        for link in self.links.values():
            if arm:
                link.arm()
        self.held_followers.clear()
        for s, link in self.links.items():
            self._send_neutral(s, link)
        for link in self.links.values():  # when each switches does not matter: all wait for t_0
            link.set_mode(FlightMode.OFFBOARD)
        rate, rtt = self._rate_rtt()
        now = self._sim_now(max(l.telemetry().t_sim_s for l in self.links.values()))
        # From rest on the ground step 0 is solved first and t_0 put after it (see _step);
        # in the air (a RESUME) t_0 comes first and the sample is predicted to it.
        self._from_rest = all(_at_rest(l.telemetry()) for l in self.links.values())
        if self._from_rest and self._k_ref == 0 and self._suffix:  # (a waiting follower process repeats it)
            self._publish_at_rest()
        self._t0_given = None
        if self.leader is None and self._k_ref == 0:  # a spread swarm's follower process: the leader's t_0
            self._t0_given = self._wait_leader_step()
            if self._t0_given is None:
                return
        self._t_next = now if self._from_rest else \
            self.timing.first_step_at(now, self.timing.lead_s(rate, rtt, first=True), rate)
        if self._t0_given is not None and not self._from_rest:
            self._t_next = self._t0_given
        self._first_step = True
        self._resumed_at.update({s: self._t_next for s in self.links})  # the HEARTBEAT's mode lags
        log.info("OFFBOARD at t_sim ~ %.3f s; step %d at t = %.3f s", now, self._k_ref, self._t_next)

    def _publish_at_rest(self) -> None:
        """A spread swarm's process about to start from rest: its agents' states at rest."""
        snaps = {s: link.telemetry() for s, link in self.links.items()}
        for s, d in at_rest_states(snaps, self.config.model, self.T, self.config.follower.horizon, self.info).items():
            self._ports[s].publish_state(_WIRE[self.info], d.t_s, d.x_tr, d.u_plan)

    def _send_neutral(self, s: int, link: MavlinkLink) -> None:
        snap = link.telemetry()
        grounded = snap.landed_state is LandedState.ON_GROUND
        p = self.config.params
        if s == self.leader_id:
            w = np.zeros(4) if grounded else np.full(4, p.hover_omega_rad_s)
            self._neutral[s] = (w,)
            self._last.setdefault(s, {})["omega"] = w
        else:
            f = 0.0 if grounded else p.mass_kg * p.g_m_s2
            q = frames.euler_to_quat(0.0, 0.0, float(snap.euler_rad[2]))
            self._neutral[s] = (q, f)
            self._last.setdefault(s, {}).update(thrust_n=f, u_tr=np.zeros(3))
        self._send(s, self._neutral[s])

    def _send(self, s: int, args: tuple, stamp_s: float | None = None) -> None:
        (self.setpoints.rotors if s == self.leader_id else self.setpoints.attitude)(self.links[s], *args, stamp_s)

    def _restamp_neutral(self, t_0: float) -> None:
        """The neutral setpoint once more, stamped t_0 - T (past: it acts on arrival, and is
        what acts until t_0 anyway): the stream's step -1, so a lockstep vehicle knows the
        period from u_0 on and waits for a late u_1 too."""
        for s in self.links:
            if self._timed.get(s) and s in self._neutral:
                self._send(s, self._neutral[s], t_0 - self.T)

    # ------------------------------------------------------------ one control step
    def _step(self, t_k: float | None, t_ref: float) -> None:
        """Step k (gcs.service_timing): sample at t_k - D, predict to t_k, solve, send u_k
        stamped t_k, publish; then log step k-1 (its sample at t_{k-1} is in by now).

        ``t_k`` None: the first step of a start from rest on the ground. Nothing moves until
        u_0 acts, so the state at t_0 is the latest sample: it is solved first (cold solves,
        P1's up to ~0.1 s of wall time, longer than a lead can be) and t_0 is then put on the
        next grid point, wherever the solve ended."""
        tm = self.timing
        tm.begin_step()
        if self._info_next is not None and self._k_ref >= self._info_next[1]:
            self._switch_info(self._info_next[0])
        rate, rtt = self._rate_rtt()
        if t_k is None:
            snaps = {s: link.telemetry() for s, link in self.links.items()}
            t_solve = max(sn.t_sim_s for sn in snaps.values())
            at = {s: sn.t_sim_s for s, sn in snaps.items()}  # no prediction: at rest
        else:
            lead = tm.lead_s(rate, rtt, first=self._first_step)
            snaps = {s: link.wait_telemetry_after(t_k - lead - 1e-4, 5.0 + 5.0 * self.T)
                     for s, link in self.links.items()}
            t_solve = t_k
            # When each vehicle's u_k acts: t_k (timed), or on arrival, the median transport after its sample.
            at = {s: t_k if self._timed.get(s) else sn.t_sim_s + tm.transport_hat_s() for s, sn in snaps.items()}
        self._write_due_rows()
        views = {s: view_of(sn, self.config.model) for s, sn in snaps.items()}
        for j, m in self._published_before(t_solve).items():  # kept here too: a vanished agent's data ages
            if j not in self._heard or m.t_sim_s >= self._heard[j].t_s:
                self._heard[j] = neighbour_data(m, self.info)
        heard = dict(self._heard)
        if self._k_ref == 0:  # before anyone published: neighbours at rest (as offline)
            for s, v in views.items():
                heard.setdefault(s, initial_neighbour_data(s, v, t_solve, self.T, self.config.follower.horizon,
                                                           self.info))
        decided: dict[int, tuple] = {}  # sysid -> (setpoint args, NeighbourData, row, predicted view)
        ahead = at.get(self.leader_id, t_solve) - t_solve
        yaw_ref = float(self.config.reference.stacked(t_ref + ahead, self.T, 1)[0, 5])
        if self.leader is not None:
            yaw_ref = self._solve_leader(t_solve, t_ref + ahead, views, snaps, at, decided, yaw_ref)
        resume = self._solve_followers(t_solve, views, snaps, at, heard, yaw_ref, decided)
        from_rest = t_k is None
        if from_rest:
            t_k = self._t_next = self._t0_from_rest(t_solve, rate, rtt)
        if self._first_step:
            self._restamp_neutral(t_k)
        for s, (args, _pub, _row, _pv) in decided.items():  # send, then publish: everyone at k-1 for all
            self._send(s, args, self._stamp(s, t_k))
            if not from_rest:  # (a sample of a vehicle at rest is its state at t_0: no latency to speak of)
                self._note_latency(t_k, s, snaps[s].t_sim_s)
        self._reengage(snaps, decided, t_k)
        self._resume(resume, t_k)
        sent = {s: self._ports[s].publish_state(_WIRE[self.info], t_k, pub.x_tr, pub.u_plan)
                for s, (_args, pub, _row, _pv) in decided.items()}
        self.record.due(t_k, t_ref, {s: (row, pv, sent[s]) for s, (_a, _p, row, pv) in decided.items()})
        tm.end_step()
        self._first_step = False
        self._steps += 1

    def _t0_from_rest(self, t_solve: float, rate: float, rtt: float | None) -> float:
        """Step 0 from rest, solved: its t_0. In a spread swarm's follower process the leader's;
        else the next grid point at least the first lead ahead (at rest, waiting is free), and
        only once it is within MAX_AHEAD_S, which a vehicle holds a timed setpoint for."""
        if self._t0_given is not None:
            return self._t0_given
        tm = self.timing
        t_0 = tm.first_step_at(self._sim_now(t_solve), tm.lead_s(rate, rtt, first=True), rate)
        while self._sim_now(t_solve) < t_0 - MAX_AHEAD_S and not self._stop.is_set():
            self._stop.wait(0.002)
        return t_0

    def _solve_leader(self, t_k, t_ref, views, snaps, at, decided, yaw_ref) -> float:
        """P1 on the leader's state predicted to ``at``; its decision into ``decided``; the yaw reference."""
        s = self.leader_id
        pv = predict_leader_view(views[s], self._last[s]["omega"], self._dt(snaps[s], at), self.config.params,
                                 self.config.model)
        try:
            ls = self.leader.step(t_k, pv, time.perf_counter, t_ref_s=t_ref)
        except ValueError as e:  # e.g. a non-finite plan: the keep-alive holds the last setpoint
            log.error("leader P1 at t = %.2f s failed: %s; re-initialising P1", t_ref, e)
            self.leader.mpc.reset()
            return yaw_ref
        if ls.result.fallback is not None:
            log.warning("leader P1 fallback %s at t = %.2f s from x0 = %s", ls.result.fallback,
                        t_ref, np.round(leader_state(pv), 4).tolist())
        self._last[s].update(omega=ls.omega_rad_s, solve_s=ls.solve_s, target=ls.p_ref_enu_m)
        pub = NeighbourData.publish(s, translational_state(pv), ls.published.u_plan, t_k, self.info)
        decided[s] = ((ls.omega_rad_s,), pub, ("leader", ls.p_ref_enu_m, ls.euler_ref_rad, ls.solve_s,
                                               ls.result.status.name, ls.result.fallback), pv)
        return float(ls.euler_ref_rad[2])

    def _solve_followers(self, t_k, views, snaps, at, heard, yaw_ref, decided) -> list[int]:
        """P2/P3 of every follower whose neighbour data allows a step; the held ones that may resume."""
        resume: list[int] = []
        for i, agent in self.followers.items():
            verdict = self._freshness(i, agent, heard, t_k)
            if verdict is FreshVerdict.RESUME:
                resume.append(i)
            elif verdict is not FreshVerdict.STEP:
                continue
            last = self._last.setdefault(i, {})
            pv = predict_follower_view(views[i], last.get("thrust_n", 0.0), self._dt(snaps[i], at),
                                       self.config.params)
            ahead = at[i] - t_k  # 0 when timed: everyone's state and data at t_k
            near = {j: advance_neighbour(heard[j], ahead) for j in agent.neighbours} if ahead > 0 else heard
            fs = agent.step(t_k, pv, near, yaw_ref, time.perf_counter, now_s=t_k)
            last.update(u_tr=fs.result.u_tr, thrust_n=fs.thrust_n, q=fs.q_wxyz_enu_flu, solve_s=fs.solve_s)
            pub = NeighbourData.publish(i, translational_state(pv), fs.result.plan, t_k, self.info)
            decided[i] = ((fs.q_wxyz_enu_flu, fs.thrust_n), pub, ("follower", None, fs.euler_ref_rad, fs.solve_s,
                                                                  fs.result.status.name, fs.result.fallback), pv)
        return resume

    def _on_state(self, msg) -> None:
        """Zenoh thread: every accepted state message, the last few per agent."""
        with self._inbox_lock:
            self._inbox.setdefault(msg.sysid, collections.deque(maxlen=4)).append(msg)

    def _published_before(self, t_k: float) -> dict:
        """Each agent's latest message stamped before t_k: what it published at t_{k-1} (or
        earlier), also when another process already published its step k (the paper's
        synchronous scheme across processes; all of them step on one grid)."""
        with self._inbox_lock:
            out = {}
            for j, msgs in self._inbox.items():
                m = next((m for m in reversed(msgs) if m.t_sim_s < t_k - 1e-6), None)
                if m is not None:
                    out[j] = m
            return out

    def _dt(self, snap, at: Mapping[int, float]) -> float:
        """How far a sample is predicted: to when its setpoint acts; not at all when at rest
        on the ground (the models know no ground: a follower's prediction would sink into it)
        or with latency compensation off."""
        if not self.config.compensate_latency or _at_rest(snap):
            return 0.0
        return max(0.0, at[snap.sysid] - snap.t_sim_s)

    def _rate_rtt(self) -> tuple[float, float | None]:
        """The vehicles' sim rate (speed-up) and the slowest link's round trip (wall s), if known."""
        rate = max(l.sim_rate for l in self.links.values())
        return rate, max((l.rtt_s for l in self.links.values() if l.rtt_s is not None), default=None)

    def _sim_now(self, default: float) -> float:
        """The vehicles' sim time now (the latest of the links' TIMESYNC estimates)."""
        return max((l.sim_time_now_estimate() or default) for l in self.links.values())

    def _stamp(self, s: int, t_k: float) -> float | None:
        return t_k if self._timed.get(s) else None

    def _flush_due_rows(self) -> None:
        """The steps stop (hold, land, the end): log the last step once its t_k sample is in."""
        self.record.flush_due(self.links, self.formation, self._heard, 0.5 + self.T)

    def _write_due_rows(self) -> None:
        """Log the last step's rows with each vehicle's state measured at its t_k (gcs.service_record)."""
        self.record.write_due(self.links, self.formation, self._heard)

    def _note_error(self, s: int, error_m: float, target) -> None:
        """A logged row's formation error and target, for the viewers' telemetry."""
        self._last.setdefault(s, {}).update(error_m=error_m, target=target)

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
        """Held followers whose data is fresh again: this step's setpoint was just streamed,
        timed for t_k; it goes once more untimed (the vehicle in HOLD keeps it), so OFFBOARD is
        accepted and flies it from the switch, not the setpoint from before the hold until t_k.
        The keep-alive takes over."""
        for i in followers:
            last = self._last[i]
            try:
                self.setpoints.attitude(self.links[i], last["q"], last["thrust_n"])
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
        """The setpoint just sent: when it reached the vehicle (the link's TIMESYNC estimate of
        the vehicle's sim time now, plus half the round trip) against its sample and t_k."""
        link = self.links[sysid]
        now = link.sim_time_now_estimate()
        if now is None:
            return
        at_vehicle = now + 0.5 * (link.rtt_s or 0.0) * link.sim_rate
        acting = self.timing.note(t_k, t_sample_s, at_vehicle, bool(self._timed.get(sysid)), self._first_step)
        self.record.latency(t_k, sysid, t_sample_s, at_vehicle, acting)

    def _freshness(self, i: int, agent: FollowerAgent, heard: Mapping[int, NeighbourData],
                   t_now_s: float) -> FreshVerdict:
        """Follower i's staleness verdict by sim-time age on its own vehicle's clock; reports
        newly stale neighbours and carries out a HOLD."""
        c = self.config
        f = freshness(agent.neighbours, {j: d.t_s for j, d in heard.items()}, t_now_s,
                      c.stale_after_samples * self.T, c.hold_after_samples * self.T,
                      held=i in self.held_followers, starting=self._first_step)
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
        try:
            self._flush_due_rows()
        except Exception as e:  # nothing recorded so far is lost: the log is flushed per step
            log.error("last log row not written: %s", e)
        if self.links:
            self._set_timed(False)
        recorded = self.record.recording
        self.record.close()
        if recorded and self._steps:
            self._write_metrics()
        for link in self.links.values():
            link.close()
        self.bus.close()

    def _write_metrics(self) -> None:
        c = self.config
        self.record.write_metrics(
            scenario=c.scenario_name, info=self.info.value, duration_s=c.duration_s,
            omega_limits_rad_s=(c.params.omega_min_rad_s, c.params.omega_max_rad_s), timing=self.timing,
            control_steps=self._steps, timed=self._timed,
            counters={"stale_events": len(self.stale_events), "offboard_reentries": self.reengaged,
                      "setpoint_keepalives": self.setpoints.resent, "held_followers": sorted(self.held_followers),
                      "follower_holds": self.holds, "follower_resumes": self.resumes,
                      "latency_compensation": c.compensate_latency, "lockstep": c.lockstep})


def _at_rest(snap) -> bool:
    """On the ground and still: what the models (which know no ground) must not predict."""
    return snap.landed_state is LandedState.ON_GROUND and snap.p_enu_m[2] < 0.01 \
        and float(np.linalg.norm(snap.v_enu_m_s)) < 0.05
