"""A swarm that survives faults: what the service does when a vehicle or an agent goes away.

Every step of a run the service reads each vehicle's HEARTBEAT (mode, armed, MAV_STATE) and
link, and :func:`classify` (pure) says what happened to it; the rest carries the policy out
(docs/faults.md, "Policies"):

- a vehicle whose own failsafe put it in HOLD (setpoints late) is put back in OFFBOARD;
- a vehicle lost (nothing received for ``LinkConfig.lost_after_s``), landed, disarmed or
  moved out of OFFBOARD by someone else, or landing on its ground-station-loss failsafe, is
  *withdrawn*: no more setpoints, its agent stops and leaves the bus (its liveliness token
  goes), and the run goes on with the others;
- the orphans of a withdrawn or vanished follower agent are re-targeted to the next agents
  up the graph (:meth:`gcs.control.formation.Formation.without`: every slot stays where it
  was); without the leader nothing is up the graph, so every follower holds and the run ends.

Each of these is an event of the run's :class:`~gcs.service.outcome.RunOutcome`, which makes
the exit code.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

from gcs.control.steps import run_steps
from gcs.links.mavlink.link import LinkError, LinkLost, LinkTimeout, MavlinkLink
from gcs.links.mavlink.telemetry import FlightMode, VehicleTelemetry
from gcs.links.wire import Role
from gcs.service import actions, viewers
from gcs.service.commands import Phase
from gcs.service.failsafe import LINK_ERRORS
from gcs.service.fanout import SHUTDOWN_REQUEST_S, Stopped, each_link
from gcs.service.outcome import EventKind
from vehicles.mavlink_io import mav
from vehicles.param_table import TIMED_PARAM

if TYPE_CHECKING:
    from gcs.service.service import FormationService

__all__ = ["Verdict", "classify", "check_vehicles", "vehicle_lost", "withdraw", "watch_remote_agents",
           "retarget", "hold_followers", "sample", "shutdown"]

log = logging.getLogger(__name__)

SAMPLE_SLACK_S = 0.05  # sim s past t_k: how long a step waits for a vehicle's sample (then its latest)
LOCKSTEP_SAMPLE_WAIT_WALL_S = 0.3  # lockstep: a vehicle that answers while its clock stands still this long


class Verdict(enum.Enum):
    """What a flown vehicle's telemetry says at one step."""

    OK = "ok"
    LOST = "lost"  # nothing received for the link's window
    DISARMED = "disarmed"  # by someone else
    LANDED = "landed"  # LAND, not by us
    MODE_CHANGED = "mode_changed"  # out of OFFBOARD (HOLD, TAKEOFF, ...), not by us
    FAILSAFE_HOLD = "failsafe_hold"  # its offboard-loss failsafe (setpoints late)
    FAILSAFE_LAND = "failsafe_land"  # its ground-station-loss failsafe


_EVENT = {Verdict.LOST: EventKind.VEHICLE_LOST, Verdict.DISARMED: EventKind.DISARMED,
          Verdict.LANDED: EventKind.LANDED, Verdict.MODE_CHANGED: EventKind.MODE_CHANGED,
          Verdict.FAILSAFE_LAND: EventKind.FAILSAFE_LAND, Verdict.FAILSAFE_HOLD: EventKind.FAILSAFE_HOLD}
_WHY = {Verdict.LOST: "lost (nothing received)", Verdict.DISARMED: "disarmed by someone else",
        Verdict.LANDED: "landed by someone else", Verdict.MODE_CHANGED: "moved out of OFFBOARD by someone else",
        Verdict.FAILSAFE_LAND: "landing on its ground-station-loss failsafe"}


def classify(snap: VehicleTelemetry | None, *, connected: bool, settled: bool, held_by_us: bool) -> Verdict:
    """One vehicle's verdict. ``settled``: its HEARTBEAT answers our last mode command (until
    then its mode is not read); ``held_by_us``: we put it in HOLD (stale neighbour data)."""
    if not connected:
        return Verdict.LOST
    if snap is None or not settled:
        return Verdict.OK
    critical = snap.system_status == mav.MAV_STATE_CRITICAL  # the vehicle reports a failsafe
    if not snap.armed:
        return Verdict.DISARMED
    if snap.mode is FlightMode.OFFBOARD:
        return Verdict.OK
    if snap.mode is FlightMode.HOLD:
        if critical:
            return Verdict.FAILSAFE_HOLD
        return Verdict.OK if held_by_us else Verdict.MODE_CHANGED
    if snap.mode is FlightMode.LAND:
        return Verdict.FAILSAFE_LAND if critical else Verdict.LANDED
    return Verdict.MODE_CHANGED


def check_vehicles(svc: FormationService, snaps: Mapping[int, VehicleTelemetry], t_k: float) -> None:
    """RUNNING, after a step's setpoints went out: classify every vehicle sampled (``snaps``) and act."""
    for s in list(svc.links):
        if s not in snaps:
            continue
        link = svc.links[s]
        v = classify(snaps[s], connected=link.connected, settled=link.mode_settled,
                     held_by_us=s in svc.failsafes.held)
        if v is Verdict.OK:
            if snaps[s].mode is FlightMode.OFFBOARD and link.mode_settled:
                svc.engaged.add(s)
            continue
        # Out of OFFBOARD and not seen in it since our own last try (an OFFBOARD refused, or a
        # failsafe's mark cleared by our refused re-entry): still ours, so try again.
        untaken = v is Verdict.MODE_CHANGED and snaps[s].mode is FlightMode.HOLD and s not in svc.engaged
        if v is Verdict.FAILSAFE_HOLD or untaken:  # this step's setpoint was just sent: OFFBOARD is accepted
            if v is Verdict.FAILSAFE_HOLD:
                svc.outcome.add(EventKind.FAILSAFE_HOLD, svc.scenario_time(), s,
                                f"vehicle {s}: its offboard-loss failsafe put it in HOLD: re-entering OFFBOARD")
            svc.engaged.discard(s)
            try:
                svc.set_timed(True, (s,))  # the vehicle reset its COM_OF_TIMED when it left OFFBOARD
                link.set_mode(FlightMode.OFFBOARD)
                svc.failsafes.reengaged += 1
            except LINK_ERRORS as e:
                log.error("vehicle %d: OFFBOARD re-entry failed: %s", s, e)
            continue
        withdraw(svc, s, _EVENT[v], f"vehicle {s} {_WHY[v]}: withdrawn (no more setpoints; its agent stops)")


def vehicle_lost(svc: FormationService, s: int, why: str) -> None:
    """A flown vehicle's link failed (a wait gave up, or the launcher saw its process exit)."""
    if s in svc.links:
        withdraw(svc, s, EventKind.VEHICLE_LOST, f"vehicle {s} lost ({why}): withdrawn; the others fly on")


def withdraw(svc: FormationService, s: int, kind: EventKind, text: str) -> None:
    """Stop flying vehicle ``s`` and its agent; the run goes on with the others."""
    link = svc.links.pop(s, None)
    if link is None:
        return
    svc.withdrawn[s] = (link, kind)
    svc.setpoints.forget(s)
    svc.acting.pop(s, None)
    svc.neutral.pop(s, None)
    svc.failsafes.held.discard(s)
    svc.outcome.add(kind, svc.scenario_time(), s, text)
    if kind is not EventKind.VEHICLE_LOST and link.connected:  # no longer ours: its setpoints act on arrival
        try:
            link.set_param(TIMED_PARAM, 0.0, tries=2)
        except LINK_ERRORS as e:
            log.warning("vehicle %d: %s not reset: %s", s, TIMED_PARAM, e)
    port = svc.ports.get(s)
    if port is not None:
        port.withdraw()  # its liveliness token goes: other processes re-target its orphans
    if s == svc.leader_id:
        svc.leader = None
        hold_followers(svc, f"the leader's vehicle {s} is withdrawn")
        return
    svc.followers.pop(s, None)
    svc.lost_agents.add(s)
    retarget(svc)
    if not svc.links:
        log.error("no vehicle left to fly: finishing")
        svc.set_phase(Phase.FINISHED)


def watch_remote_agents(svc: FormationService) -> bool:
    """Agents of other processes whose liveliness token was seen and is gone: the leader ->
    every follower here holds (True: the run ends); a follower -> its orphans re-target."""
    alive = svc.bus.alive()
    gone = []
    for j in svc.state.formation.agents:
        if j in svc.hosted or j in svc.lost_agents:
            continue
        if (Role.LEADER if j == svc.leader_id else Role.FOLLOWER, j) in alive:
            svc.remote_seen.add(j)
        elif j in svc.remote_seen:
            gone.append(j)
    for j in gone:
        if _finished(svc, j):  # it flew its last step and exited: not lost
            log.info("agent %d's process finished the scenario and is gone", j)
            if j == svc.leader_id:
                actions.finish(svc)
                return True
            svc.lost_agents.add(j)
            continue
        svc.outcome.add(EventKind.AGENT_LOST, svc.scenario_time(), j,
                        f"agent {j}'s process is gone (its liveliness token)")
        if j == svc.leader_id:
            hold_followers(svc, f"the leader's process (agent {j}) is gone")
            return True
        svc.lost_agents.add(j)
    if gone:
        retarget(svc)
    return False


def _finished(svc: FormationService, j: int) -> bool:
    """Agent j of another process published its state of the scenario's last step: it
    publishes one a step, numbered from 0 (a process that joined later than j counts its own
    steps from its join, so j's count, not our clock, tells)."""
    seq = svc.inbox.last_seq(j)
    return seq is not None and seq >= run_steps(svc.config.duration_s, svc.T) - 1


def retarget(svc: FormationService) -> None:
    """Re-target every hosted follower whose neighbours are lost (their slots stay)."""
    new = svc.base_formation.without(svc.lost_agents)
    for i, agent in svc.followers.items():
        old, now = agent.mpc.offsets, new.offsets(i)
        if set(old) == set(now):
            continue
        agent.mpc.set_offsets(now)
        svc.outcome.add(EventKind.RETARGETED, svc.scenario_time(), i,
                        f"follower {i}: neighbour(s) {sorted(set(old) - set(now))} lost: now follows "
                        f"{sorted(now)}, its slot kept")
    with svc.lock:
        svc.state.formation = new


def hold_followers(svc: FormationService, why: str) -> None:
    """No leader: every vehicle flown here holds where it is, and the run ends (FINISHED)."""
    svc.flush_due_rows()
    for s, link in svc.links.items():
        try:
            link.set_mode(FlightMode.HOLD)
        except LINK_ERRORS as e:
            log.error("vehicle %d: HOLD failed: %s", s, e)
    svc.set_timed(False)
    svc.outcome.add(EventKind.FOLLOWERS_HELD, svc.scenario_time(), None,
                    f"{why}: every follower here holds (nothing is up the graph); the run ends")
    svc.set_phase(Phase.FINISHED)


def sample(svc: FormationService, after_s: float, t_k: float) -> dict[int, VehicleTelemetry]:
    """Every flown vehicle's sample stamped after ``after_s``. With lockstep each is waited for
    as long as its (possibly starved) host takes, until its link is lost (the swarm waits for
    it, and a stop request ends the wait: ``Stopped``). Without, each is waited for until the
    vehicles' clock reads t_k + SAMPLE_SLACK_S; one that is not in by then (lost, late, a
    dead vehicle) is replaced by that vehicle's latest, predicted further, so that one
    vehicle never stalls the others' steps. A vehicle whose link fails is withdrawn."""
    for s, why in svc.take_gone().items():
        vehicle_lost(svc, s, why)
    snaps: dict[int, VehicleTelemetry] = {}
    if svc.config.lockstep:
        for s, link in list(svc.links.items()):
            try:
                snaps[s] = _lockstep_sample(svc, link, after_s)
            except LinkError as e:
                vehicle_lost(svc, s, str(e))
        return snaps
    rate = max(0.1, svc.rate_rtt()[0])
    wait_s = max(0.0, (t_k + SAMPLE_SLACK_S - svc.sim_now(t_k)) / rate)
    deadline = time.monotonic() + min(5.0, wait_s)
    for s, link in list(svc.links.items()):
        try:
            snaps[s] = link.wait_telemetry_after(after_s, max(0.0, deadline - time.monotonic()))
        except LinkTimeout:
            if (snap := link.telemetry()) is not None:
                snaps[s] = snap
                svc.timing.sample_lost()
        except LinkError as e:
            vehicle_lost(svc, s, str(e))
    return snaps


def _lockstep_sample(svc: FormationService, link: MavlinkLink, after_s: float) -> VehicleTelemetry:
    """With lockstep: vehicle ``link``'s first sample after ``after_s``, waited for as long as its
    (possibly starved, or stopped) host takes; only the link's lost verdict or a stop request
    (``Stopped``) ends the wait. But a vehicle whose clock stands still (no newer stamp for
    LOCKSTEP_SAMPLE_WAIT_WALL_S) while it still answers (TIMESYNC, at least once a second) is
    waiting for its own timed setpoint: the sample asked for was lost on the way
    (``--link-loss``), so its latest is taken (predicted further, as a late one is) instead of
    the two waiting for each other for ever."""
    stamp, still_since = link.telemetry_stamp_s, time.monotonic()
    while True:
        try:
            return link.wait_telemetry_after(after_s, 0.1)
        except LinkTimeout:
            if svc.stop_event.is_set():
                raise Stopped from None
        if (why := svc.gone_why(link.sysid)) is not None:  # its process exited: not waited for
            raise LinkLost(f"vehicle {link.sysid}: {why}")
        now_stamp, now = link.telemetry_stamp_s, time.monotonic()
        if now_stamp == -math.inf:
            continue
        if now_stamp != stamp:
            stamp, still_since = now_stamp, now
        elif (now - still_since > LOCKSTEP_SAMPLE_WAIT_WALL_S and link.last_rx_wall_s > still_since
              and (snap := link.telemetry()) is not None):
            svc.timing.sample_lost()
            return snap


def shutdown(svc: FormationService, write_metrics: Callable[[], None]) -> None:
    """The service's end: land (or hold) what is still flying if the run was interrupted and
    wait (bounded) for the landing, reset COM_OF_TIMED, write the logs, close everything. After
    an in-process kill (``svc.dead``) only the sockets close, as a SIGKILL would leave them."""
    c, st = svc.config, svc.state
    if svc.dead:
        svc.stop_event.set()
        for link in svc.all_links.values():
            link.close()
        svc.hub.close()
        svc.bus.close()
        svc.record.close()
        return
    # Ctrl-C / SIGTERM: also a finished run's (hovering) or a taken-off swarm's vehicles land
    interrupted = svc.stop_event.is_set() and st.phase in (Phase.RUNNING, Phase.HELD, Phase.FINISHED, Phase.ARMED)
    svc.stop_event.set()
    try:
        if interrupted:  # every armed vehicle at once, within SHUTDOWN_REQUEST_S whatever they do
            armed = {s: ln for s, ln in svc.links.items() if (snap := ln.telemetry()) is not None and snap.armed}
            each_link(armed, lambda s, ln: ln.land() if c.land_on_exit else ln.set_mode(FlightMode.HOLD),
                      SHUTDOWN_REQUEST_S, "LAND on exit" if c.land_on_exit else "HOLD on exit")
        if (interrupted and c.land_on_exit) or st.phase is Phase.LANDING:
            actions.wait_landed(svc)  # bounded; the links' heartbeats keep the vehicles' failsafes quiet
        try:
            svc.flush_due_rows()
        except LINK_ERRORS as e:  # nothing recorded so far is lost: the log is flushed per step
            log.error("last log row not written: %s", e)
        if svc.links:
            svc.set_timed(False)
        viewers.publish_last(svc)
    finally:  # metrics.json is written whatever happened before
        recorded = svc.record.recording
        svc.record.close()
        if recorded:
            try:
                svc.write_fault_log()
                write_metrics()
            except (OSError, ValueError, KeyError) as e:
                log.error("metrics.json not written: %s", e)
        for link in svc.all_links.values():
            link.close()
        svc.hub.close()
        svc.bus.close()
