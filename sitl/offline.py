"""The whole scheme in one process, lock-step, no sockets: ``mavswarm simulate``.

Each vehicle is what a ``mavswarm vehicle`` process runs (its plant stepped at 250 Hz by its
onboard :class:`~vehicles.autopilot.Autopilot`, which tracks attitude setpoints with P4),
without the MAVLink endpoint: the vehicles are one :class:`~vehicles.fleet.Fleet`, as in a
vehicle host (batched physics, autopilots updated when due; the same numbers as stepping
each plant and autopilot on its own, bit for bit). The agents are the service's
(:mod:`gcs.agents`). Every control sample T (0.3 s):

1. each agent reads its vehicle's state at t_k;
2. the leader solves P1 on the reference; each follower solves P2/P3 on what its
   neighbours published at t_{k-1} (the paper's synchronous scheme, eq. (16)-(17));
3. neighbour data goes through the real Zenoh payload codec (encode, decode), so the bytes
   counted for ``neighbour_bytes_per_s`` are the bytes the live service sends;
4. setpoints go to the autopilots (rotor speeds for the leader, attitude + thrust for the
   followers) and physics advances T in 250 Hz steps.

Deterministic: the same inputs give the same log, bit for bit (no threads, no wall clock in
the loop; solve times are measured but never fed back).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gcs.agents import FollowerAgent, LeaderAgent, angle_error_rad, initial_neighbour_data
from gcs.control.follower_mpc import FollowerMpcConfig, InfoPattern, NeighbourData, OtherPaths
from gcs.control.leader_nmpc import LeaderMpcConfig
from gcs.control.steps import run_steps
from gcs.links import wire
from gcs.links.impair import FaultSchedule
from gcs.metrics import compute_metrics, write_metrics
from gcs.runlog import RunLogWriter, make_row, read_run_log
from sitl.offline_links import OfflineLinks
from sitl.scenarios import Scenario, VehicleStart
from sitl.vehicle_models import FollowerModel, IdealFollower
from vehicles.autopilot import Arm, AttitudeSetpoint, AutopilotConfig, CommandResult, FlightMode, RotorSetpoint, SetMode
from vehicles.dynamics import DynamicsModel, KinematicView
from vehicles.fleet import Fleet, FleetVehicle
from vehicles.params import PAPER_QUAD, QuadParams
from vehicles.timebase import DT_S, PHYSICS_HZ, steps_in

__all__ = ["OfflineConfig", "SimVehicles", "OfflineRun", "run_offline", "simulate_to_dir"]

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class OfflineConfig:
    scenario: Scenario
    info: InfoPattern = InfoPattern.FULL
    duration_s: float | None = None  # default: the scenario's
    model: DynamicsModel = DynamicsModel.PAPER
    params: QuadParams = PAPER_QUAD
    leader: LeaderMpcConfig = field(default_factory=LeaderMpcConfig)
    follower: FollowerMpcConfig = field(default_factory=FollowerMpcConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    follower_model: FollowerModel = FollowerModel.FULL  # IDEAL: the paper's double integrator (sitl.vehicle_models)
    links: FaultSchedule = field(default_factory=FaultSchedule)  # simulated link faults (sitl.offline_links)

    def __post_init__(self) -> None:
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration must be > 0 s, got {self.duration_s}")
        if not math.isclose(self.leader.sample_s, self.follower.sample_s):
            raise ValueError("leader and followers must share one control sample T")
        steps = self.leader.sample_s * PHYSICS_HZ
        if abs(steps - round(steps)) > 1e-9:
            raise ValueError(f"T = {self.leader.sample_s} s is not a whole number of 4 ms physics steps")
        object.__setattr__(self, "follower", replace(self.follower, info=self.info))

    @property
    def run_duration_s(self) -> float:
        return self.scenario.duration_s if self.duration_s is None else self.duration_s


class SimVehicles:
    """The run's vehicles without their radios: a :class:`~vehicles.fleet.Fleet` (batched
    plants, autopilots with P4 woken when due, 250 Hz) and what the run log records of them
    per control interval (rotor-speed extremes, P4 solve times)."""

    def __init__(self, starts: Sequence[VehicleStart], params: QuadParams, model: DynamicsModel,
                 config: AutopilotConfig, *, ideal: frozenset[int] = frozenset()) -> None:
        self.sysids = [s.sysid for s in starts]
        full = [s for s in starts if s.sysid not in ideal]
        self._index = {s.sysid: i for i, s in enumerate(full)}
        # P4's solve calls are timed (the run log's lower_solve_ms); the times are never fed back.
        self.fleet = Fleet([FleetVehicle(s.p_enu_m, s.yaw_rad, model, params, config) for s in full],
                           timer=time.perf_counter)
        # The paper's idealised followers (``--follower-model ideal``), stepped beside the fleet.
        self.ideal = {s.sysid: IdealFollower(s.sysid, params, s.p_enu_m, s.yaw_rad) for s in starts
                      if s.sysid in ideal}
        self._last_p4: list[object] = [None] * len(full)
        self.reset_interval()

    def view(self, sysid: int) -> KinematicView:
        if sysid in self.ideal:
            return self.ideal[sysid].view
        return self.fleet.view(self._index[sysid])

    def rotor_rad_s(self, sysid: int) -> np.ndarray:
        if sysid in self.ideal:
            return self.ideal[sysid].plant.rotor_rad_s
        return self.fleet.rotor_rad_s(self._index[sysid])

    def command(self, sysid: int, cmd: object) -> None:
        """A command that must be accepted (setpoints may be refused: they are only counted live)."""
        if sysid in self.ideal:
            self.ideal[sysid].command(self.fleet.t_s, cmd)
            return
        reply = self.fleet.handle(self._index[sysid], cmd)
        if reply.result is not CommandResult.ACCEPTED and not isinstance(cmd, (RotorSetpoint, AttitudeSetpoint)):
            raise RuntimeError(f"vehicle {sysid} refused {cmd}: {reply.reason}")

    def reset_interval(self) -> None:
        r = self.fleet.rotors()
        self._omega_lo, self._omega_hi = r.copy(), r.copy()  # per rotor; reduced per vehicle in row()
        self.p4_solve_s: list[list[float]] = [[] for _ in self._index]
        for v in self.ideal.values():
            v.reset_interval()

    def advance(self, n_steps: int) -> None:
        """``n_steps`` physics steps of every vehicle."""
        fleet, aps = self.fleet, self.fleet.autopilots
        for _ in range(n_steps):
            t_s = fleet.t_s
            for i in fleet.step().tolist():
                res = aps[i].last_attitude_result
                if res is not None and res is not self._last_p4[i]:
                    self._last_p4[i] = res
                    self.p4_solve_s[i].append(res.solve_time_s)
            r = fleet.rotors()
            np.minimum(self._omega_lo, r, out=self._omega_lo)
            np.maximum(self._omega_hi, r, out=self._omega_hi)
            for v in self.ideal.values():
                v.step(t_s, DT_S)

    def row(self, t_s: float, sysid: int, role: str, target_p: np.ndarray, target_eul: np.ndarray, error_m: float,
            att_err: float, solve_s: float, status: str, fallback: object, nbytes: int) -> dict:
        if sysid in self.ideal:
            v = self.ideal[sysid]
            lo, hi, p4 = v.omega_min, v.omega_max, v.p4_solve_s
        else:
            i = self._index[sysid]
            lo, hi, p4 = float(self._omega_lo[i].min()), float(self._omega_hi[i].max()), self.p4_solve_s[i]
        return make_row(t_s, sysid, role, self.view(sysid), self.rotor_rad_s(sysid), lo, hi, target_p, target_eul,
                        error_m, att_err, solve_s, 1e3 * float(np.median(p4)) if p4 else math.nan, status, fallback,
                        nbytes)


@dataclass(frozen=True)
class OfflineRun:
    """What a run left: the log file and the wall time it took."""

    log_path: Path
    wall_s: float
    steps: int
    parts_s: dict[str, float] = field(default_factory=dict)  # wall time by part (``_Parts``)


class _LoopbackBus:
    """Neighbour data through the real payload codec, latest value per sender."""

    def __init__(self, info: InfoPattern) -> None:
        self.info = info
        self._seq: dict[int, int] = {}
        self.latest: dict[int, NeighbourData] = {}

    def publish(self, data: NeighbourData) -> int:
        seq = self._seq.get(data.sysid, 0)
        self._seq[data.sysid] = seq + 1
        if self.info is InfoPattern.FULL:
            buf = wire.encode_state_full(data.sysid, seq, data.t_s, data.x_tr, data.u_plan)
        else:
            buf = wire.encode_state_limited(data.sysid, seq, data.t_s, data.x_tr, data.u_plan[0])
        msg = wire.decode(buf, sysid=data.sysid)
        assert isinstance(msg, wire.StateFull | wire.StateLimited)
        plan = msg.plan_tr_m_s2 if isinstance(msg, wire.StateFull) else msg.u_tr_first_m_s2
        self.latest[data.sysid] = NeighbourData(data.sysid, np.array(msg.x_tr), np.array(plan), msg.t_sim_s)
        return len(buf)


def run_offline(config: OfflineConfig, log_path: Path, *, progress: bool = False,
                timer: Callable[[], float] = time.perf_counter) -> OfflineRun:
    """Fly ``config`` and write its run log to ``log_path`` (flushed every step)."""
    sc, p = config.scenario, config.params
    t_sample = config.leader.sample_s
    n_sub = steps_in(t_sample)
    n_steps = run_steps(config.run_duration_s, t_sample)
    leader_id = sc.leader
    ideal = frozenset(s.sysid for s in sc.starts if s.sysid != leader_id) \
        if config.follower_model is FollowerModel.IDEAL else frozenset()
    vehicles = SimVehicles(sc.starts, p, config.model, config.autopilot, ideal=ideal)
    leader = LeaderAgent(leader_id, p, sc.reference, config.info, config.leader)
    followers = {i: FollowerAgent(i, p, sc.formation.offsets(i), config.follower, cooperative=sc.formation.followers)
                 for i in sc.formation.followers}
    slots = sc.formation.slots()
    bus = _LoopbackBus(config.info)
    for sysid in vehicles.sysids:
        bus.latest[sysid] = initial_neighbour_data(sysid, vehicles.view(sysid), 0.0, t_sample,
                                                   config.follower.horizon, config.info)
    # Arm and enter offboard: stream a first setpoint, then switch (as PX4 requires).
    for sysid in vehicles.sysids:
        vehicles.command(sysid, Arm(True, force=sc.start_of(sysid).p_enu_m[2] > 0.0))  # a start in the air
        first = RotorSetpoint(np.full(4, p.hover_omega_rad_s * 0.0)) if sysid == leader_id else \
            AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.0)
        vehicles.command(sysid, first)
        vehicles.command(sysid, SetMode(FlightMode.OFFBOARD))

    links = OfflineLinks(config.links, vehicles.sysids) if config.links.active else None
    at_rest = dict(bus.latest)
    pending: list[tuple[int, int, object]] = []  # (physics step in this interval, vehicle, setpoint)

    def send(sysid: int, sp: object, t_s: float) -> None:
        if links is None or not config.links.mavlink_active:
            vehicles.command(sysid, sp)
            return
        late = links.setpoint_delay_s(sysid, t_s, t_sample)
        if late == 0.0:
            vehicles.command(sysid, sp)
        elif late is not None:
            pending.append((min(n_sub - 1, round(late * PHYSICS_HZ)), sysid, sp))

    bar = _progress(n_steps, progress)
    wall0 = timer()
    parts = _Parts(timer)
    leader.prepare(0.0, vehicles.view(leader_id))  # P1's cold solve, before step 0
    parts.lap("leader_warm_up")
    with RunLogWriter(log_path) as out:
        for k in range(n_steps):
            t = k * t_sample
            assert abs(vehicles.fleet.t_s - t) < 1e-9, "physics and control steps out of step"
            lead_view = vehicles.view(leader_id)
            ls = leader.step(t, lead_view, timer)
            send(leader_id, RotorSetpoint(ls.omega_rad_s), t)
            yaw_ref = float(ls.euler_ref_rad[2])
            parts.lap("leader")
            heard = dict(bus.latest)  # what everyone published at t_{k-1}
            fsteps = {}
            shared: OtherPaths | None = None  # everyone heard alike: the others' paths predicted once
            for i, agent in followers.items():
                others: Mapping[int, NeighbourData] | OtherPaths | None
                if links is None or not links.neighbour_active:
                    h, others = heard, (shared := agent.predict_others(heard, reuse=shared))
                else:
                    h = others = links.heard_by(i, t, at_rest)
                fs = agent.step(t, vehicles.view(i), h, yaw_ref, timer, others=others)
                send(i, AttitudeSetpoint(fs.q_wxyz_enu_flu, fs.thrust_n), t)
                fsteps[i] = fs
            parts.lap("followers")
            sent = {leader_id: bus.publish(ls.published)}
            for i, fs in fsteps.items():
                sent[i] = bus.publish(fs.published)
            if links is not None:
                for sysid in sent:
                    links.publish(bus.latest[sysid], t)
            parts.lap("bus")
            # Log the state at t_k with what each agent decided there.
            lv = lead_view
            out.write(vehicles.row(t, leader_id, "leader", ls.p_ref_enu_m, ls.euler_ref_rad,
                                   float(np.linalg.norm(lv.p_enu_m - ls.p_ref_enu_m)),
                                   angle_error_rad(lv.euler_rad, ls.euler_ref_rad),
                                   ls.solve_s, ls.result.status.name, ls.result.fallback, sent[leader_id]))
            for i, fs in fsteps.items():
                vi = vehicles.view(i)
                target = lv.p_enu_m + slots[i]
                out.write(vehicles.row(t, i, "follower", target, fs.euler_ref_rad,
                                       float(np.linalg.norm(vi.p_enu_m - target)),
                                       angle_error_rad(vi.euler_rad, lv.euler_rad),
                                       fs.solve_s, fs.result.status.name, fs.result.fallback, sent[i]))
            out.flush_step()
            parts.lap("run_log")
            vehicles.reset_interval()
            done = 0
            for at, sysid, sp in sorted(pending, key=lambda e: e[0]):  # late setpoints (simulated loss)
                vehicles.advance(at - done)
                done = at
                vehicles.command(sysid, sp)
            pending.clear()
            vehicles.advance(n_sub - done)
            parts.lap("vehicles")
            bar.update(1)
    bar.close()
    parts.lap("run_log")
    return OfflineRun(Path(log_path), timer() - wall0, n_steps, parts.seconds)


class _Parts:
    """Wall time by part of the loop: each ``lap`` charges the time since the last one."""

    def __init__(self, timer: Callable[[], float]) -> None:
        self._timer, self._last = timer, timer()
        self.seconds: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = self._timer()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self._last
        self._last = now


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="step", desc="simulate", leave=False)


def simulate_to_dir(config: OfflineConfig, out_dir: Path, *, figures: bool = True,
                    progress: bool = False, figure_format: str = "png") -> dict:
    """Run, then write ``run.csv``, ``metrics.json`` and (optionally) ``figures/*.<figure_format>``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = run_offline(config, out_dir / "run.csv", progress=progress)
    rlog = read_run_log(run.log_path)
    metrics = compute_metrics(
        rlog, scenario=config.scenario.name, info=config.info.value, duration_s=config.run_duration_s,
        omega_limits_rad_s=(config.params.omega_min_rad_s, config.params.omega_max_rad_s),
        extra={"model": config.model.value, "wall_s": run.wall_s, "wall_parts_s": run.parts_s,
               "control_steps": run.steps,
               "leader_scheme": config.leader.scheme.value,
               "follower_formulation": config.follower.formulation.value,
               "follower_model": config.follower_model.value,
               "follower_qp": config.follower.backend.value,
               "avoidance": config.follower.separation.enabled,
               "d_safe_m": config.scenario.d_safe_m if config.follower.separation.d_safe_m is None
               else config.follower.separation.d_safe_m,
               "fallbacks": int(sum(np.count_nonzero(c["fallback"] != "") for c in rlog.vehicles.values()))})
    write_metrics(out_dir / "metrics.json", metrics)
    if figures:
        from sitl.figures import draw_all

        t0 = time.perf_counter()
        draw_all(rlog, out_dir / "figures", config.params.omega_max_rad_s,
                 title=f"({config.scenario.name}, {config.info.value})", fmt=figure_format)
        metrics = {**metrics, "figures_wall_s": time.perf_counter() - t0}  # (not in metrics.json)
    return metrics
