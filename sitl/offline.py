"""The whole scheme in one process, lock-step, no sockets: ``mavswarm simulate``.

Each vehicle is what a ``mavswarm vehicle`` process runs (a :class:`~vehicles.plant.Plant`
stepped at 250 Hz by its onboard :class:`~vehicles.autopilot.Autopilot`, which tracks
attitude setpoints with P4), without the MAVLink endpoint. The agents are the service's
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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from gcs.agents import (FollowerAgent, LeaderAgent, angle_error_rad, initial_neighbour_data,
                        translational_state)
from gcs.control.follower_mpc import FollowerMpcConfig, InfoPattern, NeighbourData
from gcs.control.leader_nmpc import LeaderMpcConfig
from gcs.links import codec
from gcs.metrics import compute_metrics, write_metrics
from gcs.runlog import RunLogWriter, make_row, read_run_log
from sitl.scenarios import Scenario
from vehicles.autopilot import Arm, AttitudeSetpoint, Autopilot, AutopilotConfig, FlightMode, RotorSetpoint, SetMode
from vehicles.dynamics import DynamicsModel
from vehicles.params import PAPER_QUAD, QuadParams
from vehicles.plant import Plant

__all__ = ["OfflineConfig", "SimVehicle", "OfflineRun", "run_offline", "simulate_to_dir"]

log = logging.getLogger(__name__)

PHYSICS_HZ = 250
_WIRE_INFO = {InfoPattern.FULL: codec.InfoPattern.FULL, InfoPattern.LIMITED: codec.InfoPattern.LIMITED}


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


class SimVehicle:
    """One vehicle without its radio: plant + onboard autopilot, stepped at 250 Hz."""

    def __init__(self, sysid: int, params: QuadParams, model: DynamicsModel, p_enu_m, yaw_rad: float,
                 config: AutopilotConfig) -> None:
        self.sysid = sysid
        self.plant = Plant.at_rest(params, model, tuple(p_enu_m), yaw_rad)
        self.autopilot = Autopilot(params, config)
        self.view = self.plant.view()
        self._last_p4 = None
        self.reset_interval()

    def reset_interval(self) -> None:
        r = self.plant.rotor_rad_s
        self.omega_min, self.omega_max = float(r.min()), float(r.max())
        self.p4_solve_s: list[float] = []

    def command(self, t_s: float, cmd) -> None:
        reply = self.autopilot.handle(t_s, cmd)
        if reply.result.name != "ACCEPTED" and not isinstance(cmd, (RotorSetpoint, AttitudeSetpoint)):
            raise RuntimeError(f"vehicle {self.sysid} refused {cmd}: {reply.reason}")

    def step(self, t_s: float, dt_s: float) -> None:
        ap, plant = self.autopilot, self.plant
        omega = ap.update(t_s, self.view, plant.on_ground, plant.rotor_rad_s)
        plant.step(omega, dt_s)
        self.view = plant.view()
        r = plant.rotor_rad_s
        self.omega_min = min(self.omega_min, float(r.min()))
        self.omega_max = max(self.omega_max, float(r.max()))
        res = ap.last_attitude_result
        if res is not None and res is not self._last_p4:
            self._last_p4 = res
            self.p4_solve_s.append(res.solve_time_s)


@dataclass(frozen=True)
class OfflineRun:
    """What a run left: the log file and the wall time it took."""

    log_path: Path
    wall_s: float
    steps: int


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
            buf = codec.encode_state_full(data.sysid, seq, data.t_s, data.x_tr, data.u_plan)
        else:
            buf = codec.encode_state_limited(data.sysid, seq, data.t_s, data.x_tr, data.u_plan[0])
        msg = codec.decode(buf, sysid=data.sysid)
        plan = msg.plan_tr_m_s2 if self.info is InfoPattern.FULL else msg.u_tr_first_m_s2
        self.latest[data.sysid] = NeighbourData(data.sysid, np.array(msg.x_tr), np.array(plan), msg.t_sim_s)
        return len(buf)


def run_offline(config: OfflineConfig, log_path: Path, *, progress: bool = False,
                timer: Callable[[], float] = time.perf_counter) -> OfflineRun:
    """Fly ``config`` and write its run log to ``log_path`` (flushed every step)."""
    sc, p = config.scenario, config.params
    t_sample = config.leader.sample_s
    n_sub = int(round(t_sample * PHYSICS_HZ))
    dt = 1.0 / PHYSICS_HZ
    n_steps = int(math.floor(config.run_duration_s / t_sample + 1e-9)) + 1
    vehicles = {s.sysid: SimVehicle(s.sysid, p, config.model, s.p_enu_m, s.yaw_rad, config.autopilot)
                for s in sc.starts}
    leader_id = sc.leader
    leader = LeaderAgent(leader_id, p, sc.reference, config.info, config.leader)
    followers = {i: FollowerAgent(i, p, sc.formation.offsets(i), config.follower) for i in sc.formation.followers}
    slots = sc.formation.slots()
    bus = _LoopbackBus(config.info)
    for sysid, v in vehicles.items():
        bus.latest[sysid] = initial_neighbour_data(sysid, v.view, 0.0, t_sample, config.follower.horizon, config.info)
    # Arm and enter offboard: stream a first setpoint, then switch (as PX4 requires).
    for sysid, v in vehicles.items():
        v.command(0.0, Arm(True))
        first = RotorSetpoint(np.full(4, p.hover_omega_rad_s * 0.0)) if sysid == leader_id else \
            AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.0)
        v.autopilot.handle(0.0, first)
        v.command(0.0, SetMode(FlightMode.OFFBOARD))

    bar = _progress(n_steps, progress)
    wall0 = timer()
    with RunLogWriter(log_path) as out:
        for k in range(n_steps):
            t = k * t_sample
            lead_v = vehicles[leader_id]
            ls = leader.step(t, lead_v.view, timer)
            lead_v.autopilot.handle(t, RotorSetpoint(ls.omega_rad_s))
            yaw_ref = float(ls.euler_ref_rad[2])
            heard = dict(bus.latest)  # what everyone published at t_{k-1}
            fsteps = {}
            for i, agent in followers.items():
                fs = agent.step(t, vehicles[i].view, heard, yaw_ref, timer)
                vehicles[i].autopilot.handle(t, AttitudeSetpoint(fs.q_wxyz_enu_flu, fs.thrust_n))
                fsteps[i] = fs
            sent = {leader_id: bus.publish(ls.published)}
            for i, fs in fsteps.items():
                sent[i] = bus.publish(fs.published)
            # Log the state at t_k with what each agent decided there.
            lv = lead_v.view
            out.write(_row(t, lead_v, "leader", ls.p_ref_enu_m, ls.euler_ref_rad,
                           float(np.linalg.norm(lv.p_enu_m - ls.p_ref_enu_m)),
                           angle_error_rad(lv.euler_rad, ls.euler_ref_rad),
                           ls.solve_s, ls.result.status.name, ls.result.fallback, sent[leader_id]))
            for i, fs in fsteps.items():
                vi = vehicles[i]
                target = lv.p_enu_m + slots[i]
                out.write(_row(t, vi, "follower", target, fs.euler_ref_rad,
                               float(np.linalg.norm(vi.view.p_enu_m - target)),
                               angle_error_rad(vi.view.euler_rad, lv.euler_rad),
                               fs.solve_s, fs.result.status.name, fs.result.fallback, sent[i]))
            out.flush_step()
            for v in vehicles.values():
                v.reset_interval()
            for s in range(n_sub):
                ts = t + s * dt
                for v in vehicles.values():
                    v.step(ts, dt)
            bar.update(1)
    bar.close()
    return OfflineRun(Path(log_path), timer() - wall0, n_steps)


def _row(t_s, v: SimVehicle, role, target_p, target_eul, error_m, att_err, solve_s, status, fallback, nbytes):
    p4 = v.p4_solve_s
    return make_row(t_s, v.sysid, role, v.view, v.plant.rotor_rad_s, v.omega_min, v.omega_max, target_p,
                    target_eul, error_m, att_err, solve_s, 1e3 * float(np.median(p4)) if p4 else math.nan,
                    status, fallback, nbytes)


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
                    progress: bool = False) -> dict:
    """Run, then write ``run.csv``, ``metrics.json`` and (optionally) ``figures/*.png``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = run_offline(config, out_dir / "run.csv", progress=progress)
    rlog = read_run_log(run.log_path)
    metrics = compute_metrics(
        rlog, scenario=config.scenario.name, info=config.info.value, duration_s=config.run_duration_s,
        omega_limits_rad_s=(config.params.omega_min_rad_s, config.params.omega_max_rad_s),
        extra={"model": config.model.value, "wall_s": run.wall_s, "control_steps": run.steps,
               "leader_scheme": config.leader.scheme.value,
               "fallbacks": int(sum(np.count_nonzero(c["fallback"] != "") for c in rlog.vehicles.values()))})
    write_metrics(out_dir / "metrics.json", metrics)
    if figures:
        from sitl.figures import draw_all

        draw_all(rlog, out_dir / "figures", config.params.omega_max_rad_s,
                 title=f"({config.scenario.name}, {config.info.value})")
    return metrics
