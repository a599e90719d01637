"""``mavswarm bench``: solver and simulation speed figures (a benchmark, never a test).

Prints one table and optionally writes it as JSON. Figures (the machine is shared: compare
ratios rather than absolute numbers):

- P1 per selectable scheme (each QP back-end: daqp, osqp; and the NLP references): per-solve
  wall time (median, p95, max) over a 30 s closed loop on Example One's line after the
  warm-up (``LeaderMpc.prepare``, timed apart), also as thread CPU time (median/p95/max:
  what a solve costs whatever else the shared machine runs), iterations, fallbacks, cold
  and reseeded solves inside the run;
- P2 and P3, per QP back-end (daqp, osqp): per-solve wall time of the whole step (building
  the QP, solving, the result) over Example One flown by the offline runner with the default
  follower settings (lag-aware, separation on), and the back-end's own solve time alone
  (``qp_only_ms``), and the call's thread CPU time (``cpu_ms``), those two recorded in a
  second run (their recording would add ~10 us to every wall time); the rows ``P2`` /
  ``P3`` are the default back-end's;
- P4, per preset (default, paper) and back-end: per-solve wall time of the onboard attitude
  MPC over a closed loop of steps, and its thread CPU time;
- followers per core: 1 / (rate x median upper-layer solve) at the paper's rate (1/T) and at
  50 Hz (the follower's onboard P4 runs on its own vehicle, not in the service);
- ``mavswarm simulate`` of Example One, 30 s simulated: wall time, by part (vehicles, i.e.
  physics + autopilot + P4; leader; followers; bus; run log); and the whole command run as
  a user runs it, in its own process (imports, builds, run, metrics, no figures): wall and
  CPU time (``simulate_command``).

On a loaded machine the wall-time p95 and max are mostly the scheduler's (the CPU times
show what the code costs).

The SITL capacity (vehicles in real time) and the viewer load have their own scripts,
``bench/sitl_capacity.py`` and ``bench/viewer_load.py``: they run for minutes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
import time
from pathlib import Path
from typing import Any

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
                             duration_s=9.0 if quick else 30.0, schemes=available_schemes(),
                             cpu_timer=time.thread_time)
    return {s.value: {**_stats_ms(r.solve_s), "cpu_ms": _stats_ms(r.solve_cpu_s),
                      "iterations_median": float(np.median(r.iterations)),
                      "fallbacks": int(r.fallbacks), "cold_in_run": int(r.cold), "reseeded": int(r.reseeded),
                      "warm_up_ms": 1e3 * r.prepare_s, "final_error_m": float(r.error_m[-1])}
            for s, r in runs.items()}


@contextlib.contextmanager
def _qp_times(into: list[float], cpu: list[float]):
    """Record each P2/P3 solve's own back-end time (``FollowerMpcResult.solver_time_s``) and
    the call's thread CPU time (in a run of its own: the wrapper would add to the whole
    step's wall time, the ``solve_ms`` of the offline runner's log)."""
    from gcs.control.follower_mpc import FollowerMpc

    solve = FollowerMpc.solve

    def recording(self, *args, **kwargs):
        c0 = time.thread_time()
        res = solve(self, *args, **kwargs)
        cpu.append(time.thread_time() - c0)
        into.append(res.solver_time_s)
        return res

    FollowerMpc.solve = recording  # type: ignore[method-assign]
    try:
        yield
    finally:
        FollowerMpc.solve = solve  # type: ignore[method-assign]


def _bench_offline(quick: bool) -> dict:
    from gcs.control.follower_mpc import FollowerMpcConfig, QpBackend
    from gcs.control.info import InfoPattern
    from gcs.runlog import read_run_log
    from sitl.offline import OfflineConfig, run_offline
    from sitl.scenarios import builtin_scenario

    out: dict[str, Any] = {"P2_by_backend": {}, "P3_by_backend": {}}
    duration = 9.0 if quick else 30.0
    default = FollowerMpcConfig().backend
    with tempfile.TemporaryDirectory() as tmp:
        for info, name in ((InfoPattern.FULL, "P2"), (InfoPattern.LIMITED, "P3")):
            for backend in QpBackend:  # side by side, in one run
                cfg = OfflineConfig(builtin_scenario("line"), info, duration_s=duration,
                                    follower=FollowerMpcConfig(backend=backend))
                # The wall times from a run as flown; the back-end's and the CPU times from a
                # second, recorded one (the recording wrapper itself costs ~10 us a call).
                run = run_offline(cfg, Path(tmp) / f"{name}-{backend.value}.csv")
                qp: list[float] = []
                cpu: list[float] = []
                with _qp_times(qp, cpu):
                    run_offline(cfg, Path(tmp) / f"{name}-{backend.value}-recorded.csv")
                log = read_run_log(run.log_path)
                solves = np.concatenate([log.vehicles[i]["solve_ms"] for i in log.follower_sysids]) / 1e3
                fallbacks = int(sum(np.count_nonzero(log.vehicles[i]["fallback"] != "") for i in log.follower_sysids))
                out[f"{name}_by_backend"][backend.value] = {**_stats_ms(solves), "fallbacks": fallbacks,
                                                            "qp_only_ms": _stats_ms(qp), "cpu_ms": _stats_ms(cpu)}
                if backend is default:
                    out[name] = {**out[f"{name}_by_backend"][backend.value], "backend": backend.value}
                    if info is InfoPattern.FULL:
                        out["simulate_example_one"] = {"simulated_s": duration, "wall_s": run.wall_s,
                                                       "parts_s": run.parts_s}
    return out


def _bench_p4(n: int) -> dict:
    from dataclasses import replace

    from vehicles import frames
    from vehicles.attitude_mpc import AttitudeMpc, AttitudeMpcConfig
    from vehicles.dynamics import DynamicsModel, gyro_omega
    from vehicles.params import PAPER_QUAD as P
    from vehicles.plant import Plant
    from vehicles.qp_backends import QpBackend

    out = {}
    default = AttitudeMpcConfig().backend
    runs = [(f"{preset} {backend.value}", replace(cfg, backend=backend))
            for preset, cfg in (("default", AttitudeMpcConfig()), ("paper", AttitudeMpcConfig.paper()))
            for backend in [default] + [b for b in QpBackend if b is not default]]
    for name, cfg in runs:
        plant = Plant.at_rest(P, DynamicsModel.RIGID_BODY, (0.0, 0.0, 50.0))
        plant.x[13:17] = P.hover_omega_rad_s
        mpc = AttitudeMpc(P, cfg)
        failed = 0
        qp: list[float] = []
        refs = np.radians([(10, 0, 0), (0, 10, 0), (-10, 5, 0), (0, 0, 0), (5, -10, 20)])
        walls, cpus = [], []
        for k in range(n):
            v = plant.view()
            e = v.euler_rad
            rates = frames.body_rates_to_euler_rates(e[0], e[1], v.w_flu_rad_s)
            c0, t0 = time.thread_time(), time.perf_counter()
            r = mpc.solve(e, rates, refs[(k // 50) % 5], P.mass_kg * P.g_m_s2, gyro_omega(plant.rotor_rad_s))
            walls.append(time.perf_counter() - t0)
            cpus.append(time.thread_time() - c0)
            qp.append(r.solve_time_s)
            failed += r.fallback is not None
            for _ in range(cfg.hold_steps()):
                plant.step(r.omega_cmd_rad_s, 0.004)
        out[name] = {**_stats_ms(walls), "sample_s": cfg.sample_s, "horizon": cfg.horizon,
                     "backend": cfg.backend.value, "failed": failed, "qp_only_ms": _stats_ms(qp),
                     "cpu_ms": _stats_ms(cpus)}
    return out


def _bench_simulate_command(quick: bool) -> dict:
    """``mavswarm simulate`` of Example One as a user runs it (its own process: imports, builds,
    the run, metrics; no figures): wall time and the process's CPU time."""
    import resource
    import subprocess
    import sys

    duration = 9.0 if quick else 30.0
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "mavswarm", "simulate", "--scenario", "line", "--duration", f"{duration:g}",
               "--no-figures", "--no-progress", "--log-level", "WARNING", "--out", tmp]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"simulated_s": duration, "wall_s": wall, "cpu_s": cpu, "command": " ".join(cmd[1:-1] + ["DIR"])}


def run(args: argparse.Namespace) -> int:
    quick = bool(args.quick)
    report: dict = {"machine_load_avg": list(__import__("os").getloadavg())}
    print("P1 (leader NMPC) per scheme ...", flush=True)
    report["P1"] = _bench_p1(quick)
    print("P2/P3 (followers) and the offline runner ...", flush=True)
    off = _bench_offline(quick)
    report["P2"], report["P3"] = off["P2"], off["P3"]
    report["P2_by_backend"], report["P3_by_backend"] = off["P2_by_backend"], off["P3_by_backend"]
    report["simulate_example_one"] = off["simulate_example_one"]
    print("P4 (onboard attitude MPC) ...", flush=True)
    report["P4"] = _bench_p4(500 if quick else 2000)
    print("mavswarm simulate (its own process) ...", flush=True)
    report["simulate_command"] = _bench_simulate_command(quick)
    t_paper = 0.3
    report["followers_per_core"] = {
        name: {"paper_rate": 1.0 / ((1.0 / t_paper) * report[name]["median"] / 1e3),
               "at_50_hz": 1.0 / (50.0 * report[name]["median"] / 1e3)}
        for name in ("P2", "P3")}

    print()
    print(f"{'controller':<22}{'median ms':>11}{'p95 ms':>10}{'max ms':>10}{'solves':>8}")
    for scheme, r in report["P1"].items():
        c = r["cpu_ms"]
        print(f"{'P1 ' + scheme:<22}{r['median']:>11.3f}{r['p95']:>10.3f}{r['max']:>10.3f}{r['n']:>8d}"
              f"   cpu {c['median']:.3f}/{c['p95']:.3f}/{c['max']:.3f}; fallbacks {r['fallbacks']}, "
              f"cold {r['cold_in_run']}, reseeded {r['reseeded']}, warm-up {r['warm_up_ms']:.1f} ms, "
              f"final error {r['final_error_m']:.1e} m")
    for name in ("P2", "P3"):
        for backend, r in report[f"{name}_by_backend"].items():
            mark = "  (default)" if backend == report[name]["backend"] else ""
            c = r["cpu_ms"]
            print(f"{name + ' ' + backend:<22}{r['median']:>11.3f}{r['p95']:>10.3f}{r['max']:>10.3f}{r['n']:>8d}"
                  f"   cpu {c['median']:.3f}/{c['p95']:.3f}/{c['max']:.3f}; "
                  f"QP alone {r['qp_only_ms']['median']:.3f} ms, fallbacks {r['fallbacks']}{mark}")
    for name, r in report["P4"].items():
        c = r["cpu_ms"]
        print(f"{'P4 ' + name:<22}{r['median']:>11.3f}{r['p95']:>10.3f}{r['max']:>10.3f}{r['n']:>8d}"
              f"   cpu {c['median']:.3f}/{c['p95']:.3f}/{c['max']:.3f}; "
              f"({r['sample_s'] * 1e3:.0f} ms x {r['horizon']}), QP alone {r['qp_only_ms']['median']:.3f} ms, "
              f"fallbacks {r['failed']}")
    print()
    for name, r in report["followers_per_core"].items():
        print(f"followers per core, {name}: {r['paper_rate']:.0f} at 1/T = 3.3 Hz, {r['at_50_hz']:.0f} at 50 Hz")
    s = report["simulate_example_one"]
    parts = ", ".join(f"{k} {v:.2f}" for k, v in sorted(s["parts_s"].items(), key=lambda kv: -kv[1]))
    print(f"mavswarm simulate, Example One, {s['simulated_s']:.0f} s simulated: {s['wall_s']:.2f} s wall ({parts})")
    c = report["simulate_command"]
    print(f"the whole command in its own process (imports, builds, run, metrics): {c['wall_s']:.2f} s wall, "
          f"{c['cpu_s']:.2f} s CPU")
    print(f"load average during the run: {report['machine_load_avg']}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
