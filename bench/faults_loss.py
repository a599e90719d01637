"""Loss on every link: ``mavswarm demo --headless`` at 0 / 5 / 10 / 20 / 40 % loss with
50 +- 20 ms of delay on every MAVLink link (both directions, through the link proxy) and
every neighbour link, and the same through ``mavswarm simulate`` (offline, same draws).

Prints one row per run: exit code, the followers' worst final formation error, failsafe
events (the vehicles' own: HOLD on late setpoints, LAND on ground-station loss), the service's
neighbour-staleness events, late samples, the control steps' lateness (p95) and the wall time.
Runs go one after the other; the last column is the machine's 1-minute load average at the end
of each run (a live run cannot keep real time on a machine loaded far beyond its cores: the
vehicles' own failsafes then fire whatever the loss).

    .venv/bin/python bench/faults_loss.py [--losses 0,0.05,0.1,0.2,0.4] [--scenarios line,spiral]
        [--infos full,limited] [--speedup 2] [--delay-ms 50] [--jitter-ms 20] [--seeds 0] [--json FILE]

Every process started here is stopped by PID, also on failure or Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sitl.launcher import free_base_port

REPO = Path(__file__).resolve().parents[1]
DURATION_S = {"line": 20.0, "spiral": 30.0}


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


def _flags(loss: float, delay_ms: float, jitter_ms: float, seed: int) -> list[str]:
    return [f"--link-loss={loss}", f"--link-delay-ms={delay_ms}", f"--link-jitter-ms={jitter_ms}",
            f"--neighbour-loss={loss}", f"--neighbour-delay-ms={delay_ms}", f"--neighbour-jitter-ms={jitter_ms}",
            f"--fault-seed={seed}"]


def _run(args: list[str], log: Path, timeout_s: float) -> tuple[int, float]:
    t0 = time.monotonic()
    with open(log, "wb") as out:
        p = subprocess.Popen([sys.executable, "-m", "mavswarm", *args], cwd=REPO, stdout=out,
                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            rc = p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGINT)
            try:
                rc = p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()
                rc = p.wait()
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    return rc, time.monotonic() - t0


def _row(kind: str, scenario: str, info: str, loss: float, seed: int, rc: int, wall_s: float,
         out: Path) -> dict:
    try:
        m = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        m = {}
    errs = [f["formation_error_final_m"] for f in m.get("followers", [])]
    events = m.get("events", [])
    return {"kind": kind, "scenario": scenario, "info": info, "loss": loss, "seed": seed, "exit": rc,
            "error_max_m": max(errs) if errs and None not in errs else None,
            "failsafes": sum(1 for e in events if e["kind"].startswith("failsafe")),
            "other_events": sum(1 for e in events if not e["kind"].startswith("failsafe")),
            "stale": m.get("stale_events"), "late_samples": m.get("late_samples"),
            "late_p95_ms": (m.get("control_step_late_ms") or {}).get("p95"), "wall_s": wall_s,
            "load_1min": os.getloadavg()[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--losses", type=_floats, default=[0.0, 0.05, 0.1, 0.2, 0.4])
    ap.add_argument("--scenarios", default="line,spiral")
    ap.add_argument("--infos", default="full,limited")
    ap.add_argument("--speedup", type=float, default=2.0)
    ap.add_argument("--delay-ms", type=float, default=50.0)
    ap.add_argument("--jitter-ms", type=float, default=20.0)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--no-offline", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="faults-loss-"))
    print(f"{'run':8} {'scenario':8} {'info':8} {'loss':>5} {'seed':>4} {'exit':>4} {'err max m':>10} "
          f"{'failsafes':>9} {'events':>6} {'stale':>5} {'late':>5} {'late p95 ms':>11} {'wall s':>7} {'load':>5}",
          flush=True)
    for scenario in a.scenarios.split(","):
        for info in a.infos.split(","):
            for loss in a.losses:
                for seed in (int(s) for s in a.seeds.split(",")):
                    common = ["--scenario", scenario, "--duration", str(DURATION_S.get(scenario, 20.0)),
                              "--info", info, *_flags(loss, a.delay_ms, a.jitter_ms, seed)]
                    kinds = [("live", ["demo", "--headless", f"--speedup={a.speedup}",
                                       f"--base-port={free_base_port(3)}", "--log-level=WARNING"])]
                    if not a.no_offline:
                        kinds.append(("offline", ["simulate", "--no-figures", "--no-progress"]))
                    for kind, head in kinds:
                        out = tmp / f"{kind}-{scenario}-{info}-{loss}-{seed}"
                        dest = [f"--log-dir={out}"] if kind == "live" else ["--out", str(out)]
                        rc, wall = _run([*head, *common, *dest], out.parent / f"{out.name}.log", 600.0)
                        r = _row(kind, scenario, info, loss, seed, rc, wall, out)
                        rows.append(r)
                        err = "-" if r["error_max_m"] is None else f"{r['error_max_m']:.4f}"
                        p95 = "-" if r["late_p95_ms"] is None else f"{r['late_p95_ms']:.0f}"
                        stale, late = r["stale"] or 0, r["late_samples"] or 0
                        print(f"{kind:8} {scenario:8} {info:8} {100 * loss:4.0f}% {seed:4d} {rc:4d} {err:>10} "
                              f"{r['failsafes']:9d} {r['other_events']:6d} {stale:5d} {late:5d} {p95:>11} "
                              f"{wall:7.1f} {r['load_1min']:5.1f}", flush=True)
    if a.json is not None:
        a.json.write_text(json.dumps(rows, indent=2))
    print(f"logs in {tmp}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
