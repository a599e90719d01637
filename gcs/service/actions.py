"""The control thread carrying out a decided command (:class:`~gcs.service.commands.Action`):
MAVLink requests to every vehicle, and the run state they change (docs/architecture.md)."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from gcs.control.info import InfoPattern
from gcs.control.steps import run_steps
from gcs.links.mavlink.link import CommandRejected, CommandTimeout, LinkError, MavlinkLink
from gcs.links.mavlink.telemetry import FlightMode, LandedState
from gcs.service.commands import Action, ActionKind, Phase
from gcs.service.config import InfoSwitch
from gcs.service.failsafe import LINK_ERRORS
from gcs.service.fanout import each_link
from gcs.service.predict import at_rest
from gcs.service.spread import wait_for_followers
from gcs.service.step import AttitudeSetpoint, RotorSetpoint, Setpoint
from vehicles import frames

if TYPE_CHECKING:
    from gcs.service.service import FormationService

__all__ = ["autostart", "execute", "finish", "new_run", "switch_info", "restamp_neutral", "to_every_vehicle",
           "landed", "wait_landed", "OFFBOARD_PRESTREAM_SIM_S"]

log = logging.getLogger(__name__)

SWARM_TRIES = 10  # a request to the whole swarm at once: tries per vehicle (a starved host answers late)
ALIGNED_S = 0.1  # sim s: vehicles' latest samples this close count as one clock ...
ALIGN_WALL_S = 20.0  # ... waited for at most this long before a start
OFFBOARD_PRESTREAM_SIM_S = 0.5  # neutral setpoints streamed this long before OFFBOARD (PX4: > 2 Hz first) ...
OFFBOARD_STREAM_PERIOD_SIM_S = 0.05  # ... at 20 Hz, so lost datagrams do not fail the switch
MODE_RETRY_WALL_S = 5.0  # a refused OFFBOARD switch is retried (setpoints streamed in between) this long
LAND_SPEED_BOUND_M_S = 0.5  # below the vehicles' 0.7 m/s: how long a landing may take (wait_landed)
LANDING_WAIT_MAX_WALL_S = 60.0


def autostart(svc: FormationService) -> None:
    """START at once; the leader's process of a spread swarm first waits for its followers."""
    if svc.leader is not None:
        remote = set(svc.state.formation.followers) - set(svc.hosted)
        wait_for_followers(remote, svc.bus.alive, svc.config.followers_wait_s, svc.stop_event)
    svc.set_phase(Phase.RUNNING)
    svc.queue_action(Action(ActionKind.START))


def execute(svc: FormationService, a: Action) -> None:
    """One action; a refused MAVLink request is reported and the service stays up."""
    log.info("action %s", a.kind.name)
    k, st = a.kind, svc.state
    try:
        if k is ActionKind.ARM:
            to_every_vehicle(svc, lambda ln: ln.arm(tries=SWARM_TRIES), "ARM")
        elif k is ActionKind.TAKEOFF:
            assert a.altitude_m is not None
            for link in svc.links.values():
                link.takeoff(a.altitude_m)
        elif k is ActionKind.START:
            new_run(svc)
            enter_offboard(svc, arm=True)
        elif k is ActionKind.RESUME:
            enter_offboard(svc, arm=False)
        elif k in (ActionKind.HOLD, ActionKind.LAND):
            svc.flush_due_rows()
            st.t_next = None
            try:
                to_every_vehicle(svc, lambda ln: ln.set_mode(FlightMode.HOLD, tries=SWARM_TRIES)
                                 if k is ActionKind.HOLD else ln.land(tries=SWARM_TRIES), k.name)
            finally:  # setpoints stop here: timed setpoints off (COM_OF_TIMED 0)
                svc.set_timed(False)
        elif k is ActionKind.DISARM:
            for link in svc.links.values():
                link.disarm()
        elif k is ActionKind.SET_INFO and a.from_step is not None:  # RUNNING: at that step boundary
            assert a.info is not None
            st.info_next = InfoSwitch(a.info, a.from_step)
        elif k is ActionKind.SET_INFO:
            assert a.info is not None
            st.info_next = None
            st.info = a.info
            svc.build_agents()
        elif k is ActionKind.SET_FORMATION:
            assert a.formation is not None
            svc.base_formation = st.formation = a.formation.without(svc.lost_agents & set(a.formation.followers))
            for i, agent in svc.followers.items():
                agent.mpc.set_offsets(st.formation.offsets(i))
        elif k is ActionKind.SET_SCENARIO:
            _set_scenario(svc, a)
        elif k is ActionKind.SET_SPEEDUP:
            assert a.speedup is not None
            _set_speedup(svc, a.speedup)
    except LINK_ERRORS as e:  # a refused MAVLink command: report, keep the service up
        log.error("action %s failed: %s", k.name, e)
        if k is ActionKind.START and svc.config.autostart and svc.config.exit_when_done:
            svc.stop_with(1)  # unattended: nobody would send START again; do not idle forever


def new_run(svc: FormationService) -> None:
    """START: the scenario from its t = 0. After a run (finished, paused or landed) the step
    counter, the agents (warm starts, P1), what was heard and the failsafes start over, and
    with ``--log-dir`` the run before's files are kept beside the new ones (``RunRecorder.roll``)."""
    if _start_over(svc):
        log.info("run %d: the scenario again from its t = 0 (%d steps)", svc.state.runs,
                 run_steps(svc.config.duration_s, svc.T))


def _start_over(svc: FormationService) -> bool:
    """Everything a run changed back to a run's start, once steps were flown since the last
    start (so START after SET_SCENARIO does it once); False if there was nothing to undo."""
    st = svc.state
    if st.steps == st.run_from_step:
        return False
    svc.flush_due_rows()
    st.runs += 1
    st.run_from_step = st.steps
    svc.record.roll(st.runs - 1)
    if st.info_next is not None:  # a switch pending from the run before: its step numbers restart
        st.info = st.info_next.info
        st.info_next = None
    st.k_ref, st.t_next = 0, None
    svc.build_agents()
    svc.forget_run()
    svc.failsafes.held.clear()
    svc.failsafes.stale.clear()
    svc.warm_up()
    return True


def to_every_vehicle(svc: FormationService, request: Callable[[MavlinkLink], object], what: str) -> None:
    """``request`` to every vehicle at once (a swarm of 100 asked one after the other waits on
    each starved one in turn); raises LinkError naming every vehicle that refused or did not
    answer, after all have been asked."""
    c = svc.links[next(iter(svc.links))].config if svc.links else None
    deadline = 5.0 + (c.command_timeout_s * SWARM_TRIES + c.in_progress_timeout_s if c is not None else 0.0)
    failed = each_link(svc.links, lambda _s, ln: request(ln), deadline, what)
    if failed:
        raise LinkError(f"{what} failed for vehicle(s) {sorted(failed)}: "
                        f"{failed[min(failed)]}{' ...' if len(failed) > 1 else ''}")


def finish(svc: FormationService) -> None:
    """The scenario's steps are flown: hold (or land) every vehicle."""
    svc.flush_due_rows()
    land = svc.config.land_at_end
    log.info("scenario done after %d steps: %s", svc.state.k_ref, "landing" if land else "holding")
    try:
        to_every_vehicle(svc, lambda ln: ln.land(tries=SWARM_TRIES) if land
                         else ln.set_mode(FlightMode.HOLD, tries=SWARM_TRIES), "LAND" if land else "HOLD")
    except LINK_ERRORS as e:  # one vehicle's refusal does not leave the run going
        log.error("%s at the end: %s", "LAND" if land else "HOLD", e)
    finally:
        svc.set_timed(False)
        svc.set_phase(Phase.LANDING if land else Phase.FINISHED)
    if land and svc.config.exit_when_done:
        svc.request_stop()


def _set_speedup(svc: FormationService, speedup: float) -> None:
    """Every vehicle's SIM_SPEEDUP, one after the other (each rebases its own clock, so sim
    time stays continuous); then the wall-clock pacing follows."""
    old = svc.config.speedup_hint
    for link in svc.links.values():
        link.set_param("SIM_SPEEDUP", speedup)
        link.rate_changed(speedup)
    svc.config = replace(svc.config, speedup_hint=speedup)
    svc.timing.rate_changed(speedup / old if old > 0 else 1.0)
    svc.setpoints.max_age_wall_s *= max(0.1, old) / max(0.1, speedup)
    log.info("speed-up %g -> %g on vehicles %s", old, speedup, sorted(svc.links))


def _set_scenario(svc: FormationService, a: Action) -> None:
    """Not RUNNING: swap reference, formation and duration, rebuild the agents, and restart
    the reference clock, so the next START/RESUME flies it from its t = 0 from where the
    vehicles are now."""
    assert a.formation is not None and a.scenario is not None
    st = svc.state
    duration_s = a.duration_s if a.duration_s is not None else svc.config.duration_s
    svc.config = replace(svc.config, reference=a.reference, formation=a.formation, scenario_name=a.scenario,
                         duration_s=duration_s)
    svc.base_formation = a.formation
    st.formation = a.formation.without(svc.lost_agents & set(a.formation.followers))
    if not _start_over(svc):  # nothing flown yet: the agents are still rebuilt for the new scenario
        if st.info_next is not None:  # a switch pending from the run before: its step numbers restart
            st.info = st.info_next.info
            st.info_next = None
        svc.build_agents()
        st.k_ref, st.t_next = 0, None
        svc.warm_up()  # the new P1's first (cold) solve, not on the first step
    log.info("scenario %s set: %s, %d steps", a.scenario, type(a.reference).__name__,
             run_steps(svc.config.duration_s, svc.T))


def switch_info(svc: FormationService, info: InfoPattern) -> None:
    """P2 <-> P3 in place at a step boundary (warm starts and P1's state kept): from this step
    every hosted agent publishes the new kind; what was heard in the old kind stays usable."""
    st = svc.state
    was, st.info = st.info, info
    st.info_next = None
    if svc.leader is not None:
        svc.leader.info = info
    for agent in svc.followers.values():
        agent.config = replace(agent.config, info=info)
        agent.mpc.config = replace(agent.mpc.config, info=info)
    log.info("information pattern %s -> %s from step %d", was.value, info.value, st.k_ref)


def enter_offboard(svc: FormationService, arm: bool) -> None:
    """Arm, stream a neutral setpoint, switch to OFFBOARD (as PX4 requires), and time the
    first step: u_0 is stamped t_0, so it acts from t_0 as offline from t = 0. From rest t_0
    is chosen after step 0's solve; in the air before it."""
    st = svc.state
    _align_clocks(svc)
    if arm:
        to_every_vehicle(svc, lambda ln: ln.arm(tries=SWARM_TRIES), "ARM")
    svc.set_timed(True)  # a vehicle resets COM_OF_TIMED whenever it leaves OFFBOARD
    svc.failsafes.held.clear()
    svc.engaged.clear()
    for s, link in svc.links.items():
        _send_neutral(svc, s, link)
    _stream_neutral(svc, OFFBOARD_PRESTREAM_SIM_S)
    # when each switches does not matter: all wait for t_0
    to_every_vehicle(svc, lambda ln: _offboard(svc, ln), "OFFBOARD")
    rate, rtt = svc.rate_rtt()
    now = svc.sim_now(max(svc.snapshot(s).t_sim_s for s in svc.links))
    st.from_rest = all(at_rest(svc.snapshot(s)) for s in svc.links)
    if st.from_rest and st.k_ref == 0 and svc.spread:  # (a waiting follower process repeats it)
        svc.publish_at_rest()
    st.t0_given = None
    if svc.leader is None and st.k_ref == 0:  # a spread swarm's follower process: the leader's t_0
        st.t0_given = svc.wait_leader_step()
        if st.t0_given is None:
            return
    t_next = now if st.from_rest else svc.timing.first_step_at(now, svc.timing.lead_s(rate, rtt, first=True), rate)
    if st.t0_given is not None and not st.from_rest:
        t_next = st.t0_given
    st.t_next = t_next
    st.first_step = True
    log.info("OFFBOARD at t_sim ~ %.3f s; step %d at t = %.3f s", now, st.k_ref, t_next)


def _offboard(svc: FormationService, link: MavlinkLink) -> None:
    """OFFBOARD right after the neutral setpoint once more (a vehicle refuses the switch when its
    last setpoint is older than COM_OF_LOSS_T, as a swarm asked all at once can make it)."""
    svc.send(link.sysid, svc.neutral[link.sysid])
    _switch_offboard(svc, link)


def _align_clocks(svc: FormationService) -> None:
    """Before t_0 is chosen: wait (at most ALIGN_WALL_S) until every vehicle host has caught up
    with the swarm's clock, so all start from the same instant as offline. A host starved of
    CPU lags on its own; past the wait the swarm starts on its slowest vehicle's clock."""
    deadline = time.monotonic() + ALIGN_WALL_S
    spread = svc.clock_spread_s()
    if spread <= ALIGNED_S:
        return
    log.warning("the vehicles' clocks are %.2f s apart (a vehicle host starved of CPU): waiting for them", spread)
    while spread > ALIGNED_S and time.monotonic() < deadline and not svc.stop_event.wait(0.1):
        spread = svc.clock_spread_s()
    (log.info if spread <= ALIGNED_S else log.warning)(
        "the vehicles' clocks are %.2f s apart: starting on the slowest one's", spread)


def _stream_neutral(svc: FormationService, duration_sim_s: float) -> None:
    """Stream every vehicle's neutral setpoint at 20 Hz of sim time for ``duration_sim_s``."""
    rate = max(0.1, svc.rate_rtt()[0])
    for _ in range(max(1, math.ceil(duration_sim_s / OFFBOARD_STREAM_PERIOD_SIM_S))):
        if svc.stop_event.wait(OFFBOARD_STREAM_PERIOD_SIM_S / rate):
            return
        for s in list(svc.links):
            if s in svc.neutral:
                svc.send(s, svc.neutral[s])


def _switch_offboard(svc: FormationService, link: MavlinkLink) -> None:
    """OFFBOARD, retried for MODE_RETRY_WALL_S with setpoints streamed in between: a vehicle
    refuses it while no setpoint of the last COM_OF_LOSS_T arrived (all lost, say)."""
    deadline = time.monotonic() + MODE_RETRY_WALL_S
    while True:
        try:
            link.set_mode(FlightMode.OFFBOARD, tries=SWARM_TRIES)
            return
        except (CommandRejected, CommandTimeout) as e:
            if time.monotonic() > deadline or svc.stop_event.is_set():
                raise
            log.warning("vehicle %d: OFFBOARD not taken (%s): streaming setpoints, then again", link.sysid, e)
            _stream_neutral(svc, 3 * OFFBOARD_STREAM_PERIOD_SIM_S)


def landed(svc: FormationService) -> bool:
    """Every flown vehicle is disarmed (landed: a vehicle disarms itself after touch-down)."""
    return all((snap := link.telemetry()) is None or not snap.armed for link in svc.links.values())


def wait_landed(svc: FormationService) -> None:
    """Wait (bounded) until every flown vehicle has landed: as long as the highest one takes
    at LAND_SPEED_BOUND_M_S, plus 5 s, at most LANDING_WAIT_MAX_WALL_S; a second stop request
    ends the wait at once. The links stay open meanwhile, so their heartbeats keep flowing."""
    heights = [float(snap.p_enu_m[2]) for link in svc.links.values()
               if (snap := link.telemetry()) is not None and snap.armed]
    if not heights:
        return
    rate = max(0.1, svc.rate_rtt()[0])
    budget = min(LANDING_WAIT_MAX_WALL_S, (max(heights) / LAND_SPEED_BOUND_M_S + 5.0) / rate)
    log.info("waiting up to %.1f s for %d vehicle(s) to land", budget, len(heights))
    deadline = time.monotonic() + budget
    while not landed(svc):
        if svc.stop_again or time.monotonic() > deadline:
            log.warning("vehicles %s still armed: not waiting any longer", sorted(
                s for s, ln in svc.links.items() if (t := ln.telemetry()) is not None and t.armed))
            return
        time.sleep(0.05)
    log.info("every vehicle has landed")


def _send_neutral(svc: FormationService, s: int, link: MavlinkLink) -> None:
    """What a vehicle holds until t_0: on the ground rotors still / no thrust, in the air hover."""
    snap = svc.snapshot(s)
    grounded = snap.landed_state is LandedState.ON_GROUND
    p = svc.config.params
    sp: Setpoint
    if s == svc.leader_id:
        sp = RotorSetpoint(np.zeros(4) if grounded else np.full(4, p.hover_omega_rad_s))
    else:
        sp = AttitudeSetpoint(frames.euler_to_quat(0.0, 0.0, float(snap.euler_rad[2])),
                              0.0 if grounded else p.mass_kg * p.g_m_s2)
    svc.neutral[s] = svc.acting[s] = sp
    svc.send(s, sp)


def restamp_neutral(svc: FormationService, t_0: float) -> None:
    """The neutral setpoint once more, stamped t_0 - T (past: it acts on arrival): the
    stream's step -1, so a lockstep vehicle knows the period from u_0 on."""
    for s in svc.links:
        if svc.timed.get(s) and s in svc.neutral:
            svc.send(s, svc.neutral[s], t_0 - svc.T)
