"""The viewer against the real thing: ``mavswarm demo --headless`` (vehicle processes and the
formation service) and a ``mavswarm view`` process that joins its Zenoh bus, in Chromium.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import tempfile
import time

import pytest

from sitl.launcher import free_base_port
from sitl.ports import free_tcp_port
from tests.browser.test_viewer import CHROMIUM, DEADLINE_S, REPO, browser, pytestmark  # noqa: F401

N_VEHICLES = 3  # the line scenario (Example One)


def _stop(proc: subprocess.Popen, sig=signal.SIGTERM, grace_s: float = 30.0) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _read_until(proc: subprocess.Popen, pattern: str, timeout_s: float,
                seen: list[str] | None = None) -> re.Match | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            return None
        if seen is not None:
            seen.append(line)
        if m := re.search(pattern, line):
            return m
    return None


@pytest.fixture
def demo():
    err = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mavswarm", "demo", "--headless", "--scenario", "line",
         "--duration", "300", "--swarm", "webdemo", "--base-port", str(free_base_port(N_VEHICLES))],
        cwd=REPO, stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        m = _read_until(proc, r"zenoh (?:listen )?((?:tcp|tls)/127\.0\.0\.1:\d+)", 120.0)
        if m is None:
            err.seek(0)
            pytest.fail(f"demo printed no zenoh endpoint; stderr:\n{err.read()[-3000:]}")
        yield m.group(1)
    finally:
        _stop(proc)
        err.close()


@pytest.fixture
def demo_viewer_url(demo):
    proc = subprocess.Popen(
        [sys.executable, "-m", "mavswarm", "view", "--zenoh-connect", demo, "--swarm", "webdemo",
         "--port", str(free_tcp_port())],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        seen: list[str] = []
        m = _read_until(proc, r"open (http://\S+)", DEADLINE_S, seen)
        assert m is not None, "mavswarm view printed no URL; it said:\n" + "".join(seen)[-3000:]
        yield m.group(1)
    finally:
        _stop(proc, grace_s=10.0)


def test_viewer_shows_the_demo_and_its_refusals(demo_viewer_url, browser):  # noqa: F811
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.set_default_timeout(120_000)  # vehicles start, connect and warm up first
    page.goto(demo_viewer_url)
    page.get_by_text(f"{N_VEHICLES} (1 leader, {N_VEHICLES - 1} followers)").wait_for()
    page.get_by_text("Service: alive").wait_for()
    # the demo flies P2 (its --info default) of the line scenario: the service's status says so
    page.get_by_text("P2 full (from the service)").wait_for()
    page.get_by_text("Scenario: line").wait_for()
    page.get_by_text("Service phase:").first.wait_for()
    # Viser 1.1.1's text input is not tied to its label (the label's `for` names no element)
    box = page.locator("div:has(> div > p > label:text-is('Scenario')) input").first
    assert box.input_value() == ""  # the box is for SET_SCENARIO: shown above, not filled in
    box.fill("spiral")
    page.get_by_role("button", name="Set scenario").click()
    page.get_by_text("SET_SCENARIO refused").first.wait_for()
    page.get_by_text("HOLD first").first.wait_for()  # the demo is RUNNING: pause, then switch
    line = page.get_by_text(re.compile(r"^Last reply")).first.inner_text()
    assert re.search(r"\): SET_SCENARIO refused while RUNNING: HOLD first", line), line  # said once
    assert line.count("refused") == 1, line


def _service_bus(endpoint: str):
    """The test's own Zenoh session on the demo's bus: it reads what the service says."""
    from gcs.links.zenoh.bus import ZenohBus
    from gcs.links.zenoh.config import BusConfig
    from gcs.links.zenoh.credentials import swarm_bus_security
    from gcs.links.zenoh.security import VIEWER
    security = swarm_bus_security("webdemo", None, VIEWER)[0]  # the demo's (default) secrets directory
    bus = ZenohBus(BusConfig(swarm="webdemo", connect=(endpoint,), security=security)).open()
    bus.subscribe_service_status()
    bus.subscribe_telemetry()
    return bus


def _slot_error_m(bus, follower: int, d_enu_m) -> float:
    """|p_i - (p_1 + d_i)| from telemetry, the leader's position carried to the follower's
    sample time by its velocity (the two vehicles publish at their own instants)."""
    import math
    telem = bus.latest_telemetry()
    lead, f = telem.get(1), telem.get(follower)
    if lead is None or f is None:
        return math.inf
    dt = f.t_sim_s - lead.t_sim_s
    return math.dist(f.p_enu_m, [p + v * dt + d for p, v, d in zip(lead.p_enu_m, lead.v_enu_m_s, d_enu_m)])


def test_panel_controls_act_on_the_demo_service(demo, demo_viewer_url, browser):  # noqa: F811
    from gcs.links.wire import WireMode
    from gcs.links.wire.status import ServicePhase
    from gcs.links.zenoh.bus import poll_until
    from tests.browser.test_viewer import set_vector

    bus = _service_bus(demo)
    try:
        def phase():
            st = bus.latest_service_status()
            return None if st is None else st.phase

        def wait_phase(want: ServicePhase, timeout_s: float = DEADLINE_S) -> None:
            assert poll_until(lambda: phase() is want, timeout_s, 0.05), \
                f"the service's phase stayed {phase()!r}, expected {want.name}"

        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.set_default_timeout(120_000)  # vehicles start, connect and warm up first
        page.goto(demo_viewer_url)
        page.get_by_text(f"{N_VEHICLES} (1 leader, {N_VEHICLES - 1} followers)").wait_for()
        wait_phase(ServicePhase.RUNNING, 120.0)  # the demo arms, takes off and starts by itself
        page.get_by_text("Service phase: running").wait_for()
        page.set_default_timeout(DEADLINE_S * 1000)

        # 1. pause and resume: the service's own status says so
        page.get_by_role("button", name="Pause (hold)").click()
        wait_phase(ServicePhase.HELD)
        page.get_by_text("HOLD accepted").first.wait_for()
        page.get_by_role("button", name="Resume").click()
        wait_phase(ServicePhase.RUNNING)
        page.get_by_text("RESUME accepted").first.wait_for()

        # 2. a new slot for follower 2: the service takes it, and follower 2 flies there
        new_d = (3.0, 0.0, 2.0)
        assert bus.latest_service_status().slot(2) != pytest.approx(new_d)
        page.get_by_label("Follower", exact=True).click()
        page.get_by_role("option", name="2", exact=True).click()
        set_vector(page, "Offset (m)", new_d)
        page.get_by_role("button", name="Apply offset").click()
        assert poll_until(lambda: bus.latest_service_status().slot(2) == pytest.approx(new_d),
                          DEADLINE_S, 0.05), f"slot(2) stayed {bus.latest_service_status().slot(2)}"
        page.get_by_text("SET_OFFSET accepted").first.wait_for()
        assert poll_until(lambda: _slot_error_m(bus, 2, new_d) < 0.3, DEADLINE_S, 0.05), \
            f"follower 2 is {_slot_error_m(bus, 2, new_d):.3f} m from its new slot"

        # 3. land: the service says LANDING and the vehicles report LAND
        page.get_by_role("button", name="Land all").click()
        wait_phase(ServicePhase.LANDING)
        assert poll_until(lambda: all(t.mode is WireMode.LAND for t in bus.latest_telemetry().values())
                          and len(bus.latest_telemetry()) == N_VEHICLES, DEADLINE_S, 0.05), \
            {s: t.mode.name for s, t in bus.latest_telemetry().items()}

        # 4. on the ground, disarmed by their autopilots: the service's last word says so
        assert poll_until(lambda: all(t.mode is WireMode.ON_GROUND and not t.armed
                                      for t in bus.latest_telemetry().values()), 60.0, 0.1), \
            {s: (t.mode.name, t.armed) for s, t in bus.latest_telemetry().items()}
        # 5. a headless demo ends once every vehicle has landed: the page then shows no
        # stale vehicle (their telemetry came through the service) and says so
        page.get_by_text(re.compile(r"Service: not seen \| vehicles: 0 ")).wait_for()
    finally:
        bus.close()
