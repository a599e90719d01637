"""The formation service: the agents of :mod:`gcs.agents` flown over MAVLink and Zenoh.

What the offline runner does in lock-step, this does live; one control loop steps every
hosted agent. Threads, time, latency compensation, lockstep and staleness:
docs/architecture.md ("Threads and time").
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np

from gcs.agents import FollowerAgent, LeaderAgent, initial_neighbour_data, leader_state
from gcs.control.follower_mpc import NeighbourData
from gcs.control.steps import run_steps
from gcs.links.mavlink.hub import LinkHub
from gcs.links.mavlink.link import LinkConfig, LinkError, MavlinkLink
from gcs.links.mavlink.telemetry import FlightMode, LandedState, VehicleTelemetry
from gcs.links.mavlink.tlog import RecordingLink, TlogWriter
from gcs.links.wire import Command, ReplyStatus, Role, ServiceStatus
from gcs.links.zenoh.bus import AgentPort, ZenohBus
from gcs.service import actions, lifecycle, streams, viewers
from gcs.service.arena import Arena
from gcs.service.commands import Action, CommandContext, Phase, decide
from gcs.service.config import RunState, ServiceConfig
from gcs.service.failsafe import LINK_ERRORS, Failsafes, FreshVerdict
from gcs.service.fanout import SHUTDOWN_REQUEST_S, Stopped, each_link
from gcs.service.faultexec import ServiceFaults, ServiceKilled
from gcs.service.neighbours import Inbox, merge_heard
from gcs.service.outcome import EventKind, ExitCode, RunOutcome
from gcs.service.predict import at_rest, view_of
from gcs.service.record import RunRecorder
from gcs.service.runstats import RunClock
from gcs.service.setpoints import SetpointStream
from gcs.service.spread import at_rest_states, wait_leader_step
from gcs.service.status import ViewerNote
from gcs.service.step import (
    AgentDecision,
    AttitudeSetpoint,
    RotorSetpoint,
    Setpoint,
    StepInput,
    StepSettings,
    decide_step,
)
from gcs.service.timing import MAX_AHEAD_S, StepTiming
from vehicles.param_table import TIMED_PARAM

__all__ = ["FormationService"]

log = logging.getLogger(__name__)

VIEWER_PERIOD_WALL_S = 0.02  # the side thread's tick: setpoint keep-alive; viewers every 5th
BUS_CLOCK_REUSE_WALL_S = 0.01  # the bus's stamp check (a limit of STAMP_AHEAD_LIMIT_S) reuses the clock this long


class FormationService:
    """Connect, arm, offboard, fly the scenario, hold/land; ``run()`` blocks until done."""

    def __init__(self, config: ServiceConfig) -> None:
        self.config = c = config
        self.T = c.leader.sample_s
        self.leader_id = c.formation.leader
        self.hosted = c.hosted
        self.state = RunState(info=c.info, formation=c.formation)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._actions: queue.Queue[Action] = queue.Queue()
        self.timing = StepTiming(self.T)  # the lead, the step grid and what the setpoints measured
        self.runclock = RunClock(others=c.cpu_watch)  # the vehicles' real-time factor, the run's CPU
        self.failsafes = Failsafes(c.stale_after_samples * self.T, c.hold_after_samples * self.T)
        self.outcome = RunOutcome()  # what happened (vehicles lost, taken over, failsafes): the exit code
        self.base_formation = c.formation  # before re-targeting around lost agents (lifecycle)
        self.lost_agents: set[int] = set()  # agents withdrawn here or gone elsewhere
        self.remote_seen: set[int] = set()  # agents of other processes seen alive
        self.withdrawn: dict[int, tuple[MavlinkLink, EventKind]] = {}  # vehicles no longer flown, and why
        self.engaged: set[int] = set()  # vehicles seen in OFFBOARD since our last OFFBOARD command
        self._stops = 0  # request_stop calls: a second one skips the landing wait
        self._gone: dict[int, str] = {}  # vehicles the launcher saw exit (any thread), and how
        self.dead = False  # a [[fault]] killed the service in-process: no landing, no clean-up
        self.faults = ServiceFaults(self)
        self.timed: dict[int, bool] = {}  # vehicle -> takes timed setpoints (COM_OF_TIMED)
        self.timed_ever: set[int] = set()  # vehicles that took them at some time (metrics.json)
        self.acting: dict[int, Setpoint] = {}  # per vehicle: the setpoint that acts until the next t_k
        self.neutral: dict[int, Setpoint] = {}  # per vehicle: the setpoint it holds until t_0
        self._notes: dict[int, ViewerNote] = {}  # per agent: what viewers are told besides telemetry
        self.leader: LeaderAgent | None = None
        self.followers: dict[int, FollowerAgent] = {}
        self.build_agents()
        self.links: dict[int, MavlinkLink] = {}
        self.hub = LinkHub()  # one receive thread for every vehicle link
        self._bus_clock_at: tuple[float, float | None] = (-math.inf, None)  # (wall, value) last worked out
        self.bus = ZenohBus(c.bus, clock=self._bus_clock)  # stamps ahead of the vehicles' clock are dropped
        self._ports: dict[int, AgentPort] = {}
        self._heard: dict[int, NeighbourData] = {}
        self._heard_by: dict[int, dict[int, NeighbourData]] = {}  # per follower, with simulated neighbour links
        self.inbox = Inbox(schedule=c.faults.links, receivers=[i for i in c.formation.followers if i in self.hosted],
                           sim_clock=lambda: self.sim_now(0.0), scenario_clock=self.scenario_time)
        # One process for the whole swarm writes run.csv; one agent of a spread swarm run-<sysid>.csv.
        self.spread = set(self.hosted) != set(c.formation.agents)
        # Lockstep samples at t_k (D = 0) when one process steps every agent over links that are
        # not impaired. The processes of a spread swarm meet on steps stamped ahead of their
        # vehicles' clocks (gcs.service.spread); a simulated loss would hold a waiting vehicle
        # for each lost sample, and a delay for every one.
        self.timing.exact = c.lockstep and not self.spread and not c.faults.links.active
        suffix = "-" + "-".join(str(a) for a in self.hosted) if self.spread else ""
        self.record = RunRecorder(c.log_dir, suffix, self.leader_id, c.model, self._note_error)
        self.setpoints = SetpointStream(c.params, c.speedup_hint)
        self._status_sent: ServiceStatus | None = None  # the last status put (viewers), and when (wall)
        self._status_wall_s = -math.inf

    @property
    def phase(self) -> Phase:
        return self.state.phase

    # ------------------------------------------------------------ set-up
    def build_agents(self) -> None:
        c, st = self.config, self.state
        fcfg = replace(c.follower, info=st.info)
        self.leader = LeaderAgent(self.leader_id, c.params, c.reference, st.info, c.leader) \
            if self.leader_id in self.hosted else None
        self.followers = {i: FollowerAgent(i, c.params, st.formation.offsets(i), fcfg,
                                           cooperative=st.formation.followers)
                          for i in st.formation.followers if i in self.hosted and i not in self.withdrawn}

    def request_stop(self) -> None:
        """Safe from a signal handler: the loop lands/holds the vehicles and returns (waiting,
        bounded, for the landing to end; a second call skips that wait)."""
        self._stops += 1
        self._stop.set()

    @property
    def stop_again(self) -> bool:
        """``request_stop`` was called more than once (e.g. a second Ctrl-C)."""
        return self._stops > 1

    @property
    def lock(self) -> threading.Lock:
        return self._lock

    @property
    def ports(self) -> Mapping[int, AgentPort]:
        return self._ports

    @property
    def all_links(self) -> dict[int, MavlinkLink]:
        """Every vehicle's link, the withdrawn ones too (logs, viewers)."""
        return {**{s: ln for s, (ln, _k) in self.withdrawn.items()}, **self.links}

    def scenario_time(self) -> float:
        """Where the run is on the scenario's clock (run.csv's t_s)."""
        return self.state.k_ref * self.T

    @property
    def scenario_t0_sim(self) -> float | None:
        """The scenario's t = 0 on the vehicles' clock, once the run has started."""
        st = self.state
        return None if st.t_next is None or st.from_rest else st.t_next - st.k_ref * self.T

    def vehicles_gone(self, sysids: tuple[int, ...], why: str) -> None:
        """Thread-safe: the launcher saw these vehicles' process exit; the control loop
        withdraws them at its next sample instead of waiting for their link to fall silent."""
        with self._lock:
            self._gone.update({s: why for s in sysids})

    def gone_why(self, s: int) -> str | None:
        """Why the launcher reported vehicle ``s`` gone (not yet taken), else None (any thread)."""
        with self._lock:
            return self._gone.get(s)

    def take_gone(self) -> dict[int, str]:
        """The vehicles reported gone since the last call (control thread)."""
        with self._lock:
            gone, self._gone = self._gone, {}
        return gone

    def write_fault_log(self) -> None:
        """``faults.json`` in the log dir (events and faults so far; what ``mavswarm metrics`` reads)."""
        self.record.write_faults(self.outcome.to_json())

    @property
    def stop_event(self) -> threading.Event:
        return self._stop

    def stop_with(self, exit_code: int) -> None:
        self.state.exit_code = exit_code
        self._stop.set()

    def set_phase(self, phase: Phase) -> None:
        with self._lock:
            self.state.phase = phase

    def handle_command(self, cmd: Command) -> tuple[ReplyStatus, str]:
        """The Zenoh queryable's handler: decide under the lock, queue the action."""
        with self._lock:
            st, c = self.state, self.config
            snap = self.links[self.leader_id].telemetry() if self.leader_id in self.links else None
            leader_z = float(snap.p_enu_m[2]) if snap is not None else math.nan
            on_ground = all((s := ln.telemetry()) is not None and s.landed_state is LandedState.ON_GROUND
                            for ln in self.links.values())
            # step k_ref is due (or being flown) at t_next: a switch starts after it
            switch_at = (st.k_ref + 1, st.t_next + self.T) if st.t_next is not None else None
            ctx = CommandContext(st.formation, st.info, leader_z, on_ground, tuple(self.followers),
                                 resolve=c.scenario_resolver, switch_at=switch_at, agents_here=tuple(self.hosted),
                                 arena=Arena.of(c.reference, c.formation, c.duration_s, self.T))  # not moved slots
            d = decide(st.phase, cmd, ctx)
            if d.accepted:
                st.phase = d.phase
                if d.action is not None:
                    self._actions.put(d.action)
        log.info("command %s: %s (%s)", cmd.code.name, d.status.name, d.message)
        return d.status, d.message

    def _connect(self) -> None:
        c = self.config
        # Retries within a bounded time and heartbeats at 2 Hz of sim time, so that lost datagrams
        # neither fail a command nor starve the vehicle's ground-station-loss failsafe (docs/faults.md).
        lcfg = LinkConfig(sim_rate_hint=c.speedup_hint, command_tries=10, heartbeat_period_sim_s=0.5,
                          signing=c.signing)
        lean = streams.lean(c.streams, len(self.hosted))
        period = streams.lean_period_s(self.T)
        # A vehicle streams to a link once it hears from it: a big swarm is connected a batch at a
        # time, each batch asked for lean streams before the next is heard, so the receive thread
        # never has the whole swarm's full rates to read (100 vehicles at ~144 messages/s each
        # starved it for seconds, and the requests' answers with it).
        batch = streams.CONNECT_BATCH if lean else len(self.hosted)
        hosted = list(self.hosted)
        for i in range(0, len(hosted), batch):
            group = {s: self._open_link(s, lcfg) for s in hosted[i:i + batch]}
            self.links.update(group)
            deadline = time.monotonic() + c.connect_timeout_s
            for link in group.values():
                link.wait_connected(max(0.1, deadline - time.monotonic()))
                link.wait_telemetry_after(-1.0, max(0.1, deadline - time.monotonic()))
            if lean:
                streams.request_lean(group, period, c.connect_timeout_s)
        log.info("connected to vehicles %s%s", sorted(self.links),
                 f" (lean streams, position and attitude every {period * 1e3:g} ms)" if lean else "")
        if lean:
            self.timing.telemetry_period_s = period  # (a vehicle that refused streams on the finer grid)
        self.warm_up()

    def _open_link(self, s: int, lcfg: LinkConfig) -> MavlinkLink:
        c = self.config
        host, bind = c.host_of(s), c.link_bind
        if c.log_dir is not None:
            return RecordingLink(s, c.ports[s], config=lcfg, params=c.params, hub=self.hub, host=host,
                                 bind_host=bind, tlog=TlogWriter(Path(c.log_dir) / f"vehicle-{s}.tlog"))
        return MavlinkLink(s, c.ports[s], config=lcfg, params=c.params, hub=self.hub, host=host, bind_host=bind)

    def set_timed(self, on: bool, sysids: Iterable[int] | None = None) -> None:
        """COM_OF_TIMED on every flown vehicle (``sysids``: only these) while the service streams
        setpoints (from OFFBOARD entry), 0 once it stops (hold, land, the end, exit), so that nobody
        flying the vehicle afterwards is read as timed; a vehicle that refuses it gets its setpoints
        on arrival. The vehicles also reset it themselves when they leave OFFBOARD, so it is set
        again at every OFFBOARD (re-)entry. Asked of all vehicles at once (off: a few tries each,
        within SHUTDOWN_REQUEST_S)."""
        want = None if sysids is None else set(sysids)
        links = {s: ln for s, ln in self.links.items() if (want is None or s in want) and (on or self.timed.get(s))}
        if not links:
            return
        value = (2.0 if self.config.lockstep else 1.0) if on else 0.0
        tries = actions.SWARM_TRIES if on else 3
        failed = each_link(links, lambda s, ln: ln.set_param(TIMED_PARAM, value, tries=tries),
                           self.config.connect_timeout_s if on else SHUTDOWN_REQUEST_S, f"{TIMED_PARAM} = {value:g}")
        for s in links:
            self.timed[s] = on and s not in failed
            if self.timed[s]:
                self.timed_ever.add(s)
            elif on:
                log.warning("vehicle %d refused %s: its setpoints act on arrival", s, TIMED_PARAM)

    def warm_up(self) -> None:
        """One P1 solve on the start state, then forgotten: a solver's first call costs tens of
        ms, which would otherwise land on the first control step after OFFBOARD entry."""
        c = self.config
        if self.leader is not None:
            view = view_of(self.snapshot(self.leader_id), c.model)
            t0 = time.perf_counter()
            self.leader.mpc.solve(leader_state(view), c.reference.stacked(0.0, self.T, c.leader.horizon))
            self.timing.cold_solve_wall_s = time.perf_counter() - t0  # what step 0 (cold again) costs
            self.leader.mpc.reset()

    def _open_bus(self) -> None:
        self.bus.open()
        self.bus.subscribe_states(None, on_state=self.inbox.put)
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
        try:
            self.record.open()  # first: metrics.json is written even when no vehicle answers
            self._open_bus()
            self._connect()
            threading.Thread(target=self._telemetry_loop, name="viewer-telemetry", daemon=True).start()
            if self.config.autostart:
                actions.autostart(self)
            self._loop()
            return self.outcome.exit_code(self.state.exit_code)
        except ServiceKilled as e:
            log.critical("fault: the service dies here (%s)", e)
            self.dead = True
            return ExitCode.SERVICE_KILLED
        finally:
            self._shutdown()

    def queue_action(self, action: Action) -> None:
        self._actions.put(action)

    def wait_leader_step(self) -> float | None:
        """A leaderless process, armed in OFFBOARD at rest: its t_0, the leader's next step;
        None (exit code 1) if none comes within ``fresh_timeout_s``."""
        c = self.config
        t0 = wait_leader_step(self.leader_id, lambda: self.inbox.stamps(self.leader_id),
                              lambda: self.sim_now(max(self.snapshot(s).t_sim_s for s in self.links)),
                              self.publish_at_rest, c.fresh_timeout_s, self._stop)
        if t0 is None and not self._stop.is_set():
            log.error("no data from the leader (agent %d) within %.0f s", self.leader_id, c.fresh_timeout_s)
            self.stop_with(1)
        return t0

    def _loop(self) -> None:
        st = self.state
        st.k_ref, st.t_next = 0, None
        while not self._stop.is_set():
            try:
                action = self._actions.get(timeout=0.0 if st.phase is Phase.RUNNING else 0.05)
                actions.execute(self, action)
                continue
            except queue.Empty:
                pass
            if st.phase is Phase.RUNNING and st.t_next is not None:
                self.faults.due(self, st.k_ref * self.T)
                if lifecycle.watch_remote_agents(self) or st.phase is not Phase.RUNNING:
                    continue  # e.g. the leader's process is gone: every follower held, the run ended
                try:
                    self._step(None if st.from_rest else st.t_next, st.k_ref * self.T)
                    st.from_rest = False
                except LinkError as e:  # not a vehicle's silence (that one is withdrawn): stop
                    log.error("stopping the run: %s", e)
                    self.stop_with(1)
                    return
                except Stopped:  # Ctrl-C while waiting for a (starved) vehicle's sample
                    return
                if st.phase is not Phase.RUNNING:  # a step withdrew the leader or the last vehicle
                    continue
                with self._lock:  # handle_command reads the pair
                    st.k_ref += 1
                    st.t_next += self.T
                if st.k_ref >= run_steps(self.config.duration_s, self.T):  # SET_SCENARIO may change it
                    actions.finish(self)
            elif st.phase is Phase.FINISHED and self.config.exit_when_done:
                return
            elif st.phase is Phase.LANDING and self.config.exit_when_done and actions.landed(self):
                log.info("every vehicle has landed: done")
                return

    # ------------------------------------------------------------ one control step
    def _step(self, t_k: float | None, t_ref: float) -> None:
        """Step k: sample at t_k - D, predict to t_k, solve (:func:`decide_step`), send u_k
        stamped t_k, publish; then log step k-1. ``t_k`` None: the first step from rest, solved
        on the latest sample before t_0 is put on the grid (docs/architecture.md)."""
        st, tm, c = self.state, self.timing, self.config
        tm.begin_step()
        if st.info_next is not None and st.k_ref >= st.info_next.from_step:
            actions.switch_info(self, st.info_next.info)
        rate, rtt = self.rate_rtt()
        if t_k is None:
            snaps = {s: self.snapshot(s) for s in self.links}
            t_solve = max(sn.t_sim_s for sn in snaps.values())
            at = {s: sn.t_sim_s for s, sn in snaps.items()}  # no prediction: at rest
        else:
            lead = tm.lead_s(rate, rtt, first=st.first_step)
            snaps = lifecycle.sample(self, t_k - lead - 1e-4, t_k)
            if self.state.phase is not Phase.RUNNING or not snaps:
                return
            t_solve = t_k
            # When each vehicle's u_k acts: t_k (timed), or on arrival, the median transport after its sample.
            at = {s: t_k if self.timed.get(s) else sn.t_sim_s + tm.transport_hat_s() for s, sn in snaps.items()}
        self.runclock.note(snaps)
        self.record.write_due(self.all_links, st.formation, self._heard)
        views = {s: view_of(sn, c.model) for s, sn in snaps.items()}
        merge_heard(self._heard, self.inbox.before(t_solve), st.info)  # kept: a vanished agent's data ages
        heard, heard_by = dict(self._heard), None
        if self.inbox.impaired:  # simulated neighbour links: what reached each follower
            for i in self.followers:
                merge_heard(self._heard_by.setdefault(i, {}), self.inbox.before(t_solve, i), st.info)
            heard_by = {i: dict(self._heard_by[i]) for i in self.followers}
        if st.k_ref == 0:  # before anyone published: neighbours at rest (as offline)
            for s, v in views.items():
                d0 = initial_neighbour_data(s, v, t_solve, self.T, c.follower.horizon, st.info)
                for h in [heard, *(heard_by or {}).values()]:
                    h.setdefault(s, d0)
        inp = StepInput(t_solve, t_ref, views, {s: self._predict_s(sn, at) for s, sn in snaps.items()},
                        {s: a - t_solve for s, a in at.items()}, dict(self.acting), heard, st.info,
                        frozenset(self.failsafes.held), st.first_step, heard_by)
        frozen = self.faults.frozen  # agents a [[fault]] stopped: no solve, no setpoint, nothing published
        out = decide_step(inp, self.leader if self.leader_id not in frozen else None,
                          {i: a for i, a in self.followers.items() if i not in frozen}, self._step_settings(),
                          time.perf_counter)
        self._take(out.decisions, out.leader_error, t_ref + inp.ahead_s.get(self.leader_id, 0.0))
        for i, f in out.freshness.items():
            self.failsafes.note(i, f, heard_by[i] if heard_by is not None else heard, t_solve, self.links[i])
        from_rest = t_k is None
        if t_k is None:
            t_k = st.t_next = self._t0_from_rest(t_solve, rate, rtt)
        if st.first_step:
            actions.restamp_neutral(self, t_k)
        for s, d in out.decisions.items():  # send, then publish: everyone at k-1 for all
            self.send(s, d.setpoint, t_k if self.timed.get(s) else None)
            if not from_rest:  # (a sample of a vehicle at rest is its state at t_0: no latency to speak of)
                self._note_latency(t_k, s, snaps[s].t_sim_s)
        lifecycle.check_vehicles(self, {s: sn for s, sn in snaps.items() if s not in frozen}, t_k)
        self._resume([i for i, f in out.freshness.items() if f.verdict is FreshVerdict.RESUME], t_k)
        sent = {s: self._ports[s].publish_state(st.info, t_k, d.published.x_tr, d.published.u_plan)
                for s, d in out.decisions.items() if s in self.links}
        self.record.due(t_k, t_ref, {s: (d.entry, d.predicted, sent[s]) for s, d in out.decisions.items()
                                     if s in sent})
        tm.end_step()
        st.first_step = False
        st.steps += 1

    def _step_settings(self) -> StepSettings:
        c = self.config
        return StepSettings(c.params, c.model, c.reference, self.T, self.failsafes.stale_s, self.failsafes.hold_s)

    def _take(self, decisions: Mapping[int, AgentDecision], leader_error: str | None, t_ref: float) -> None:
        """A step's decisions become what acts next; P1's failures and fallbacks are logged."""
        if leader_error is not None:
            log.error("leader P1 at t = %.2f s failed: %s; re-initialising P1", t_ref, leader_error)
        for s, d in decisions.items():
            self.acting[s] = d.setpoint
            note = self._notes.get(s, ViewerNote())
            if d.entry.leader:
                note = replace(note, target_enu_m=d.entry.target_enu_m)
                if d.entry.fallback is not None:
                    log.warning("leader P1 fallback %s at t = %.2f s from x0 = %s", d.entry.fallback, t_ref,
                                np.round(leader_state(d.predicted), 4).tolist())
            self._notes[s] = replace(note, solve_s=d.entry.solve_s)

    def _t0_from_rest(self, t_solve: float, rate: float, rtt: float | None) -> float:
        """Step 0 from rest, solved: its t_0. In a spread swarm's follower process the leader's;
        else the next grid point at least the first lead ahead, once it is within MAX_AHEAD_S."""
        if self.state.t0_given is not None:
            return self.state.t0_given
        tm = self.timing
        t_0 = tm.first_step_at(self.sim_now(t_solve), tm.lead_s(rate, rtt, first=True), rate)
        while self.sim_now(t_solve) < t_0 - MAX_AHEAD_S and not self._stop.is_set():
            self._stop.wait(0.002)
        return t_0

    def _predict_s(self, snap: VehicleTelemetry, at: Mapping[int, float]) -> float:
        """How far a sample is predicted: to when its setpoint acts; not at all when at rest on
        the ground (the models know no ground) or with latency compensation off."""
        if not self.config.compensate_latency or at_rest(snap):
            return 0.0
        return max(0.0, at[snap.sysid] - snap.t_sim_s)

    def rate_rtt(self) -> tuple[float, float | None]:
        """The vehicles' sim rate (speed-up) and the slowest link's round trip (wall s), if known."""
        rate = max((ln.sim_rate for ln in list(self.links.values())), default=self.config.speedup_hint)
        return rate, max((ln.rtt_s for ln in self.links.values() if ln.rtt_s is not None), default=None)

    def _bus_clock(self) -> float | None:
        """The vehicles' sim time for the bus's stamp check (on Zenoh's threads); None before any
        link has it. Worked out at most every BUS_CLOCK_REUSE_WALL_S: every neighbour message asks,
        and asking all N links for each of N agents' messages grew as N^2."""
        now = time.monotonic()
        wall, value = self._bus_clock_at
        if now - wall < BUS_CLOCK_REUSE_WALL_S:
            return value
        times = [t for ln in list(self.links.values()) if (t := ln.sim_time_now_estimate()) is not None]
        value = max(times) if times else None
        self._bus_clock_at = (now, value)
        return value

    def sim_now(self, default: float) -> float:
        """The swarm's sim time now: its slowest vehicle's (the links' TIMESYNC estimates). Stamps
        on this clock are never too far ahead for any vehicle; a vehicle of a host that runs
        ahead gets them late, and lockstep holds it until the swarm has caught up."""
        return min(((ln.sim_time_now_estimate() or default) for ln in list(self.links.values())), default=default)

    def clock_spread_s(self) -> float:
        """How far apart the vehicles' latest samples are in sim time (hosts lag independently)."""
        stamps = [sn.t_sim_s for ln in list(self.links.values()) if (sn := ln.telemetry()) is not None]
        return max(stamps) - min(stamps) if stamps else 0.0

    def snapshot(self, s: int) -> VehicleTelemetry:
        """Vehicle s's latest telemetry (there is one: ``_connect`` waited for it)."""
        snap = self.links[s].telemetry()
        if snap is None:
            raise LinkError(f"vehicle {s}: no telemetry yet")
        return snap

    def send(self, s: int, sp: Setpoint, stamp_s: float | None = None) -> None:
        if isinstance(sp, RotorSetpoint):
            self.setpoints.rotors(self.links[s], sp.omega_rad_s, stamp_s)
        else:
            self.setpoints.attitude(self.links[s], sp.q_wxyz_enu_flu, sp.thrust_n, stamp_s)

    def publish_at_rest(self) -> None:
        """A spread swarm's process about to start from rest: its agents' states at rest."""
        snaps = {s: self.snapshot(s) for s in self.links}
        for s, d in at_rest_states(snaps, self.config.model, self.T, self.config.follower.horizon,
                                   self.state.info).items():
            self._ports[s].publish_state(self.state.info, d.t_s, d.x_tr, d.u_plan)

    def forget_run(self) -> None:
        """A new run from t = 0: what the agents heard in the run before is not used, and
        viewers are not shown its errors and solve times as this run's."""
        self._heard.clear()
        self.inbox.clear()
        self._notes.clear()

    def flush_due_rows(self) -> None:
        """The steps stop (hold, land, the end): log the last step once its t_k sample is in."""
        self.record.flush_due(self.all_links, self.state.formation, self._heard, 0.5 + self.T)

    def _note_error(self, s: int, error_m: float, target: np.ndarray) -> None:
        """A logged row's formation error and target, for the viewers' telemetry."""
        self._notes[s] = replace(self._notes.get(s, ViewerNote()), error_m=error_m, target_enu_m=target)

    def _resume(self, followers: list[int], t_k: float) -> None:
        """Held followers whose data is fresh again: this step's setpoint goes once more untimed
        (the vehicle in HOLD keeps it), so OFFBOARD is accepted and flies it from the switch."""
        for i in followers:
            sp = self.acting[i]
            try:
                assert isinstance(sp, AttitudeSetpoint)
                self.set_timed(True, (i,))  # it went back to 0 when the vehicle left OFFBOARD
                self.setpoints.attitude(self.links[i], sp.q_wxyz_enu_flu, sp.thrust_n)
                self.links[i].set_mode(FlightMode.OFFBOARD)
            except LINK_ERRORS as e:  # stays held; the next fresh step tries again
                log.error("follower %d: OFFBOARD after HOLD failed: %s", i, e)
                continue
            self.failsafes.resumed(i, t_k)
            log.warning("follower %d: neighbour data fresh again: setpoint streamed, back in OFFBOARD", i)

    def _note_latency(self, t_k: float, sysid: int, t_sample_s: float) -> None:
        """The setpoint just sent: when it reached the vehicle (the link's TIMESYNC estimate of
        the vehicle's sim time now, plus half the round trip) against its sample and t_k."""
        link = self.links[sysid]
        now = link.sim_time_now_estimate()
        if now is None:
            return
        at_vehicle = now + 0.5 * (link.rtt_s or 0.0) * link.sim_rate
        acting = self.timing.note(t_k, t_sample_s, at_vehicle, bool(self.timed.get(sysid)), self.state.first_step)
        self.record.latency(t_k, sysid, t_sample_s, at_vehicle, acting)

    # ------------------------------------------------------------ viewers and shutdown
    def _telemetry_loop(self) -> None:
        n = 0
        while not self._stop.wait(VIEWER_PERIOD_WALL_S):
            if self.state.phase is Phase.RUNNING:
                try:
                    self.setpoints.keep_alive(self.links, skip=self.failsafes.held | set(self.faults.frozen))
                except LINK_ERRORS as e:  # e.g. a closed link at shutdown
                    log.debug("keep-alive: %s", e)
            n += 1
            if n % 5:
                continue
            self._publish_status()
            viewers.publish_telemetry(self, n // 5)

    def _publish_status(self, force: bool = False) -> None:
        viewers.publish_status(self, force)

    def _shutdown(self) -> None:
        lifecycle.shutdown(self, self._write_metrics)

    def _write_metrics(self) -> None:
        c, st, fs = self.config, self.state, self.failsafes
        self.record.write_metrics(
            scenario=c.scenario_name, info=st.info.value, duration_s=c.duration_s,
            omega_limits_rad_s=(c.params.omega_min_rad_s, c.params.omega_max_rad_s), timing=self.timing,
            control_steps=st.steps, timed={s: True for s in self.timed_ever},
            counters={**self.outcome.to_json(), "exit_code": self.outcome.exit_code(st.exit_code),
                      "stale_events": len(fs.stale_events), "offboard_reentries": fs.reengaged,
                      "late_samples": self.timing.late_samples,
                      "setpoint_keepalives": self.setpoints.resent, "held_followers": sorted(fs.held),
                      "follower_holds": fs.holds, "follower_resumes": fs.resumes,
                      "latency_compensation": c.compensate_latency, "lockstep": c.lockstep,
                      "bus": self.bus.rx_summary(), **self.runclock.figures(c.speedup_hint)})
