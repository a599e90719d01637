"""One control step's decisions, as a pure function: snapshots and neighbour data in, typed
setpoints, bus messages and log entries out. No I/O and no clock (the caller's timer times
the solves); the service samples before and sends, publishes and logs after
(docs/architecture.md, "Threads and time")."""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from gcs.agents import FollowerAgent, LeaderAgent, translational_state
from gcs.control.follower_mpc import InfoPattern, NeighbourData, OtherPaths
from gcs.control.references import Reference
from gcs.service.failsafe import Freshness, FreshVerdict, freshness
from gcs.service.predict import advance_neighbour, predict_follower_view, predict_leader_view
from vehicles.dynamics import DynamicsModel, KinematicView
from vehicles.params import QuadParams

__all__ = ["RotorSetpoint", "AttitudeSetpoint", "Setpoint", "LogEntry", "AgentDecision", "StepSettings",
           "StepInput", "StepOutcome", "decide_step"]


@dataclass(frozen=True)
class RotorSetpoint:
    """The leader's: rotor speeds (rotors 1 front, 2 right, 3 back, 4 left)."""

    omega_rad_s: np.ndarray


@dataclass(frozen=True)
class AttitudeSetpoint:
    """A follower's: attitude (body FLU -> world ENU) and collective thrust."""

    q_wxyz_enu_flu: np.ndarray
    thrust_n: float


Setpoint = RotorSetpoint | AttitudeSetpoint


@dataclass(frozen=True)
class LogEntry:
    """What the run log keeps of one agent's decision (its row is written once the t_k sample is in)."""

    leader: bool
    target_enu_m: np.ndarray | None  # the leader's reference position (a follower's slot is found at logging)
    euler_ref_rad: np.ndarray
    solve_s: float
    status: str
    fallback: enum.Enum | None


@dataclass(frozen=True)
class AgentDecision:
    setpoint: Setpoint
    published: NeighbourData  # what the agent puts on the bus at t_k
    entry: LogEntry
    predicted: KinematicView  # the state the solve started from (the sample predicted to t_k)


@dataclass(frozen=True)
class StepSettings:
    """What a step needs that does not change from step to step."""

    params: QuadParams
    model: DynamicsModel
    reference: Reference
    sample_s: float
    stale_s: float
    hold_s: float


@dataclass(frozen=True)
class StepInput:
    t_k: float  # the step's time (from rest: the latest sample's)
    t_ref_s: float  # where on the reference the step is (paused while held)
    views: Mapping[int, KinematicView]  # each hosted vehicle's sample
    predict_s: Mapping[int, float]  # how far each sample is predicted (0: not at all)
    ahead_s: Mapping[int, float]  # when each vehicle's setpoint acts, after t_k (0 when timed)
    acting: Mapping[int, Setpoint]  # what acts on each vehicle until then
    heard: Mapping[int, NeighbourData]  # the latest data of every agent, published before t_k
    info: InfoPattern
    held: frozenset[int]  # followers in HOLD on stale data
    starting: bool  # the first step after START/RESUME
    heard_by: Mapping[int, Mapping[int, NeighbourData]] | None = None  # per follower (simulated links), else heard


@dataclass(frozen=True)
class StepOutcome:
    decisions: Mapping[int, AgentDecision]  # the agents that solved
    freshness: Mapping[int, Freshness]  # every hosted follower's verdict
    leader_error: str | None = None  # P1 raised (it was reset; the vehicle keeps its last setpoint)


def decide_step(inp: StepInput, leader: LeaderAgent | None, followers: Mapping[int, FollowerAgent],
                cfg: StepSettings, timer: Callable[[], float]) -> StepOutcome:
    """P1 on the leader's predicted state, then P2/P3 of every follower whose data allows it."""
    decisions: dict[int, AgentDecision] = {}
    ahead = inp.ahead_s.get(leader.sysid, 0.0) if leader is not None else 0.0
    t_ref = inp.t_ref_s + ahead
    yaw_ref = float(cfg.reference.stacked(t_ref, cfg.sample_s, 1)[0, 5])
    leader_error = None
    if leader is not None:
        s = leader.sysid
        acting = inp.acting.get(s)
        omega = acting.omega_rad_s if isinstance(acting, RotorSetpoint) else np.zeros(4)
        pv = predict_leader_view(inp.views[s], omega, inp.predict_s[s], cfg.params, cfg.model)
        try:
            ls = leader.step(inp.t_k, pv, timer, t_ref_s=t_ref)
        except ValueError as e:  # e.g. a non-finite plan: the vehicle's keep-alive holds the last setpoint
            leader.mpc.reset()
            leader_error = str(e)
        else:
            pub = NeighbourData.publish(s, translational_state(pv), ls.published.u_plan, inp.t_k, inp.info)
            entry = LogEntry(True, ls.p_ref_enu_m, ls.euler_ref_rad, ls.solve_s, ls.result.status.name,
                             ls.result.fallback)
            decisions[s] = AgentDecision(RotorSetpoint(ls.omega_rad_s), pub, entry, pv)
            yaw_ref = float(ls.euler_ref_rad[2])
    verdicts: dict[int, Freshness] = {}
    shared: OtherPaths | None = None  # the others' paths, predicted once for the followers that hear alike
    for i, agent in followers.items():
        heard = inp.heard_by.get(i, inp.heard) if inp.heard_by is not None else inp.heard
        f = verdicts[i] = freshness(agent.neighbours, {j: d.t_s for j, d in heard.items()}, inp.t_k,
                                    cfg.stale_s, cfg.hold_s, held=i in inp.held, starting=inp.starting)
        if f.verdict not in (FreshVerdict.STEP, FreshVerdict.RESUME):
            continue
        acting = inp.acting.get(i)
        thrust = acting.thrust_n if isinstance(acting, AttitudeSetpoint) else 0.0
        pv = predict_follower_view(inp.views[i], thrust, inp.predict_s[i], cfg.params)
        dt = inp.ahead_s.get(i, 0.0)  # 0 when timed: everyone's state and data at t_k
        near = {j: advance_neighbour(heard[j], dt) for j in agent.neighbours} if dt > 0 else heard
        others: Mapping[int, NeighbourData] | OtherPaths | None = heard
        if heard is inp.heard:
            others = shared = agent.predict_others(heard, inp.t_k, reuse=shared)
        fs = agent.step(inp.t_k, pv, near, yaw_ref, timer, now_s=inp.t_k, others=others,
                        attitude_age_s=inp.predict_s[i])
        pub = NeighbourData.publish(i, translational_state(pv), fs.result.plan, inp.t_k, inp.info)
        entry = LogEntry(False, None, fs.euler_ref_rad, fs.solve_s, fs.result.status.name, fs.result.fallback)
        decisions[i] = AgentDecision(AttitudeSetpoint(fs.q_wxyz_enu_flu, fs.thrust_n), pub, entry, pv)
    return StepOutcome(decisions, verdicts, leader_error)
