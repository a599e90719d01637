"""A spread swarm: one leader and N followers, every agent in its own process.

What a user does to spread the formation service over processes (or machines):

1. write the scenario as a file (``--write-scenario``: the spiral, Example Two, with N
   followers in a V with follower-follower edges, ``Scenario.with_followers(N)``);
2. ``mavswarm sitl --scenario FILE --speedup S`` starts the N + 1 vehicles;
3. ``mavswarm formation --scenario FILE --agent 1 --zenoh-listen tcp/127.0.0.1:P1`` flies the
   leader (and serves viewer commands);
4. ``mavswarm formation --scenario FILE --agent S --zenoh-listen tcp/127.0.0.1:PS
   --zenoh-connect tcp/127.0.0.1:P1`` for each follower S (Zenoh gossip meshes the peers).

Every agent process writes ``run-<S>.csv`` and ``metrics-<S>.json`` to its own log
directory; this prints, per agent, the final error, the time to track/formation (docs/metrics.md
section 7: stays below 0.1 m to the end) next to what ``mavswarm simulate`` gives for the same
scenario (the offline runner, in this process), the control steps' lateness and the latency.

    .venv/bin/python bench/spread_swarm.py [--followers 10] [--speedup 1] [--duration 40] [--json FILE]

Every process started here is stopped by PID, also on failure or Ctrl-C.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sitl.launcher import free_base_port
from sitl.ports import free_tcp_port
from sitl.scenarios import Scenario, builtin_scenario

REPO = Path(__file__).resolve().parents[1]
_KINDS = {"LineReference": "line", "SpiralReference": "spiral", "HoverReference": "hover",
          "FigureEightReference": "figure8", "WaypointReference": "waypoints"}


def scenario_toml(sc: Scenario) -> str:
    """``sc`` in the format of :func:`sitl.scenarios.load_scenario`."""
    def val(v) -> str:
        if isinstance(v, (tuple, list)):
            return "[" + ", ".join(val(e) for e in v) + "]"
        return repr(float(v)) if isinstance(v, (int, float)) and not isinstance(v, bool) else json.dumps(v)

    lines = [f'name = "{sc.name}"', f"duration_s = {float(sc.duration_s)!r}", "", "[reference]",
             f'kind = "{_KINDS[type(sc.reference).__name__]}"']
    lines += [f"{f.name} = {val(getattr(sc.reference, f.name))}" for f in dataclasses.fields(sc.reference)]
    for s in sc.starts:
        lines += ["", "[[vehicle]]", f"sysid = {s.sysid}", f"position = {val(s.p_enu_m)}",
                  f"yaw_deg = {math.degrees(s.yaw_rad)!r}"]
    for e in sc.formation.edges:
        lines += ["", "[[edge]]", f"follower = {e.follower}", f"neighbour = {e.neighbour}",
                  f"offset = {val(e.offset_enu_m)}"]
    return "\n".join(lines) + "\n"



class Child:
    def __init__(self, args: list[str], log: Path) -> None:
        self.log, self._out = log, open(log, "wb")
        self.p = subprocess.Popen([sys.executable, "-m", "mavswarm", *args], cwd=REPO, stdout=self._out,
                                  stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self, grace_s: float = 30.0) -> int | None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self._out.close()
        return self.p.returncode


def wait_for(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.2)
    raise TimeoutError(f"timed out waiting for {what}")


def fly(n_followers: int, speedup: float, duration_s: float, info: str, out: Path) -> dict:
    """Start vehicles and N + 1 agent processes, wait for them all to finish; the figures."""
    sc = builtin_scenario("spiral").with_followers(n_followers)
    scen = out / f"spiral-{n_followers}f.toml"
    scen.write_text(scenario_toml(sc))
    base = free_base_port(len(sc.starts))
    sitl = Child(["sitl", f"--scenario={scen}", f"--base-port={base}", f"--speedup={speedup}",
                  "--log-level=WARNING"], out / "sitl.log")
    agents: dict[int, Child] = {}
    try:
        wait_for(lambda: "ALL READY" in sitl.text() or sitl.p.poll() is not None, 60 + 3 * len(sc.starts), "sitl")
        if "ALL READY" not in sitl.text():
            raise RuntimeError(f"sitl did not start: {sitl.text()}")
        common = [f"--scenario={scen}", f"--info={info}", f"--duration={duration_s}", f"--speedup={speedup}",
                  f"--base-port={base}", "--log-level=WARNING"]
        p1 = free_tcp_port()
        agents[1] = Child(["formation", "--agent=1", f"--zenoh-listen=tcp/127.0.0.1:{p1}",
                           f"--log-dir={out / 'agent-1'}", *common], out / "agent-1.log")
        for s in sc.formation.followers:  # each waits for fresh data from its neighbours on the bus
            agents[s] = Child(["formation", f"--agent={s}", f"--zenoh-listen=tcp/127.0.0.1:{free_tcp_port()}",
                               f"--zenoh-connect=tcp/127.0.0.1:{p1}", f"--log-dir={out / f'agent-{s}'}",
                               *common], out / f"agent-{s}.log")
        t0 = time.monotonic()
        deadline = t0 + duration_s / speedup * 3 + 120
        for a in agents.values():
            a.p.wait(max(1.0, deadline - time.monotonic()))
        wall = time.monotonic() - t0
    finally:
        codes = {s: a.stop() for s, a in agents.items()}
        sitl.stop()
    rows = {}
    for s in sc.formation.agents:
        suffix = f"-{s}"
        try:
            m = json.loads((out / f"agent-{s}" / f"metrics{suffix}.json").read_text())
        except (OSError, ValueError) as e:
            rows[s] = {"rc": codes[s], "error": str(e)}
            continue
        if s == sc.leader:
            ent = {"time_to_s": m["leader"]["time_to_track_s"], "error_final_m": m["leader"]["tracking_error_final_m"]}
        else:
            f = m["followers"][0]
            ent = {"time_to_s": f["time_to_formation_s"], "error_final_m": f["formation_error_final_m"]}
        ent.update(rc=codes[s], late_ms=m.get("control_step_late_ms"), latency_ms=m.get("latency_ms"),
                   stale_events=m.get("stale_events"), held=m.get("held_followers"),
                   holds=m.get("follower_holds"), resumes=m.get("follower_resumes"),
                   reentries=m.get("offboard_reentries"))
        rows[s] = ent
    return {"followers": n_followers, "speedup": speedup, "duration_s": duration_s, "info": info,
            "wall_s": round(wall, 1), "scenario_file": str(scen), "agents": rows,
            "all_formed": all(r.get("time_to_s") is not None for r in rows.values()),
            "load": round(os.getloadavg()[0], 2)}


def offline_times(n_followers: int, duration_s: float, info: str, out: Path) -> dict[int, float | None]:
    """sysid -> time to track/formation of the same scenario flown by ``mavswarm simulate``."""
    from gcs.control.info import InfoPattern
    from sitl.offline import OfflineConfig, simulate_to_dir

    sc = builtin_scenario("spiral").with_followers(n_followers)
    m = simulate_to_dir(OfflineConfig(sc, InfoPattern(info), duration_s), out / "offline", figures=False)
    times = {sc.leader: m["leader"]["time_to_track_s"]}
    times.update({f["sysid"]: f["time_to_formation_s"] for f in m["followers"]})
    return times


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, default=10)
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--duration", type=float, default=40.0, help="simulated seconds")
    ap.add_argument("--info", default="full", choices=["full", "limited"])
    ap.add_argument("--out", type=Path, default=None, help="keep the logs here (default: a temp dir)")
    ap.add_argument("--write-scenario", type=Path, default=None,
                    help="only write the scenario TOML (spiral + N followers) to this file and exit")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.followers < 1:
        raise SystemExit("--followers must be >= 1")
    if args.write_scenario:
        args.write_scenario.write_text(scenario_toml(builtin_scenario("spiral").with_followers(args.followers)))
        return 0
    out = args.out or Path(tempfile.mkdtemp(prefix="spread-swarm-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"logs in {out}", flush=True)
    r = fly(args.followers, args.speedup, args.duration, args.info, out)
    off = offline_times(args.followers, args.duration, args.info, out)
    for s, e in r["agents"].items():
        e["offline_time_to_s"] = off.get(s)
    print(f"{1 + args.followers} agents in {2 + 1 + args.followers} processes, speedup {args.speedup}, "
          f"{args.duration} s sim, info {args.info}, wall {r['wall_s']} s, load {r['load']}")
    print("agent  rc  time_to(s)  offline(s)  error_final(m)  late p95/max ms  latency med/p95 ms  stale  "
          "holds/resumes")
    for s, e in r["agents"].items():
        if "error" in e:
            print(f"{s:5d}  {e['rc']}  {e['error']}")
            continue
        late, lat = e["late_ms"] or {}, e["latency_ms"] or {}
        f = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
        print(f"{s:5d}  {e['rc']}  {f(e['time_to_s']):>9}  {f(e['offline_time_to_s']):>9}  {e['error_final_m']:.4f}  "
              f"{f(late.get('p95'))}/{f(late.get('max'))}  {f(lat.get('median'))}/{f(lat.get('p95'))}  "
              f"{e['stale_events']}  {e['holds']}/{e['resumes']}")
    print("all converged" if r["all_formed"] else "NOT all converged")
    if args.json:
        args.json.write_text(json.dumps(r, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
