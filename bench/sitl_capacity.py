"""How many SITL vehicles this machine runs in real time (``mavswarm sitl``).

Two figures:

1. CPU per vehicle at real time: psutil ``cpu_percent`` of every vehicle host over a window
   (default 15 s), summed and divided by N, for N = 1 and N = 10 (``--cpu-ns``); "max" is
   the busiest host process.
2. Capacity: N is stepped up (``--rtf-ns``); for each N the real-time factor of every
   vehicle is d(sim time)/d(wall time) over a window (default 12 s), with sim time read
   from ``time_boot_ms`` of its ATTITUDE (or SYSTEM_TIME) messages, divided by the
   requested speed-up. The window starts once every vehicle has caught up with the shared
   clock (lag < 0.1 s): vehicles fall behind while N interpreters start and then run
   faster than real time to catch up, which would read as RTF > 1. Reported: min / median
   RTF per N, the lag at the end, and the largest N with min RTF >= 0.95 (and settled).
   Stepping stops after the first N that fails (``--keep-going`` not).

Each swarm is a real ``mavswarm sitl`` subprocess; one probe socket acts as the ground
station every vehicle streams to (a realistic load: the formation service is such a
peer). The probe does not parse the streams continuously: at each sample it drains the
socket and keeps the next, fresh message of each vehicle, so its own cost stays small.
The machine may be shared: the load average is recorded next to every figure.

    .venv/bin/python bench/sitl_capacity.py [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import statistics
import struct
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import psutil

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common

from sitl.launcher import free_base_port

REPO = Path(__file__).resolve().parents[1]
SETTLE_LAG_S = 0.1
ATTITUDE, SYSTEM_TIME = common.MAVLINK_MSG_ID_ATTITUDE, common.MAVLINK_MSG_ID_SYSTEM_TIME


def sim_times_ms(data: bytes) -> list[tuple[int, int]]:
    """(sysid, time_boot_ms) of each ATTITUDE / SYSTEM_TIME packet in a datagram (MAVLink 2)."""
    out, i = [], 0
    while i + 10 <= len(data) and data[i] == 0xFD:
        length, incompat, sysid, compid = data[i + 1], data[i + 2], data[i + 5], data[i + 6]
        msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        payload = data[i + 10:i + 10 + length] + bytes(16)  # MAVLink 2 trims trailing zeros
        if compid == 1 and msgid == ATTITUDE:
            out.append((sysid, struct.unpack_from("<I", payload, 0)[0]))
        elif compid == 1 and msgid == SYSTEM_TIME:
            out.append((sysid, struct.unpack_from("<I", payload, 8)[0]))
        i += 10 + length + 2 + (13 if incompat & 1 else 0)
    return out


class SimClockProbe:
    """A ground-station socket: keeps the vehicles streaming and samples their sim clocks."""

    def __init__(self, ports: list[int]):
        self.ports = ports
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = common.MAVLink(None, srcSystem=255, srcComponent=190)
        self._last_ping = 0.0

    def ping(self) -> None:
        hb = self.mav.heartbeat_encode(common.MAV_TYPE_GCS, common.MAV_AUTOPILOT_INVALID,
                                       0, 0, common.MAV_STATE_ACTIVE).pack(self.mav)
        for p in self.ports:
            self.sock.sendto(hb, ("127.0.0.1", p))
        self._last_ping = time.monotonic()

    def keep_alive(self) -> None:
        if time.monotonic() - self._last_ping >= 0.5:
            self.ping()

    def sample(self, sysids: set[int], timeout_s: float) -> dict[int, tuple[float, int, float]]:
        """sysid -> (wall monotonic s, time_boot_ms, wall UNIX s) of the first message after a drain."""
        self.keep_alive()
        try:
            while True:
                self.sock.recv(65535)
        except BlockingIOError:
            pass
        got: dict[int, tuple[float, int, float]] = {}
        deadline = time.monotonic() + timeout_s
        while set(got) < sysids and time.monotonic() < deadline:
            self.keep_alive()
            r, _, _ = select.select([self.sock], [], [], min(0.5, max(0.0, deadline - time.monotonic())))
            if not r:
                continue
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                continue
            now, now_unix = time.monotonic(), time.time()
            for sysid, tb in sim_times_ms(data):
                if sysid in sysids and sysid not in got:
                    got[sysid] = (now, tb, now_unix)
        return got

    def drain_for(self, seconds: float, tick_s: float = 0.02) -> int:
        """Stay a live peer for ``seconds`` and read every datagram (a client that reads its
        streams); how many came."""
        n, end = 0, time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.keep_alive()
            try:
                while True:
                    self.sock.recv(65535)
                    n += 1
            except BlockingIOError:
                pass
            time.sleep(min(tick_s, left))
        return n

    def idle(self, seconds: float) -> None:
        """Let time pass while staying a live peer (the streams are dropped by the kernel)."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.keep_alive()
            time.sleep(min(0.5, left))

    def close(self) -> None:
        self.sock.close()


class SitlRun:
    """One ``mavswarm sitl --vehicles N`` subprocess, up until ``ALL READY``."""

    def __init__(self, n: int, speedup: float, model: str, ready_timeout_s: float):
        self.n = n
        self.base = free_base_port(n)
        self.cmd = [sys.executable, "-m", "mavswarm", "sitl", "--vehicles", str(n),
                    "--base-port", str(self.base), "--speedup", repr(speedup), "--model", model,
                    "--ready-timeout", repr(ready_timeout_s), "--log-level", "WARNING",
                    "--no-signing"]  # the probes' commands are unsigned; figures comparable with earlier runs
        t0 = time.monotonic()
        self.proc = subprocess.Popen(self.cmd, cwd=REPO, stdout=subprocess.PIPE,
                                     stdin=subprocess.DEVNULL)
        self.lines: list[str] = []
        buf = b""
        while not any(l.startswith("ALL READY") for l in self.lines):
            if self.proc.poll() is not None:
                raise RuntimeError(f"mavswarm sitl exited {self.proc.returncode}: {self.lines}")
            r, _, _ = select.select([self.proc.stdout], [], [], 1.0)
            if r:
                buf += os.read(self.proc.stdout.fileno(), 65536)
                *done, buf = buf.split(b"\n")
                self.lines += [d.decode() for d in done]
        self.startup_s = time.monotonic() - t0
        started = next(l for l in self.lines if l.startswith("STARTED"))
        self.epoch_unix_s = float(started.split("epoch=")[1].split()[0])
        self.children = psutil.Process(self.proc.pid).children()
        self.ports = [self.base + k for k in range(1, n + 1)]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for c in self.children:  # nothing may be left behind, even if sitl misbehaved
            try:
                c.kill()
            except psutil.NoSuchProcess:
                pass
        self.proc.stdout.close()


@dataclass
class CpuFigure:
    n: int
    window_s: float
    cpu_percent_mean: float
    cpu_percent_max: float
    machine_cpu_percent: float
    loadavg_1m: float
    startup_s: float


@dataclass
class RtfFigure:
    n: int
    window_s: float
    rtf_min: float
    rtf_median: float
    rtf_max: float
    vehicles_seen: int
    settle_s: float
    settled: bool
    lag_end_max_s: float
    machine_cpu_percent: float
    loadavg_1m: float
    startup_s: float


def measure_cpu(n: int, window_s: float, args: argparse.Namespace) -> CpuFigure:
    run = SitlRun(n, args.speedup, args.model, args.ready_timeout)
    probe = SimClockProbe(run.ports)
    try:
        probe.ping()
        probe.idle(2.0)  # settle after start-up
        procs = [psutil.Process(c.pid) for c in run.children]
        for p in procs:
            p.cpu_percent(None)
        psutil.cpu_percent(None)
        probe.idle(window_s)
        per = [p.cpu_percent(None) for p in procs]
        return CpuFigure(n, window_s, sum(per) / n, max(per), psutil.cpu_percent(None),
                         os.getloadavg()[0], run.startup_s)
    finally:
        probe.close()
        run.close()


def measure_rtf(n: int, window_s: float, args: argparse.Namespace) -> RtfFigure:
    run = SitlRun(n, args.speedup, args.model, args.ready_timeout)
    probe = SimClockProbe(run.ports)
    try:
        probe.ping()
        sysids = set(range(1, n + 1))

        def lags(sample: dict) -> list[float]:  # shared clock minus the vehicle's sim time
            return [(u - run.epoch_unix_s) * args.speedup - tb / 1000.0 for _, tb, u in sample.values()]
        # Vehicles fall behind the shared clock while N interpreters start, then catch up
        # faster than real time: measuring then would report RTF > 1. Wait until every
        # vehicle is within SETTLE_LAG_S of the clock (or give up after args.settle_timeout).
        t0, settled = time.monotonic(), False
        while time.monotonic() - t0 < args.settle_timeout:
            got = probe.sample(sysids, 10.0)
            if len(got) == n and max(lags(got)) < SETTLE_LAG_S:
                settled = True
                break
            probe.idle(1.0)
        settle_s = time.monotonic() - t0
        first = probe.sample(sysids, 10.0)
        psutil.cpu_percent(None)
        probe.idle(window_s)
        last = probe.sample(set(first), 10.0)
        rtf = [(last[s][1] - first[s][1]) / 1000.0 / (last[s][0] - first[s][0]) / args.speedup
               for s in last]
        if not rtf:
            raise RuntimeError(f"N={n}: no ATTITUDE/SYSTEM_TIME received from any vehicle")
        return RtfFigure(n, window_s, min(rtf), statistics.median(rtf), max(rtf), len(rtf),
                         settle_s, settled, max(lags(last)),
                         psutil.cpu_percent(None), os.getloadavg()[0], run.startup_s)
    finally:
        probe.close()
        run.close()


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, default=None, help="also write the figures to FILE")
    ap.add_argument("--cpu-ns", type=_ints, default=[1, 10], help="N for CPU per vehicle (1,10)")
    ap.add_argument("--cpu-window", type=float, default=15.0, help="CPU window, s (15)")
    ap.add_argument("--rtf-ns", type=_ints, default=[5, 10, 15, 20, 25, 30, 40],
                    help="N stepped up for capacity (5,10,15,20,25,30,40)")
    ap.add_argument("--rtf-window", type=float, default=12.0, help="RTF window, s (12)")
    ap.add_argument("--threshold", type=float, default=0.95, help="min RTF that counts (0.95)")
    ap.add_argument("--keep-going", action="store_true", help="step on after a failing N")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--model", default="paper", choices=["paper", "rigid-body"])
    ap.add_argument("--ready-timeout", type=float, default=300.0)
    ap.add_argument("--settle-timeout", type=float, default=60.0,
                    help="max s to wait for every vehicle to catch up with the clock (60)")
    args = ap.parse_args(argv)

    report: dict = {"command": " ".join([Path(sys.executable).name, *sys.argv]),
                    "cpu_count": psutil.cpu_count(), "loadavg_at_start": os.getloadavg(),
                    "speedup": args.speedup, "model": args.model, "cpu": [], "rtf": []}
    print(f"# load average at start {report['loadavg_at_start']}, {report['cpu_count']} CPUs")
    for n in args.cpu_ns:
        fig = measure_cpu(n, args.cpu_window, args)
        report["cpu"].append(asdict(fig))
        print(f"cpu  N={n:3d}  per vehicle {fig.cpu_percent_mean:5.2f} %  busiest host "
              f"{fig.cpu_percent_max:5.1f} %  (machine {fig.machine_cpu_percent:.0f} %, "
              f"load {fig.loadavg_1m:.2f}, start-up {fig.startup_s:.1f} s)", flush=True)
    largest = None
    for n in args.rtf_ns:
        fig = measure_rtf(n, args.rtf_window, args)
        report["rtf"].append(asdict(fig))
        ok = fig.rtf_min >= args.threshold and fig.vehicles_seen == n and fig.settled
        print(f"rtf  N={n:3d}  min {fig.rtf_min:.3f}  median {fig.rtf_median:.3f}  max "
              f"{fig.rtf_max:.3f}  seen {fig.vehicles_seen}/{n}  settled "
              f"{'yes' if fig.settled else 'NO'} after {fig.settle_s:.0f} s, end lag max "
              f"{fig.lag_end_max_s:.2f} s  (machine "
              f"{fig.machine_cpu_percent:.0f} %, load {fig.loadavg_1m:.2f}, start-up "
              f"{fig.startup_s:.1f} s)  {'ok' if ok else 'BELOW'}", flush=True)
        if ok:
            largest = n
        elif not args.keep_going:
            break
    report["largest_n_realtime"] = largest
    report["threshold"] = args.threshold
    report["loadavg_at_end"] = os.getloadavg()
    print(f"largest N with min RTF >= {args.threshold}: {largest}")
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
