"""CPU of one MavlinkLink receiving one real ``mavswarm vehicle`` at speed-up 1.

Starts one vehicle process, connects one link, waits for telemetry, then measures the
link's receive thread CPU (psutil per-thread times of this process) and this process's CPU
over ``--duration`` wall seconds; the vehicle's own CPU is not counted.

    .venv/bin/python bench/link_cpu.py [--duration 15]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from procs import VehicleProc  # noqa: E402

from gcs.links.mavlink.link import MavlinkLink  # noqa: E402


def _thread_cpu_s(proc: psutil.Process, native_id: int) -> float:
    for t in proc.threads():
        if t.id == native_id:
            return t.user_time + t.system_time
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0)
    a = ap.parse_args()
    vp = VehicleProc(1, speedup=1.0, log_level="WARNING").start()
    try:
        with MavlinkLink(1, vp.port) as link:
            link.wait_connected(60.0)
            link.wait_telemetry_after(0.5, 60.0)
            assert link._thread is not None  # a link of its own (no hub): its own receive thread
            tid = link._thread.native_id
            me = psutil.Process()
            rx0 = sum(link.rx_counts.values())
            sk0 = sum(getattr(link, "skipped_counts", {}).values())  # absent before header peeking
            c0, t0, p0 = _thread_cpu_s(me, tid), time.monotonic(), me.cpu_times()
            time.sleep(a.duration)
            c1, t1, p1 = _thread_cpu_s(me, tid), time.monotonic(), me.cpu_times()
            rx1 = sum(link.rx_counts.values())
            sk1 = sum(getattr(link, "skipped_counts", {}).values())
            wall = t1 - t0
            thread_pct = 100.0 * (c1 - c0) / wall
            proc_pct = 100.0 * ((p1.user + p1.system) - (p0.user + p0.system)) / wall
            print(f"wall {wall:.1f} s: receive thread {thread_pct:.2f} % of a core, process {proc_pct:.2f} %, "
                  f"decoded {(rx1 - rx0) / wall:.0f} msg/s, skipped {(sk1 - sk0) / wall:.0f} msg/s, "
                  f"load {psutil.getloadavg()[0]:.2f}")
    finally:
        vp.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
