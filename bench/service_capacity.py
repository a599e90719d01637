"""The largest swarm the formation service flies in real time on this machine.

For each N (vehicles, ``--ns``, default 3 6 11 16 21) this runs, as a user would::

    mavswarm demo --headless --scenario spiral --followers N-1 --speedup 1 --duration 20 --log-dir DIR --no-figures

(N vehicle processes + the one service process) and reads ``DIR/metrics.json``:

- ``control_step_late_ms``: per control step, how long after its due time t_k the step's
  last setpoint reached its vehicle (0 when on time; the service samples early by the
  measured latency so that this is ~0); median / p95 / max;
- ``control_steps_late_fraction``: the fraction of steps later than 0.1 T, 0.5 T and T;
- ``transport_ms``: sample -> setpoint at the vehicle (solve + link; median / p95), and
  ``latency_ms``: sample -> setpoint acting (the lead D the service chose to cover it);
- ``dttf``: the largest difference between a vehicle's time to track/formation and what
  ``mavswarm simulate`` gives for the same scenario and duration (run in this process);
- the leader's final tracking error and the worst follower's final formation error and
  time to formation (null = not formed within the run).

"Real time" here: p95 of the step lateness below 0.1 T (30 ms), no step later than T, and
the same vehicles formed as offline (a V of 10 followers needs ~22 s to form, offline too);
``dttf`` says how faithfully. (Late setpoints are waited for by the vehicles, lockstep: they cost
real time, which is what this measures, not fidelity, which ``dttf`` shows.)
Stepping stops after the first N that is not (``--keep-going`` not).
The machine may be shared: the load average is printed with every row.

    .venv/bin/python bench/service_capacity.py [--ns 3 6 11] [--duration 20] [--json FILE]
    .venv/bin/python bench/service_capacity.py --scale [--duration 30] [--no-avoidance] [--json FILE]

``--scale`` prints issue 11's table (N = 10 ... 250 vehicles, a grid on the line): the
real-time factor (min / median over the vehicles), CPU per vehicle (the vehicle hosts' and
the service's CPU over the run / N), the step lateness and transport p95, the followers
formed, and the largest |live - offline| time to formation (metrics.json of each demo).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sitl.launcher import free_base_port

REPO = Path(__file__).resolve().parents[1]
T_S = 0.3


def run_one(n: int, duration_s: float, scenario: str, info: str, out: Path, shape: str = "v",
            avoidance: bool = True) -> dict:
    """One demo run with N vehicles; its figures (a dict, JSON-ready)."""
    log_dir = out / f"n{n}"
    cmd = [sys.executable, "-m", "mavswarm", "demo", "--headless", f"--scenario={scenario}",
           f"--followers={n - 1}", f"--shape={shape}", f"--info={info}", "--speedup=1", f"--duration={duration_s}",
           f"--base-port={free_base_port(n)}", f"--log-dir={log_dir}", "--log-level=WARNING", "--no-figures"]
    cmd += [] if avoidance else ["--no-avoidance"]
    load0 = os.getloadavg()[0]
    t0 = time.monotonic()
    with open(out / f"n{n}.log", "wb") as f:
        p = subprocess.Popen(cmd, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            rc = p.wait(duration_s * 4 + 120 + 3 * n)
        except subprocess.TimeoutExpired:
            p.terminate()
            rc = p.wait(60)
    row: dict = {"vehicles": n, "rc": rc, "wall_s": round(time.monotonic() - t0, 1),
                 "load_before": round(load0, 2), "load_after": round(os.getloadavg()[0], 2), "cmd": " ".join(cmd)}
    try:
        m = json.loads((log_dir / "metrics.json").read_text())
    except (OSError, ValueError) as e:
        row["error"] = f"no metrics.json: {e}"
        return row
    fol = m["followers"]
    if m.get("leader") is None or not fol:  # the run never flew (e.g. a refused ARM): what it says
        row.update({"error": f"no flight (control steps {m.get('control_steps')})",
                    "real_time_factor": m.get("real_time_factor"), "cpu": m.get("cpu")})
        return row
    ttf = [f["time_to_formation_s"] for f in fol]
    off = offline_metrics(n, duration_s, scenario, info, out, shape, avoidance)
    live_t = {1: m["leader"]["time_to_track_s"], **{f["sysid"]: f["time_to_formation_s"] for f in fol}}
    off_t = {1: off["leader"]["time_to_track_s"], **{f["sysid"]: f["time_to_formation_s"] for f in off["followers"]}}
    diffs = [abs(live_t[k] - off_t[k]) for k in live_t if live_t[k] is not None and off_t.get(k) is not None]
    same_formed = {k for k, t in live_t.items() if t is not None} == {k for k, t in off_t.items() if t is not None}
    row.update({
        "control_step_late_ms": m.get("control_step_late_ms"),
        "control_steps_late_fraction": m.get("control_steps_late_fraction"),
        "latency_ms": m.get("latency_ms"), "transport_ms": m.get("transport_ms"),
        "dttf_s": max(diffs) if diffs else None, "same_formed_as_offline": same_formed,
        "leader_error_final_m": m["leader"]["tracking_error_final_m"],
        "leader_time_to_track_s": m["leader"]["time_to_track_s"],
        "worst_formation_error_final_m": max(f["formation_error_final_m"] for f in fol),
        "followers_formed": sum(t is not None for t in ttf), "followers": len(fol),
        "worst_time_to_formation_s": None if None in ttf else max(ttf),
        "offboard_reentries": m.get("offboard_reentries"), "stale_events": m.get("stale_events"),
        "real_time_factor": m.get("real_time_factor"), "cpu": m.get("cpu"),
        "held_followers": m.get("held_followers"),
    })
    cpu = m.get("cpu") or {}
    row["cpu_per_vehicle_pct"] = {k: None if v.get("percent") is None else round(v["percent"] / n, 3)
                                  for k, v in cpu.items()}
    late = row["control_step_late_ms"] or {}
    frac = row["control_steps_late_fraction"] or {}
    row["real_time"] = bool(rc == 0 and late.get("p95") is not None and late["p95"] < 0.1 * T_S * 1e3
                            and not frac.get("over_1T") and same_formed)
    return row


def offline_metrics(n: int, duration_s: float, scenario: str, info: str, out: Path, shape: str = "v",
                    avoidance: bool = True) -> dict:
    """``mavswarm simulate`` of the demo's scenario (N - 1 followers, same duration)."""
    from gcs.control.follower_mpc import FollowerMpcConfig, SeparationConfig
    from gcs.control.info import InfoPattern
    from gcs.control.shapes import FormationShape
    from sitl.offline import OfflineConfig, simulate_to_dir
    from sitl.scenarios import builtin_scenario

    sc = builtin_scenario(scenario).with_followers(n - 1, shape=FormationShape(shape))
    follower = FollowerMpcConfig(separation=SeparationConfig(enabled=avoidance, d_safe_m=sc.d_safe_m))
    return simulate_to_dir(OfflineConfig(sc, InfoPattern(info), duration_s, follower=follower), out / f"offline-n{n}",
                           figures=False)


def _fmt(v, nd=1):
    return "-" if v is None else f"{v:.{nd}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ns", type=int, nargs="+", default=[3, 6, 11, 16, 21], help="vehicle counts to try")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--scenario", default="spiral")
    ap.add_argument("--info", default="full", choices=["full", "limited"])
    ap.add_argument("--shape", default="v", choices=["v", "grid", "ring"], help="the followers' formation")
    ap.add_argument("--scale", action="store_true",
                    help="issue 11's table: N = 10 25 50 100 150 250 on the line in a grid, every N "
                         "(--keep-going), with the real-time factor and CPU columns")
    ap.add_argument("--no-avoidance", action="store_true", help="fly (and simulate) without the separation constraints")
    ap.add_argument("--keep-going", action="store_true", help="do not stop after the first N that fails")
    ap.add_argument("--out", type=Path, default=None, help="keep the run logs here (default: a temp dir)")
    ap.add_argument("--json", type=Path, default=None, help="write all rows to this file")
    args = ap.parse_args(argv)
    if args.scale:
        if args.ns == ap.get_default("ns"):
            args.ns = [10, 25, 50, 100, 150, 250]
        if args.scenario == ap.get_default("scenario"):
            args.scenario = "line"
        if args.shape == ap.get_default("shape"):
            args.shape = "grid"
        args.keep_going = True
        return scale_table(args)
    if any(n < 2 for n in args.ns):
        raise SystemExit("every N needs a leader and at least one follower (N >= 2)")
    out = args.out or Path(tempfile.mkdtemp(prefix="service-capacity-"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    print(f"logs in {out}; T = {T_S} s; {os.cpu_count()} cpus, load {os.getloadavg()[0]:.2f}", flush=True)
    print(" N  rc  late med/p95/max ms  >0.1T  >T   transport med/p95 ms  lead err  worst err  formed  worst ttf  dttf"
          "  load")
    for n in args.ns:
        r = run_one(n, args.duration, args.scenario, args.info, out, args.shape, not args.no_avoidance)
        rows.append(r)
        if "error" in r:
            print(f"{n:2d}  {r['rc']}  {r['error']}", flush=True)
        else:
            late, lat = r["control_step_late_ms"] or {}, r["transport_ms"] or {}
            fr = r["control_steps_late_fraction"] or {}
            print(f"{n:2d}  {r['rc']:2d}  {_fmt(late.get('median'))}/{_fmt(late.get('p95'))}/{_fmt(late.get('max'))}"
                  f"  {_fmt(fr.get('over_0.1T'), 3)}  {_fmt(fr.get('over_1T'), 3)}"
                  f"  {_fmt(lat.get('median'))}/{_fmt(lat.get('p95'))}"
                  f"  {r['leader_error_final_m']:.3f}  {r['worst_formation_error_final_m']:.3f}"
                  f"  {r['followers_formed']}/{r['followers']}  {_fmt(r['worst_time_to_formation_s'])}"
                  f"  {_fmt(r['dttf_s'])}"
                  f"  {r['load_before']}->{r['load_after']}  {'real time' if r['real_time'] else 'NOT real time'}",
                  flush=True)
        if not r.get("real_time") and not args.keep_going:
            break
    ok = [r["vehicles"] for r in rows if r.get("real_time")]
    print(f"largest N in real time: {max(ok) if ok else None}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "largest_real_time": max(ok) if ok else None}, indent=2) + "\n")
    return 0


def scale_table(args: argparse.Namespace) -> int:
    """Issue 11's table: one demo per N, every N, the columns of the issue."""
    out = args.out or Path(tempfile.mkdtemp(prefix="service-scale-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"logs in {out}; {args.scenario}, {args.shape}, {args.duration:g} s, T = {T_S} s; {os.cpu_count()} cpus, "
          f"load {os.getloadavg()[0]:.2f}", flush=True)
    print("|   N | RTF min / median | CPU % per vehicle (hosts + service) | step late p95 ms | transport p95 ms "
          "| formed / total | max abs(live - offline) ttf s | load before -> after |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for n in args.ns:
        r = run_one(n, args.duration, args.scenario, args.info, out, args.shape, not args.no_avoidance)
        rows.append(r)
        if "error" in r:
            print(f"| {n} | {r['error']} (rc {r['rc']}) | | | | | | {r['load_before']} -> {r['load_after']} |",
                  flush=True)
            continue
        rtf = r["real_time_factor"] or {}
        cpu = r["cpu_per_vehicle_pct"]
        late, tr = r["control_step_late_ms"] or {}, r["transport_ms"] or {}
        print(f"| {n} | {_fmt(rtf.get('min'), 3)} / {_fmt(rtf.get('median'), 3)} "
              f"| {_fmt(cpu.get('vehicle_host'), 2)} + {_fmt(cpu.get('service'), 2)} "
              f"| {_fmt(late.get('p95'))} | {_fmt(tr.get('p95'))} | {r['followers_formed']} / {r['followers']} "
              f"| {_fmt(r['dttf_s'])} | {r['load_before']} -> {r['load_after']} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
