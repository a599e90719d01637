"""How a swarm of vehicle hosts scales on this machine (``mavswarm sitl --vehicles N``).

For each N (default 10, 25, 50, 100, 150, 250) one real ``mavswarm sitl`` subprocess (its
default: the vehicles spread over one host per core) is measured twice:

- **no client**: nobody is a peer of any vehicle (no streams are sent); the hosts' CPU over
  a window (psutil, all hosts summed) divided by N, and the real-time factor over the
  window (sim clocks sampled just before and after it);
- **client**: one ground-station-like socket is a peer of every vehicle (sends it GCS
  heartbeats, receives every stream at the default rates and drains them); the same two
  figures over a second window.

On a shared machine a starved host runs below real time while using little CPU, so each
case also gets **CPU per vehicle at RTF 1**: the hosts' CPU seconds per simulated second
over the window, / N (what a vehicle costs when it keeps up, largely independent of load).

``--state hover`` arms every vehicle and takes it off to 2 m before measuring (the
autopilot then runs its position loop and P4 at 25 Hz per vehicle), ``ground`` (default)
leaves them disarmed on the ground. RTF is d(sim time)/d(wall time) of each vehicle, sim
time read from the ``time_boot_ms`` of its telemetry, min and median over the vehicles.
The machine may be shared: the load average is printed next to every row.

``single`` measures one ``mavswarm vehicle`` process of a checkout (``--repo``, e.g. an
older one for a before/after figure): its CPU idle (no peer) and streaming to one client.

    .venv/bin/python bench/swarm_scale.py [--ns 10,25,50] [--state hover] [--json FILE]
    .venv/bin/python bench/swarm_scale.py single [--repo DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sitl_capacity import SETTLE_LAG_S, SimClockProbe, SitlRun

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common

from vehicles.endpoint import PEER_TIMEOUT_S

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Row:
    n: int
    hosts: int
    state: str
    rtf_min_no_client: float
    rtf_median_no_client: float
    cpu_per_vehicle_no_client: float
    cpu_per_vehicle_rtf1_no_client: float
    rtf_min_client: float
    rtf_median_client: float
    cpu_per_vehicle_client: float
    cpu_per_vehicle_rtf1_client: float
    datagrams_per_s_client: float
    loadavg_1m: float
    startup_s: float


def _rtf(a: dict, b: dict, speedup: float) -> list[float]:
    return [(b[s][1] - a[s][1]) / 1000.0 / (b[s][0] - a[s][0]) / speedup for s in b if s in a]


def _cpu(procs: list[psutil.Process], seconds: float, during=None) -> float:
    """Summed CPU percent of ``procs`` over ``seconds`` (``during(seconds)`` passes the time)."""
    for p in procs:
        p.cpu_percent(None)
    (during or time.sleep)(seconds)
    return sum(p.cpu_percent(None) for p in procs)


def _cpu_s(procs: list[psutil.Process]) -> float:
    return sum(sum(p.cpu_times()[:2]) for p in procs)


def _sim_s(a: dict, b: dict) -> float:
    """Median simulated seconds the vehicles advanced between two samples."""
    return statistics.median((b[s][1] - a[s][1]) / 1000.0 for s in b if s in a)


def _take_off_all(probe: SimClockProbe, sysids: set[int]) -> None:
    """Arm every vehicle and take it off to its default altitude (2 m), as a ground station would."""
    m = probe.mav
    for cmd, params in ((common.MAV_CMD_COMPONENT_ARM_DISARM, [1.0] + [0.0] * 6),
                        (common.MAV_CMD_NAV_TAKEOFF, [float("nan")] * 7)):
        for s, port in zip(sorted(sysids), probe.ports):
            probe.sock.sendto(m.command_long_encode(s, 1, cmd, 0, *params).pack(m), ("127.0.0.1", port))
        probe.idle(1.0)


def measure(n: int, args: argparse.Namespace) -> Row:
    run = SitlRun(n, args.speedup, args.model, args.ready_timeout)
    probe = SimClockProbe(run.ports)
    sysids = set(range(1, n + 1))
    try:
        hosts = [psutil.Process(c.pid) for c in run.children]
        probe.ping()
        if args.state == "hover":
            _take_off_all(probe, sysids)
            probe.idle(8.0 / args.speedup + 2.0)  # the climb
        t0 = time.monotonic()  # let every vehicle catch up with the shared clock after start-up
        while time.monotonic() - t0 < args.settle_timeout:
            got = probe.sample(sysids, 10.0)
            lags = [(u - run.epoch_unix_s) * args.speedup - tb / 1000.0 for _, tb, u in got.values()]
            if len(got) == n and max(lags) < SETTLE_LAG_S:
                break
            probe.idle(1.0)
        # No client: stop being a peer and wait until every vehicle has dropped us.
        first = probe.sample(sysids, 10.0)
        if args.state == "hover":  # a flying vehicle without a ground station lands (COM_DL_LOSS_T)
            set_no_gcs_failsafe(probe, sysids)
        time.sleep(PEER_TIMEOUT_S + 1.5)
        c0 = _cpu_s(hosts)
        cpu_alone = _cpu(hosts, args.window)
        c1, mid = _cpu_s(hosts), probe.sample(sysids, 10.0)
        rtf_alone = _rtf(first, mid, args.speedup)  # (sim clocks cannot be read without being a peer)
        rtf1_alone = 100.0 * (c1 - c0) / max(1e-9, statistics.median(rtf_alone) * args.window * args.speedup) / n
        # One client reading every vehicle.
        received = [0]

        def read_streams(seconds: float) -> None:
            received[0] += probe.drain_for(seconds)

        read_streams(1.0)
        received[0] = 0
        c2 = _cpu_s(hosts)
        cpu_client = _cpu(hosts, args.window, read_streams)
        rate = received[0] / args.window
        c3, last = _cpu_s(hosts), probe.sample(sysids, 10.0)
        rtf_client = _rtf(mid, last, args.speedup)
        rtf1_client = 100.0 * (c3 - c2) / max(1e-9, _sim_s(mid, last)) / n
        return Row(n, len(hosts), args.state, min(rtf_alone), statistics.median(rtf_alone), cpu_alone / n,
                   rtf1_alone, min(rtf_client), statistics.median(rtf_client), cpu_client / n, rtf1_client, rate,
                   os.getloadavg()[0], run.startup_s)
    finally:
        probe.close()
        run.close()


def set_no_gcs_failsafe(probe: SimClockProbe, sysids: set[int]) -> None:
    """COM_DL_LOSS_T = 300 s (its largest) on every vehicle, so one left without a ground station keeps hovering."""
    m = probe.mav
    for s, port in zip(sorted(sysids), probe.ports):
        probe.sock.sendto(m.param_set_encode(s, 1, b"COM_DL_LOSS_T", 300.0, common.MAV_PARAM_TYPE_REAL32).pack(m),
                          ("127.0.0.1", port))
    probe.idle(0.5)


def single(args: argparse.Namespace) -> int:
    """CPU of one ``mavswarm vehicle`` of ``--repo``: idle (no peer), then streaming to one client."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "mavswarm", "vehicle", "--sysid", "1", "--port", str(port),
                             "--log-level", "WARNING"], cwd=args.repo, stdout=subprocess.DEVNULL)
    probe = SimClockProbe([port])
    try:
        time.sleep(4.0)
        p = psutil.Process(proc.pid)
        idle = _cpu([p], args.window)
        probe.ping()
        probe.idle(1.0)
        got = [0]

        def read(seconds: float) -> None:
            got[0] += probe.drain_for(seconds, 0.05)
        streaming = _cpu([p], args.window, read)
        print(f"one `mavswarm vehicle` of {args.repo}: idle {idle:.2f} % of a core, streaming to one client "
              f"{streaming:.2f} % ({got[0] / args.window:.0f} datagrams/s); load {os.getloadavg()[0]:.2f}")
    finally:
        probe.close()
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", nargs="?", choices=["swarm", "single"], default="swarm")
    ap.add_argument("--ns", default="10,25,50,100,150,250", help="swarm sizes (10,25,50,100,150,250)")
    ap.add_argument("--state", choices=["ground", "hover"], default="ground")
    ap.add_argument("--window", type=float, default=10.0, help="measurement window, s (10)")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--model", default="paper", choices=["paper", "rigid-body"])
    ap.add_argument("--ready-timeout", type=float, default=300.0)
    ap.add_argument("--settle-timeout", type=float, default=60.0)
    ap.add_argument("--repo", type=Path, default=REPO, help="single: the checkout whose vehicle runs")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to FILE")
    args = ap.parse_args(argv)
    if args.mode == "single":
        return single(args)
    print(f"# {psutil.cpu_count()} CPUs, load average at start {os.getloadavg()}; state {args.state}; "
          f"CPU % of one core per vehicle, all hosts summed / N", flush=True)
    print(f"{'N':>4} {'hosts':>5} | {'no client: RTF min':>18} {'median':>6} {'CPU/veh':>8} {'@RTF1':>7} | "
          f"{'client: RTF min':>15} {'median':>6} {'CPU/veh':>8} {'@RTF1':>7} {'dgram/s':>8} | load", flush=True)
    rows = []
    for n in (int(v) for v in args.ns.split(",") if v):
        r = measure(n, args)
        rows.append(asdict(r))
        print(f"{r.n:>4} {r.hosts:>5} | {r.rtf_min_no_client:>18.3f} {r.rtf_median_no_client:>6.3f} "
              f"{r.cpu_per_vehicle_no_client:>7.2f}% {r.cpu_per_vehicle_rtf1_no_client:>6.2f}% | "
              f"{r.rtf_min_client:>15.3f} {r.rtf_median_client:>6.3f} {r.cpu_per_vehicle_client:>7.2f}% "
              f"{r.cpu_per_vehicle_rtf1_client:>6.2f}% {r.datagrams_per_s_client:>8.0f} | {r.loadavg_1m:.1f}",
              flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps({"command": " ".join(sys.argv), "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
