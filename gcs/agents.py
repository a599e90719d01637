"""The formation's agents as pure step functions, shared by the offline runner and the service.

An agent turns what it measures (its vehicle's state) and what it heard (its neighbours'
latest :class:`NeighbourData`) into a setpoint for its vehicle and the data its dependants
need. No I/O and no clock here: the caller passes the simulated time and a timer function
(``time.perf_counter`` in practice) to measure solve times.

- :class:`LeaderAgent` runs P1 and commands rotor speeds (SET_ACTUATOR_CONTROL_TARGET).
- :class:`FollowerAgent` runs P2 or P3 and commands attitude + thrust by eq. (21)
  (SET_ATTITUDE_TARGET); the vehicle's onboard P4 tracks it. It keeps d_safe from its
  neighbours and from every other vehicle whose latest data the caller passes as ``others``
  (``docs/follower-control.md``, "Collision avoidance").

Both publish in the followers' currency (x_tr = [p, v], plan of u_tr), the leader through
eq. (5) on its predicted plan (:func:`leader_translational_plan`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass

import numpy as np

from gcs.control.follower_model import FollowerFormulation, lag_state, propagate_lag
from gcs.control.follower_mpc import (
    FollowerMpc,
    FollowerMpcConfig,
    FollowerMpcResult,
    InfoPattern,
    NeighbourData,
    OtherPaths,
    attitude_setpoint_from_u_tr,
    leader_translational_plan,
)
from gcs.control.leader_nmpc import LeaderMpc, LeaderMpcConfig, LeaderMpcResult
from gcs.control.references import Reference
from vehicles import frames
from vehicles.dynamics import KinematicView
from vehicles.params import QuadParams

__all__ = ["leader_state", "translational_state", "LeaderStep", "FollowerStep", "LeaderAgent",
           "FollowerAgent", "initial_neighbour_data"]

Timer = Callable[[], float]


def leader_state(v: KinematicView) -> np.ndarray:
    """P1's 12-state [p, euler, v, euler rates] from any model's view (body rates converted)."""
    rates = frames.body_rates_to_euler_rates(v.euler_rad[0], v.euler_rad[1], v.w_flu_rad_s) \
        if v.rotor_rad_s is not None else v.w_flu_rad_s
    return np.concatenate([v.p_enu_m, v.euler_rad, v.v_enu_m_s, rates])


def translational_state(v: KinematicView) -> np.ndarray:
    """x_tr = [p_enu_m, v_enu_m_s]."""
    return np.concatenate([v.p_enu_m, v.v_enu_m_s])


def initial_neighbour_data(sysid: int, v: KinematicView, t_s: float, sample_s: float,
                           horizon: int, info: InfoPattern) -> NeighbourData:
    """What a neighbour is assumed to have sent before the first step: its state, at rest."""
    return NeighbourData.publish(sysid, translational_state(v), np.zeros((horizon, 3)), t_s - sample_s, info)


@dataclass(frozen=True)
class LeaderStep:
    omega_rad_s: np.ndarray  # rotor speeds to apply
    result: LeaderMpcResult
    published: NeighbourData
    solve_s: float  # wall time of the solve, measured by the caller's timer
    p_ref_enu_m: np.ndarray
    euler_ref_rad: np.ndarray


@dataclass(frozen=True)
class FollowerStep:
    thrust_n: float
    q_wxyz_enu_flu: np.ndarray
    euler_ref_rad: np.ndarray
    result: FollowerMpcResult
    published: NeighbourData
    solve_s: float


class LeaderAgent:
    """Agent 1: P1 on the reference; publishes its plan for the followers."""

    def __init__(self, sysid: int, params: QuadParams, reference: Reference, info: InfoPattern,
                 config: LeaderMpcConfig = LeaderMpcConfig()) -> None:
        self.sysid, self.params, self.reference, self.info = sysid, params, reference, info
        self.mpc = LeaderMpc(params, config)
        self.config = config

    def prepare(self, t_s: float, state: KinematicView, t_ref_s: float | None = None) -> None:
        """Warm up P1 before the run (see :meth:`LeaderMpc.prepare`): the first ``step`` at
        ``t_s`` is then warm. Optional: without it the first step starts cold."""
        tr = t_s if t_ref_s is None else t_ref_s
        self.mpc.prepare(leader_state(state), self.reference.stacked(tr, self.config.sample_s, self.config.horizon))

    def step(self, t_s: float, state: KinematicView, timer: Timer, t_ref_s: float | None = None) -> LeaderStep:
        """``t_ref_s``: where on the reference this step is (default ``t_s``; a paused
        scenario resumes where it stopped)."""
        cfg = self.config
        tr = t_s if t_ref_s is None else t_ref_s
        y_ref = self.reference.stacked(tr, cfg.sample_s, cfg.horizon)
        x0 = leader_state(state)
        t0 = timer()
        res = self.mpc.solve(x0, y_ref)
        solve_s = timer() - t0
        x_tr, plan = leader_translational_plan(res.plan_x, res.plan_u, self.params)
        x_tr = translational_state(state)  # publish the measured state, the plan as predicted
        pub = NeighbourData.publish(self.sysid, x_tr, plan, t_s, self.info)
        return LeaderStep(np.array(res.u_rad_s), res, pub, solve_s, y_ref[0, 0:3].copy(), y_ref[0, 3:6].copy())


class FollowerAgent:
    """Follower i: P2/P3 on its neighbours' data; commands attitude and thrust (eq. (21))."""

    def __init__(self, sysid: int, params: QuadParams, offsets: Mapping[int, np.ndarray],
                 config: FollowerMpcConfig, cooperative: Collection[int] = ()) -> None:
        """``cooperative``: the vehicles that avoid this one too (the other followers): each
        takes half of a separation; any other vehicle (the leader) is avoided in full."""
        self.sysid, self.params = sysid, params
        self.cooperative = frozenset(int(j) for j in cooperative) - {sysid}
        self.mpc = FollowerMpc(params, offsets, config, sysid=sysid, lagged=self.cooperative | {sysid})
        self.config = config
        self._thrust_n = params.mass_kg * params.g_m_s2  # the last commanded thrust and u_tr (the lag state's)
        self._u_tr = np.zeros(3)

    @property
    def neighbours(self) -> tuple[int, ...]:
        return tuple(self.mpc.offsets)

    def predict_others(self, heard: Mapping[int, NeighbourData], now_s: float | None = None,
                       reuse: OtherPaths | None = None) -> OtherPaths | None:
        """Every vehicle of ``heard`` predicted for ``step(others=...)``: ``reuse`` (another
        follower's prediction of the same ``heard`` and ``now_s``) if it was made as this
        follower predicts, else a new one (None: this follower keeps no separation)."""
        if not self.mpc.config.separation.enabled:
            return None
        if reuse is not None and reuse.spec == self.mpc.paths_spec:
            return reuse
        return self.mpc.predict_others(heard, now_s)

    def step(self, t_s: float, state: KinematicView, neighbours: Mapping[int, NeighbourData],
             yaw_ref_rad: float, timer: Timer, now_s: float | None = None,
             others: Mapping[int, NeighbourData] | OtherPaths | None = None,
             attitude_age_s: float = 0.0) -> FollowerStep:
        """One P2/P3 step. ``others``: the latest data of vehicles outside the neighbour set
        (any sysid; this follower's own entry is ignored), to keep d_safe from, or their
        paths predicted once for the step (:meth:`FollowerMpc.predict_others`).
        ``attitude_age_s``: how old the attitude and rates of ``state`` are at ``t_s`` (a live
        sample predicted forward only in position and velocity): the lag state is carried
        over that time by the lag model under the input in force."""
        x_tr = translational_state(state)
        lag = None
        if self.mpc.formulation is FollowerFormulation.LAG_AWARE:
            lag = propagate_lag(lag_state(state, self._thrust_n, self.params), self._u_tr, attitude_age_s,
                                self.mpc.config.lag)
        t0 = timer()
        res = self.mpc.solve(x_tr, neighbours, now_s=now_s, lag_state=lag, others=others,
                             cooperative=self.cooperative)
        solve_s = timer() - t0
        thrust, q, eul = attitude_setpoint_from_u_tr(res.u_tr, yaw_ref_rad, self.params)
        self._thrust_n, self._u_tr = thrust, res.u_tr
        pub = NeighbourData.publish(self.sysid, x_tr, res.plan, t_s, self.config.info)
        return FollowerStep(thrust, q, eul, res, pub, solve_s)


def angle_error_rad(euler_a: np.ndarray, euler_b: np.ndarray) -> float:
    """|euler_a - euler_b| with the yaw difference wrapped."""
    d = np.asarray(euler_a, float) - np.asarray(euler_b, float)
    d[2] = frames.wrap_pi(float(d[2]))
    return float(math.sqrt(float(d @ d)))
