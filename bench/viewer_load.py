"""Viewer load: 50 vehicles' telemetry at 20 Hz, the viewer's CPU and its achieved frame rate.

    .venv/bin/python bench/viewer_load.py [--vehicles 50] [--rate-hz 20] [--seconds 20] [--no-browser]

A publisher process (tests/browser/swarm_fixture.py, real Zenoh, real Telemetry payloads)
sends every vehicle's telemetry at --rate-hz. The viewer (``web.app.Viewer``) runs in this
process, so psutil's CPU time of this process is the viewer's: its Zenoh session, its render
thread and the Viser web server. A headless Chromium (its own process, not counted) keeps one
page open so the viewer really serialises and sends every frame. Prints the figures.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gcs.links.bus_config import BusConfig  # noqa: E402
from gcs.links.zenoh_bus import poll_until  # noqa: E402
from web.app import Viewer  # noqa: E402

CHROMIUM = "/usr/bin/chromium"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--rate-hz", type=float, default=20.0)
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement window")
    ap.add_argument("--no-browser", action="store_true", help="no Chromium page connected")
    a = ap.parse_args()

    zport, hport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    pub = browser = None
    viewer = Viewer(BusConfig(swarm="bench", connect=(endpoint,)), port=hport)
    profile = tempfile.TemporaryDirectory()
    try:
        pub = subprocess.Popen([sys.executable, str(REPO / "tests/browser/swarm_fixture.py"),
                                "--listen", endpoint, "--swarm", "bench",
                                "--vehicles", str(a.vehicles), "--rate-hz", str(a.rate_hz)],
                               stdout=subprocess.PIPE, text=True)
        if pub.stdout.readline().strip() != "ready":
            raise SystemExit("publisher did not start")
        url = viewer.start()
        if not poll_until(lambda: viewer.stats().vehicles >= a.vehicles, 30.0):
            raise SystemExit(f"viewer saw only {viewer.stats().vehicles} vehicles")
        if not a.no_browser and os.path.exists(CHROMIUM):
            browser = subprocess.Popen(
                [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", f"--user-data-dir={profile.name}", "--remote-debugging-port=0", url],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            server = viewer._server
            if not poll_until(lambda: len(server.get_clients()) > 0, 60.0):
                raise SystemExit("the browser never connected")
        me = psutil.Process()
        time.sleep(3.0)  # warm-up: the browser's first full scene replay is not steady state
        s0, c0 = viewer.stats(), me.cpu_times()
        w0 = time.monotonic()
        time.sleep(a.seconds)
        s1, c1 = viewer.stats(), me.cpu_times()
        wall = time.monotonic() - w0
        cpu = (c1.user - c0.user) + (c1.system - c0.system)
        frames, fresh = s1.frames - s0.frames, s1.fresh_frames - s0.fresh_frames
        rx = s1.telemetry_rx - s0.telemetry_rx
        print(f"vehicles {a.vehicles}, telemetry {a.rate_hz:g} Hz each, window {wall:.1f} s, "
              f"browser {'connected' if browser else 'none'}")
        print(f"viewer frames: {frames / wall:.1f} Hz (target {viewer.rate_hz:g}), "
              f"frames with new telemetry: {fresh / wall:.1f} Hz")
        print(f"telemetry received: {rx / wall:.0f} msg/s (sent {a.vehicles * a.rate_hz:.0f})")
        print(f"viewer process CPU: {100.0 * cpu / wall:.1f} % of one core")
        return 0
    finally:
        viewer.stop()
        stop(browser)
        stop(pub)
        profile.cleanup()


if __name__ == "__main__":
    raise SystemExit(main())
