"""How sensitive Example One's convergence times are to ms-level timing (offline, no service).

Why the live service has its setpoints act at exactly t_k (timed setpoints, lockstep:
gcs/service_timing.py) instead of whenever solve and link let them arrive: applied on
arrival, a step acts ms late with ms of jitter. This re-runs the offline
loop of :mod:`sitl.offline` (same vehicles, agents and neighbour codec) with each step's
sample-and-apply instant moved by a few ms and prints the leader's time_to_track and the
followers' time_to_formation (docs/metrics.md, 0.1 m threshold):

- ``shift``: the whole grid after step 0 moved by -12 ... +20 ms (a misestimated t_0);
- ``jitter N``: each step moved by a random multiple of 4 ms in [-8, 8] ms, N seeds.

Offsets are multiples of the 4 ms physics step.

    .venv/bin/python bench/timing_sensitivity.py shift
    .venv/bin/python bench/timing_sensitivity.py jitter 6
"""
import sys
import time

import numpy as np

from gcs.agents import FollowerAgent, LeaderAgent, initial_neighbour_data
from gcs.control.follower_mpc import FollowerMpcConfig, InfoPattern
from gcs.control.leader_nmpc import LeaderMpcConfig
from gcs.metrics import time_to_converge
from sitl.offline import SimVehicles, _LoopbackBus
from sitl.scenarios import builtin_scenario
from vehicles.autopilot import Arm, AttitudeSetpoint, AutopilotConfig, FlightMode, RotorSetpoint, SetMode
from vehicles.dynamics import DynamicsModel
from vehicles.params import PAPER_QUAD as p


def run(offsets_s, info=InfoPattern.FULL, duration=20.0) -> list[float | None]:
    """sitl.offline.run_offline's loop, step k sampled and applied at k T + offsets_s[k]
    (k >= 1); [time_to_track, time_to_formation of 2, of 3] over ``duration`` s."""
    sc = builtin_scenario("line"); T = 0.3; dt = 0.004
    fcfg = FollowerMpcConfig(info=info)
    veh = SimVehicles(sc.starts, p, DynamicsModel.PAPER, AutopilotConfig())
    leader = LeaderAgent(1, p, sc.reference, info, LeaderMpcConfig())
    fol = {i: FollowerAgent(i, p, sc.formation.offsets(i), fcfg) for i in sc.formation.followers}
    slots = sc.formation.slots(); bus = _LoopbackBus(info)
    for s in veh.sysids:
        bus.latest[s] = initial_neighbour_data(s, veh.view(s), 0.0, T, fcfg.horizon, info)
        veh.command(s, Arm(True))
        veh.command(s, RotorSetpoint(np.zeros(4)) if s == 1 else AttitudeSetpoint(np.array([1.0,0,0,0]), 0.0))
        veh.command(s, SetMode(FlightMode.OFFBOARD))
    n = int(duration / T) + 1
    tick = 0; err = {s: [] for s in veh.sysids}; ts = []
    for k in range(n):
        s_k = k * T + (offsets_s[k] if k > 0 else 0.0)
        target_tick = int(round(s_k / dt))
        while tick < target_tick:
            veh.advance(1)
            tick += 1
        t = tick * dt
        ls = leader.step(t, veh.view(1), time.perf_counter)
        veh.command(1, RotorSetpoint(ls.omega_rad_s))
        heard = dict(bus.latest); fs = {}
        for i, a in fol.items():
            fs[i] = a.step(t, veh.view(i), heard, float(ls.euler_ref_rad[2]), time.perf_counter)
            veh.command(i, AttitudeSetpoint(fs[i].q_wxyz_enu_flu, fs[i].thrust_n))
        bus.publish(ls.published)
        for f in fs.values(): bus.publish(f.published)
        ts.append(k * T)
        err[1].append(float(np.linalg.norm(veh.view(1).p_enu_m - ls.p_ref_enu_m)))
        for i in fol: err[i].append(float(np.linalg.norm(veh.view(i).p_enu_m - veh.view(1).p_enu_m - slots[i])))
    return [time_to_converge(np.array(ts), np.array(err[s])) for s in sorted(veh.sysids)]


def main(argv: list[str]) -> int:
    mode = argv[0] if argv else "shift"
    n = 80
    print("offsets -> time_to_track (leader), time_to_formation (followers 2, 3), s")
    if mode == "shift":
        for ms in (-12, -8, -4, 0, 4, 8, 12, 20):
            print(f"grid shift {ms:+d} ms: {run([ms / 1e3] * n)}", flush=True)
    elif mode == "jitter":
        for seed in range(int(argv[1]) if len(argv) > 1 else 6):
            offs = list(np.random.default_rng(seed).choice([-0.008, -0.004, 0.0, 0.004, 0.008], size=n))
            print(f"jitter +-8 ms, seed {seed}: {run(offs)}", flush=True)
    else:
        raise SystemExit("usage: timing_sensitivity.py shift | jitter [N]")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
