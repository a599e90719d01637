"""Regenerate the README's screenshot (docs/viewer.png) from a real run.

    .venv/bin/python scripts/screenshot.py [--scenario spiral] [--followers 4] [--at-s 25]
                                           [--out docs/viewer.png]

Starts a real ``mavswarm demo`` (vehicle processes, the formation service, the viewer) on
free ports, joins its Zenoh bus to watch the service's status and the leader's telemetry,
opens the viewer in headless Chromium (/usr/bin/chromium, WebGL in software), waits until
the run has flown ``--at-s`` simulated seconds, folds the Commands and Formation folders so
the status table and the plots are in view, and saves the page. The demo is then stopped
by its PID (it lands the vehicles and stops every process it started).
"""

from __future__ import annotations

import argparse
import re
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gcs.links.wire.status import ServicePhase  # noqa: E402
from gcs.links.zenoh.bus import ZenohBus, poll_until  # noqa: E402
from gcs.links.zenoh.config import BusConfig  # noqa: E402
from gcs.links.zenoh.credentials import swarm_bus_security  # noqa: E402
from gcs.links.zenoh.security import VIEWER  # noqa: E402
from sitl.launcher import free_base_port  # noqa: E402
from sitl.ports import free_tcp_port  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--no-first-run", "--disable-quic"]
SWARM = "screenshot"


def _stop(proc: subprocess.Popen, grace_s: float = 60.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _zenoh_endpoint(proc: subprocess.Popen, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if m := re.search(r"zenoh (?:listen )?((?:tcp|tls)/127\.0\.0\.1:\d+)", line):
            return m.group(1)
    raise SystemExit("the demo printed no Zenoh endpoint")


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2.0):
            return True
    except OSError:
        return False


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="spiral", help="the demo's scenario (default spiral)")
    ap.add_argument("--followers", type=int, default=4, help="followers in a V (default 4)")
    ap.add_argument("--at-s", type=float, default=25.0,
                    help="simulated seconds into the run when the picture is taken (default 25)")
    ap.add_argument("--speedup", type=float, default=1.0,
                    help="the demo's speed-up (below 1 gives a loaded machine headroom)")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "viewer.png", help="PNG to write")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1000)
    a = ap.parse_args()

    from playwright.sync_api import sync_playwright

    port = free_tcp_port()
    n = 1 + a.followers
    demo_help = subprocess.run([sys.executable, "-m", "mavswarm", "demo", "--help"], cwd=REPO,
                               capture_output=True, text=True).stdout
    cmd = [sys.executable, "-m", "mavswarm", "demo", "--scenario", a.scenario,
           "--followers", str(a.followers), "--speedup", str(a.speedup), "--swarm", SWARM, "--port", str(port),
           "--base-port", str(free_base_port(n)), "--log-level", "WARNING"]
    if "--autostart" in demo_help:  # a demo that waits for Start: let it start by itself
        cmd.append("--autostart")
    err = tempfile.TemporaryFile(mode="w+")
    demo = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=err, text=True)
    bus = None
    try:
        endpoint = _zenoh_endpoint(demo, 120.0)
        security = swarm_bus_security(SWARM, None, VIEWER)[0]  # the demo's secrets directory: a viewer's identity
        bus = ZenohBus(BusConfig(swarm=SWARM, connect=(endpoint,), security=security)).open()
        bus.subscribe_service_status()
        bus.subscribe_telemetry()
        url = f"http://127.0.0.1:{port}"
        if not poll_until(lambda: _answers(url), 120.0, 0.2):
            raise SystemExit(f"the viewer never answered at {url}")

        def phase() -> ServicePhase | None:
            st = bus.latest_service_status()
            return None if st is None else st.phase

        def t_sim() -> float:  # the leader's newest simulated time
            st = bus.latest_service_status()
            lead = bus.latest_telemetry().get(st.leader) if st is not None else None
            return -1.0 if lead is None else lead.t_sim_s

        if not poll_until(lambda: phase() is ServicePhase.RUNNING and t_sim() >= 0, 300.0, 0.1):
            raise SystemExit(f"the run never started (phase {phase()})")
        t0 = t_sim()
        print(f"screenshot: run started at t_sim {t0:.1f} s; waiting {a.at_s:g} s", flush=True)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
            try:
                page = browser.new_page(viewport={"width": a.width, "height": a.height})
                page.set_default_timeout(60_000)
                page.goto(url)
                page.locator("table.mavswarm-status tbody tr").nth(n - 1).wait_for()
                for folder in ("Commands", "Formation"):  # fold them: table and plots in view
                    page.get_by_text(folder, exact=True).first.click()
                if not poll_until(lambda: t_sim() - t0 >= a.at_s,
                                  a.at_s * 4 / a.speedup + 60.0, 0.1):
                    raise SystemExit("the run did not reach the requested time")
                # no toasts over the scene (the software-WebGL warning, command replies)
                page.add_style_tag(content=".mantine-Notifications-root { display: none !important; }")
                page.wait_for_timeout(1500)  # the plots' next redraw
                a.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(a.out))
            finally:
                browser.close()
        print(f"screenshot: wrote {a.out}", flush=True)
        return 0
    finally:
        if bus is not None:
            bus.close()
        _stop(demo)
        if demo.returncode not in (0, None, -signal.SIGTERM):
            err.seek(0)
            print(f"demo exited {demo.returncode}:\n{err.read()[-2000:]}", file=sys.stderr)
        err.close()


if __name__ == "__main__":
    raise SystemExit(main())
