"""Viewer load: N vehicles' telemetry at 20 Hz, the viewer's CPU and frame rate, and the browser's.

    .venv/bin/python bench/viewer_load.py [--vehicles 3 25 100] [--rate-hz 20] [--seconds 20] [--no-browser]

For each N in turn: a publisher process (tests/browser/swarm_fixture.py, real Zenoh, real
Telemetry payloads, flying) sends every vehicle's telemetry at --rate-hz (the formation
service publishes at 10 Hz: this is twice that). The viewer (``web.app.Viewer``) runs in
this process, so psutil's CPU time of this process is the viewer's: its Zenoh session, its
render thread and the Viser web server. A headless Chromium (its own processes, WebGL in
software as in the browser tests) keeps one page open, so the viewer really serialises and
sends every frame; its CPU (every Chromium process: it draws the scene in software) is
reported beside. Prints one line per N.
"""

from __future__ import annotations

import argparse
import math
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

from gcs.links.zenoh.bus import poll_until  # noqa: E402
from gcs.links.zenoh.config import BusConfig  # noqa: E402
from web.app import Viewer, ViewerConfig  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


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


def measure(n: int, rate_hz: float, seconds: float, browser_on: bool) -> dict[str, float]:
    """One run with ``n`` vehicles: the viewer's and the browser's CPU, frames, telemetry."""
    zport, hport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    pub = browser = None
    viewer = Viewer(ViewerConfig(BusConfig(swarm="bench", connect=(endpoint,)), port=hport))
    profile = tempfile.TemporaryDirectory()
    try:
        pub = subprocess.Popen([sys.executable, str(REPO / "tests/browser/swarm_fixture.py"),
                                "--listen", endpoint, "--swarm", "bench",
                                "--vehicles", str(n), "--rate-hz", str(rate_hz), "--fly"],
                               stdout=subprocess.PIPE, text=True)
        assert pub.stdout is not None
        if pub.stdout.readline().strip() != "ready":
            raise SystemExit("publisher did not start")
        url = viewer.start()
        if not poll_until(lambda: viewer.stats().vehicles >= n, 60.0):
            raise SystemExit(f"viewer saw only {viewer.stats().vehicles} vehicles")
        if browser_on:
            browser = subprocess.Popen(
                [CHROMIUM, "--headless", *CHROMIUM_ARGS, f"--user-data-dir={profile.name}",
                 "--remote-debugging-port=0", "--window-size=1400,900", url],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            server = viewer._server
            assert server is not None
            if not poll_until(lambda: len(server.get_clients()) > 0, 60.0):
                raise SystemExit("the browser never connected")
        me = psutil.Process()
        time.sleep(5.0)  # warm-up: the browser's first full scene replay is not steady state
        tree = _tree(browser)
        s0, c0, b0 = viewer.stats(), _cpu(me), sum(_cpu(p) for p in tree)
        w0 = time.monotonic()
        time.sleep(seconds)
        s1, c1, b1 = viewer.stats(), _cpu(me), sum(_cpu(p) for p in tree)
        wall = time.monotonic() - w0
        return {"vehicles": n, "frame_hz": (s1.frames - s0.frames) / wall,
                "fresh_hz": (s1.fresh_frames - s0.fresh_frames) / wall,
                "rx_per_s": (s1.telemetry_rx - s0.telemetry_rx) / wall, "sent_per_s": n * rate_hz,
                "viewer_cpu_pct": 100.0 * (c1 - c0) / wall,
                "browser_cpu_pct": 100.0 * (b1 - b0) / wall if browser else math.nan}
    finally:
        viewer.stop()
        stop(browser)
        stop(pub)
        profile.cleanup()


def _tree(proc: subprocess.Popen | None) -> list[psutil.Process]:
    if proc is None:
        return []
    root = psutil.Process(proc.pid)
    return [root, *root.children(recursive=True)]


def _cpu(p: psutil.Process) -> float:
    try:
        t = p.cpu_times()
        return t.user + t.system
    except psutil.NoSuchProcess:
        return 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--vehicles", type=int, nargs="+", default=[3, 25, 100])
    ap.add_argument("--rate-hz", type=float, default=20.0)
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement window per N")
    ap.add_argument("--no-browser", action="store_true", help="no Chromium page connected")
    a = ap.parse_args()
    browser_on = not a.no_browser and os.path.exists(CHROMIUM)
    print(f"telemetry {a.rate_hz:g} Hz per vehicle, window {a.seconds:g} s, "
          f"browser {'connected' if browser_on else 'none'}, viewer target 25 frames/s")
    print(f"{'vehicles':>8} {'frames/s':>9} {'fresh/s':>8} {'telemetry rx/s':>15} "
          f"{'viewer CPU':>11} {'browser CPU':>12}")
    for n in a.vehicles:
        r = measure(n, a.rate_hz, a.seconds, browser_on)
        print(f"{n:>8} {r['frame_hz']:>9.1f} {r['fresh_hz']:>8.1f} "
              f"{r['rx_per_s']:>7.0f} of {r['sent_per_s']:<5.0f} {r['viewer_cpu_pct']:>9.1f} % "
              f"{r['browser_cpu_pct']:>10.1f} %", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
