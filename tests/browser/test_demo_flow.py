"""The first five minutes, as a newcomer lives them: a real ``mavswarm demo`` (vehicle
processes, the formation service and its viewer) in headless Chromium. It flies Example Two
(the default's reference) with the paper's two followers, not the default's four: this
machine is shared, and five vehicles plus a browser starve it (the default's scenario is
checked in tests/unit/test_cli.py).

The page is opened late, yet nothing has flown: the demo waits for Start scenario. Start:
the status table's errors fall below 0.1 m. The run finishes; Start again: it flies the
scenario from its t = 0 for its whole duration and forms again. Land all, touchdown, Start
once more: the vehicles take off and form again. Ctrl-C once that run is finished (the
vehicles hover): every vehicle accepts LAND (its .tlog says so), every process stops.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

import psutil
import pytest

from gcs.links.zenoh.bus import poll_until
from sitl.launcher import free_base_port
from sitl.ports import free_tcp_port
from tests.browser.test_viewer import DEADLINE_S, REPO, STATUS_ROWS, browser, pytestmark  # noqa: F401
from tests.browser.test_viewer_service import _read_until, _service_bus, _stop

DURATION_S = 24.0  # sim s of each run (spiral: every follower forms within ~9 s; a loaded browser lags)
SPEEDUP = 1.0
FORMED_M = 0.1
LATE_S = 5.0  # wall s between the URL and opening the page (nothing may have flown by then)


@pytest.fixture
def demo_flow(tmp_path):
    """``mavswarm demo --scenario spiral`` with a shorter run and free ports: (viewer URL,
    Zenoh endpoint, process, the vehicle count, what it printed)."""
    err = open(tmp_path / "demo.stderr", "w+")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mavswarm", "demo", "--scenario=spiral", f"--duration={DURATION_S}",
         f"--speedup={SPEEDUP}", "--swarm=webdemo", f"--port={free_tcp_port()}",
         f"--base-port={free_base_port(3)}", "--log-level=WARNING", f"--log-dir={tmp_path / 'logs'}"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=err, text=True)
    children: list[psutil.Process] = []
    try:
        seen: list[str] = []
        head = _read_until(proc, r"demo: (\S+), (\d+) vehicles.*zenoh listen ((?:tcp|tls)/127\.0\.0\.1:\d+)",
                           120.0, seen)
        url = _read_until(proc, r"demo: viewer on (http://\S+); press Start scenario", 120.0, seen)
        if head is None or url is None:
            err.seek(0)
            pytest.fail("demo did not come up; stdout:\n" + "".join(seen) + "\nstderr:\n" + err.read()[-3000:])
        children = psutil.Process(proc.pid).children(recursive=True)
        yield url.group(1), head.group(3), proc, int(head.group(2)), seen, tmp_path / "logs"
    finally:
        _stop(proc, signal.SIGINT, grace_s=60.0)
        for c in children:
            try:
                c.kill()
            except psutil.Error:
                pass
        err.close()


def _cells(page) -> list[dict[str, str]]:
    heads = [h.strip() for h in page.locator("table.mavswarm-status th").all_inner_texts()]
    return [dict(zip(heads, (c.strip() for c in r.locator("td").all_inner_texts())))
            for r in page.locator(STATUS_ROWS).all()]


def _formed(page, n: int, seen: list) -> bool:
    """Every vehicle's error (leader: tracking, followers: formation) shown and below FORMED_M."""
    rows = _cells(page)
    errs = [r.get("error", "-") for r in rows]
    seen.append((round(time.monotonic(), 1), [(r.get("mode"), r.get("error")) for r in rows]))
    return len(rows) == n and all(e.endswith(" m") and float(e[:-2]) < FORMED_M for e in errs)


def test_demo_waits_for_start_flies_again_after_the_end_and_after_landing(demo_flow, browser):  # noqa: F811
    from gcs.links.wire import WireMode
    from gcs.links.wire.status import ServicePhase

    url, endpoint, proc, n, said, log_dir = demo_flow
    assert n == 3
    bus = _service_bus(endpoint)
    try:
        def status():
            return bus.latest_service_status()

        def wait_phase(want: ServicePhase, timeout_s: float) -> None:
            assert poll_until(lambda: status() is not None and status().phase is want, timeout_s, 0.05), \
                f"the service's phase stayed {status() and status().phase!r}, expected {want.name}"

        def start_and_form(what: str) -> float:
            """Press Start scenario; the run's sim time at START, once every error is below 0.1 m."""
            t_start = status().t_sim_s
            page.get_by_role("button", name="Start scenario").click()
            wait_phase(ServicePhase.RUNNING, DEADLINE_S)
            page.get_by_text(re.compile(r"START accepted")).first.wait_for()
            seen: list = []
            formed = poll_until(lambda: _formed(page, n, seen), 120.0, 0.25)
            (log_dir.parent / f"table-{what.replace(' ', '-')}.txt").write_text("\n".join(map(str, seen)))
            assert formed, (what, seen[::8][-20:])
            return t_start

        # 1. opened late: the vehicles wait, connected and on the ground, for Start
        time.sleep(LATE_S)
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.set_default_timeout(120_000)
        page.goto(url)
        page.get_by_text(f"{n} (1 leader, {n - 1} followers)").wait_for()
        page.get_by_text("Scenario: spiral").wait_for()
        page.get_by_text("Service phase: idle").wait_for()
        wait_phase(ServicePhase.IDLE, DEADLINE_S)
        assert poll_until(lambda: len(bus.latest_telemetry()) == n, DEADLINE_S, 0.1)
        assert all(t.mode is WireMode.ON_GROUND and not t.armed for t in bus.latest_telemetry().values())
        assert sum("viewer on" in line for line in said) == 1  # the URL said once

        # 2. Start: it takes off and forms
        t0 = start_and_form("first run")
        wait_phase(ServicePhase.FINISHED, 120.0)
        assert status().t_sim_s - t0 >= DURATION_S - 0.5

        # 3. the run is over, the vehicles hover: Start flies it again from its t = 0, all of it
        t1 = start_and_form("run again after FINISHED")
        page.get_by_text(re.compile(r"again from its t = 0")).first.wait_for()
        wait_phase(ServicePhase.FINISHED, 120.0)
        assert status().t_sim_s - t1 >= DURATION_S - 0.5  # the step counter started over

        # 4. land: touchdown, disarmed by the autopilots; Start takes off and forms once more
        page.get_by_role("button", name="Land all").click()
        wait_phase(ServicePhase.LANDING, DEADLINE_S)
        assert poll_until(lambda: all(t.mode is WireMode.ON_GROUND and not t.armed
                                      for t in bus.latest_telemetry().values()), 60.0, 0.1), \
            {s: (t.mode.name, t.armed) for s, t in bus.latest_telemetry().items()}
        start_and_form("run after landing")
        telem = bus.latest_telemetry().values()
        assert all(t.armed for t in telem) and max(t.p_enu_m[2] for t in telem) > 1.0  # took off
        wait_phase(ServicePhase.FINISHED, 120.0)
    finally:
        bus.close()
    # Ctrl-C in the finished phase: every vehicle is told to land, every process stops
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 0
    for s in range(1, n + 1):
        assert _lands_accepted(log_dir / f"vehicle-{s}.tlog") == 2, s  # Land all, then Ctrl-C


def _lands_accepted(path) -> int:
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mav

    conn = mavutil.mavlink_connection(str(path), dialect="common")
    n = 0
    try:
        while (m := conn.recv_match(type="COMMAND_ACK")) is not None:
            n += m.command == mav.MAV_CMD_NAV_LAND and m.result == mav.MAV_RESULT_ACCEPTED
        return n
    finally:
        conn.close()
