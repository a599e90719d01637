"""``mavswarm bench``: solver and simulation speed figures (a benchmark, never a test).

Prints one table and optionally writes it as JSON. Figures (the machine is shared: compare
ratios rather than absolute numbers):

- P1 per selectable scheme: per-solve wall time (median, p95, max) over a 30 s closed loop
  on Example One's line, iterations and fallbacks;
- P2 and P3: per-solve wall time over Example One flown by the offline runner;
- P4: per-solve wall time of the onboard attitude MPC over a closed loop of steps;
- followers per core: 1 / (rate x median upper-layer solve) at the paper's rate (1/T) and at
  50 Hz (the follower's onboard P4 runs on its own vehicle, not in the service);
- ``mavswarm simulate`` of Example One, 30 s simulated: wall time.

The SITL capacity (vehicles in real time) and the viewer load have their own scripts,
``bench/sitl_capacity.py`` and ``bench/viewer_load.py``: they run for minutes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["run"]


def _stats_ms(seconds) -> dict[str, float]:
    v = 1e3 * np.asarray(seconds, float)
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max()), "n": int(v.size)}


def _bench_p1(quick: bool) -> dict:
    from gcs.control.leader_nmpc import available_schemes, benchmark_schemes
    from gcs.control.references import LineReference
    from vehicles.params import PAPER_QUAD

    x0 = np.zeros(12)
    x0[0] = 2.0
    runs = benchmark_schemes(PAPER_QUAD, time.perf_counter, LineReference(), x0,
                             duration_s=9.0 if quick else 30.0, schemes=available_schemes())
    return {s.value: {**_stats_ms(r.solve_s), "iterations_median": float(np.median(r.iterations)),
                      "fallbacks": int(r.fallbacks), "final_error_m": float(r.error_m[-1])}
            for s, r in runs.items()}


def _bench_offline(quick: bool) -> dict:
    from gcs.control.follower_mpc import InfoPattern
    from gcs.runlog import read_run_log
    from sitl.offline import OfflineConfig, run_offline
    from sitl.scenarios import builtin_scenario

    out = {}
    duration = 9.0 if quick else 30.0
    with tempfile.TemporaryDirectory() as tmp:
        for info, name in ((InfoPattern.FULL, "P2"), (InfoPattern.LIMITED, "P3")):
            run = run_offline(OfflineConfig(builtin_scenario("line"), info, duration_s=duration),
                              Path(tmp) / f"{name}.csv")
            log = read_run_log(run.log_path)
            solves = np.concatenate([log.vehicles[i]["solve_ms"] for i in log.follower_sysids]) / 1e3
            out[name] = _stats_ms(solves)
            if info is InfoPattern.FULL:
                out["simulate_example_one"] = {"simulated_s": duration, "wall_s": run.wall_s}
    return out


def _bench_p4(n: int) -> dict:
    from vehicles import frames
    from vehicles.attitude_mpc import AttitudeMpc, AttitudeMpcConfig
    from vehicles.dynamics import DynamicsModel, gyro_omega
    from vehicles.params import PAPER_QUAD as P
    from vehicles.plant import Plant

    out = {}
    for name, cfg in (("default", AttitudeMpcConfig()), ("paper", AttitudeMpcConfig.paper())):
        plant = Plant.at_rest(P, DynamicsModel.RIGID_BODY, (0.0, 0.0, 50.0))
        plant.x[13:17] = P.hover_omega_rad_s
        mpc = AttitudeMpc(P, cfg)
        refs = np.radians([(10, 0, 0), (0, 10, 0), (-10, 5, 0), (0, 0, 0), (5, -10, 20)])
        walls = []
        for k in range(n):
            v = plant.view()
            e = v.euler_rad
            rates = frames.body_rates_to_euler_rates(e[0], e[1], v.w_flu_rad_s)
            t0 = time.perf_counter()
            r = mpc.solve(e, rates, refs[(k // 50) % 5], P.mass_kg * P.g_m_s2, gyro_omega(plant.rotor_rad_s))
            walls.append(time.perf_counter() - t0)
            for _ in range(cfg.hold_steps()):
                plant.step(r.omega_cmd_rad_s, 0.004)
        out[name] = {**_stats_ms(walls), "sample_s": cfg.sample_s, "horizon": cfg.horizon}
    return out


def run(args: argparse.Namespace) -> int:
    quick = bool(args.quick)
    report: dict = {"machine_load_avg": list(__import__("os").getloadavg())}
    print("P1 (leader NMPC) per scheme ...", flush=True)
    report["P1"] = _bench_p1(quick)
    print("P2/P3 (followers) and the offline runner ...", flush=True)
    off = _bench_offline(quick)
    report["P2"], report["P3"] = off["P2"], off["P3"]
    report["simulate_example_one"] = off["simulate_example_one"]
    print("P4 (onboard attitude MPC) ...", flush=True)
    report["P4"] = _bench_p4(500 if quick else 2000)
    t_paper = 0.3
    report["followers_per_core"] = {
        name: {"paper_rate": 1.0 / ((1.0 / t_paper) * report[name]["median"] / 1e3),
               "at_50_hz": 1.0 / (50.0 * report[name]["median"] / 1e3)}
        for name in ("P2", "P3")}

    print()
    print(f"{'controller':<22}{'median ms':>11}{'p95 ms':>10}{'max ms':>10}{'solves':>8}")
    for scheme, r in report["P1"].items():
        print(f"{'P1 ' + scheme:<22}{r['median']:>11.3f}{r['p95']:>10.3f}{r['max']:>10.3f}{r['n']:>8d}"
              f"   fallbacks {r['fallbacks']}, final error {r['final_error_m']:.1e} m")
    for name in ("P2", "P3"):
        r = report[name]
        print(f"{name:<22}{r['median']:>11.3f}{r['p95']:>10.3f}{r['max']:>10.3f}{r['n']:>8d}")
    for name, r in report["P4"].items():
        print(f"{'P4 ' + name:<22}{r['median']:>11.3f}{r['p95']:>10.3f}{r['max']:>10.3f}{r['n']:>8d}"
              f"   ({r['sample_s'] * 1e3:.0f} ms x {r['horizon']})")
    print()
    for name, r in report["followers_per_core"].items():
        print(f"followers per core, {name}: {r['paper_rate']:.0f} at 1/T = 3.3 Hz, {r['at_50_hz']:.0f} at 50 Hz")
    s = report["simulate_example_one"]
    print(f"mavswarm simulate, Example One, {s['simulated_s']:.0f} s simulated: {s['wall_s']:.2f} s wall")
    print(f"load average during the run: {report['machine_load_avg']}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
