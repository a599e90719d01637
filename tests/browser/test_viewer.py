"""The viewer in headless Chromium: a real ``mavswarm view`` process, a real Zenoh swarm
(``swarm_fixture``: real payloads, real command queryable), and the page driven like a user.

Viser's GUI is React (Mantine): elements are found by their label text. Readiness is always
something observed (the viewer's printed URL, a row in the page, a command on the service
side), polled with a deadline; never a sleep.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from gcs.links.wire import WireMode
from gcs.links.wire.command import CommandCode
from gcs.links.zenoh.bus import poll_until
from gcs.links.zenoh.config import BusConfig
from sitl.ports import free_tcp_port
from tests.browser.swarm_fixture import SCENARIO, SPEEDUP, SwarmFixture

CHROMIUM = "/usr/bin/chromium"
REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "test-artifacts"
# WebGL through ANGLE's software renderer, so the 3D scene really draws in headless mode
CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
DEADLINE_S = 30.0
STATUS_ROWS = "table.mavswarm-status tbody tr"  # the Vehicles table (plots' legends are tables too)
STATUS_CELLS = "table.mavswarm-status td"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not os.path.exists(CHROMIUM),
                       reason=f"{CHROMIUM} is absent (apt-get install chromium)"),
]



@pytest.fixture
def swarm():
    port = free_tcp_port()
    fx = SwarmFixture(BusConfig(swarm="webtest", listen=(f"tcp/127.0.0.1:{port}",)), n=3)
    fx.start()
    fx.endpoint = f"tcp/127.0.0.1:{port}"
    try:
        yield fx
    finally:
        fx.stop()


@pytest.fixture
def viewer_url(swarm):
    """``mavswarm view`` as a process; ready when it prints its URL. Stopped by PID."""
    http_port = free_tcp_port()
    log = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mavswarm", "view", "--zenoh-connect", swarm.endpoint, "--no-bus-auth",
         "--swarm", "webtest", "--port", str(http_port)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=log, text=True)
    try:
        url = None
        deadline = time.monotonic() + DEADLINE_S
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            if m := re.search(r"open (http://\S+)", line):
                url = m.group(1)
        if url is None:
            log.seek(0)
            pytest.fail(f"mavswarm view printed no URL; stderr:\n{log.read()[-3000:]}")
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


@pytest.fixture
def browser():
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def open_page(browser, url):
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.set_default_timeout(DEADLINE_S * 1000)
    page.goto(url)
    # every vehicle has a row in the status table once telemetry has arrived
    for s in (1, 2, 3):
        page.locator(STATUS_ROWS).filter(has=page.locator("td", has_text=re.compile(rf"^{s}$"))) \
            .first.wait_for()
    return page


def wait_for(swarm, code, pred=lambda c: True):
    ok = poll_until(lambda: any(pred(c) for c in swarm.commands(code)), DEADLINE_S)
    assert ok, f"the service never received {code.name}; got {swarm.commands()}"
    return [c for c in swarm.commands(code) if pred(c)][-1]


def choose(page, label, option):
    """Pick ``option`` in the dropdown labelled ``label``."""
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()


def vector_boxes(page, label):
    """The inputs of the vector input labelled ``label`` (the label names only the first)."""
    first = page.get_by_label(label, exact=True)
    return first.locator("xpath=ancestor::div[count(.//input) > 1][1]").locator("input")


def set_vector(page, label, values):
    """Type each component of the vector input labelled ``label`` (fill + Enter)."""
    boxes = vector_boxes(page, label)
    for i, value in enumerate(values):
        boxes.nth(i).fill(str(value))
        boxes.nth(i).press("Enter")


def vector_shown(page, label):
    return tuple(b.input_value() for b in vector_boxes(page, label).all())


def test_page_shows_every_vehicle(viewer_url, browser):
    page = open_page(browser, viewer_url)
    ids = {t.strip() for t in page.locator(STATUS_ROWS + " td:first-child").all_inner_texts()}
    assert {"1", "2", "3"} <= ids
    roles = {t.strip() for t in page.locator(STATUS_ROWS + " td:nth-child(2)").all_inner_texts()}
    assert roles == {"leader", "follower"}
    page.get_by_text("1 leader, 2 followers").wait_for()
    # what the service says of itself (its status), not what telemetry suggests
    page.get_by_text(f"Scenario: {SCENARIO}").wait_for()
    page.get_by_text("Service phase: idle").wait_for()
    page.get_by_text(f"Speed-up: {SPEEDUP:g}x").wait_for()
    page.get_by_text("P2 full (from the service)").wait_for()
    box = page.get_by_label("Speed-up", exact=True)
    assert poll_until(lambda: box.input_value() == f"{SPEEDUP:g}", DEADLINE_S), box.input_value()


def test_buttons_send_commands_and_state_follows(viewer_url, browser, swarm):
    page = open_page(browser, viewer_url)
    page.get_by_role("button", name="Arm all").click()
    wait_for(swarm, CommandCode.ARM_ALL)
    page.get_by_text("ARM_ALL accepted").first.wait_for()
    page.get_by_role("button", name="Start scenario").click()
    wait_for(swarm, CommandCode.START)
    # the table follows the telemetry: every vehicle shows OFFBOARD
    poll_until(lambda: page.locator(STATUS_CELLS, has_text="OFFBOARD").count() >= 3, DEADLINE_S)
    page.get_by_text("Service phase: running").wait_for()
    assert page.locator(STATUS_CELLS, has_text="OFFBOARD").count() >= 3
    # let trails grow on the screen: the leader has flown part of its circle
    assert poll_until(lambda: swarm.phase > 0.6, DEADLINE_S)
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "viewer.png"))
    page.get_by_role("button", name="Land all").click()
    wait_for(swarm, CommandCode.LAND)
    assert swarm.mode is WireMode.LAND


def test_offset_panel_sends_set_offset(viewer_url, browser, swarm):
    page = open_page(browser, viewer_url)
    choose(page, "Follower", "3")
    # the panel fills in follower 3's current offset (the fixture's V: -1.5, -1.5, 0) in one write
    assert poll_until(lambda: vector_shown(page, "Offset (m)") == ("-1.5", "-1.5", "0"), DEADLINE_S), \
        vector_shown(page, "Offset (m)")
    # typed at machine speed, well inside the client's 50 ms send throttle: every component
    # must still arrive (three separate number inputs lost the middle one)
    set_vector(page, "Offset (m)", ("-2.5", "1.25", "0.5"))
    assert vector_shown(page, "Offset (m)") == ("-2.5", "1.25", "0.5")
    page.get_by_role("button", name="Apply offset").click()
    cmd = wait_for(swarm, CommandCode.SET_OFFSET)
    assert cmd.target_sysid == 3
    assert cmd.offset_enu_m == pytest.approx((-2.5, 1.25, 0.5))
    assert swarm.offsets[3] == pytest.approx((-2.5, 1.25, 0.5))


def test_refused_request_shows_its_reason(viewer_url, browser, swarm):
    page = open_page(browser, viewer_url)
    set_vector(page, "Offset (m)", (50,))
    page.get_by_role("button", name="Apply offset").click()
    wait_for(swarm, CommandCode.SET_OFFSET)
    page.get_by_text("SET_OFFSET refused").first.wait_for()
    page.get_by_text("out of range").first.wait_for()


def test_tabs_share_state(viewer_url, browser, swarm):
    first = open_page(browser, viewer_url)
    first.get_by_role("button", name="Arm all").click()
    wait_for(swarm, CommandCode.ARM_ALL)
    first.get_by_text("ARM_ALL accepted").first.wait_for()
    first.close()  # a closed tab loses nothing: a new one sees the same server-side state
    second = open_page(browser, viewer_url)
    second.get_by_text("ARM_ALL accepted").first.wait_for()
    poll_until(lambda: second.locator(STATUS_CELLS, has_text="yes").count() >= 3, DEADLINE_S)
    assert second.locator(STATUS_CELLS, has_text="yes").count() >= 3


def test_camera_follows_the_swarm_until_unticked(swarm, browser):
    """An in-process viewer (to read the tab's camera on the server side): the camera's
    look-at point goes to the fixture swarm's centroid, at a distance that fits the swarm."""
    import numpy as np

    from web.app import Viewer, ViewerConfig
    from web.camera import CameraMode, fit_distance_m

    viewer = Viewer(ViewerConfig(BusConfig(swarm="webtest", connect=(swarm.endpoint,)), port=free_tcp_port()))
    viewer.start()
    try:
        page = open_page(browser, viewer.url)
        choose(page, "Camera", CameraMode.FOLLOW.value)
        assert poll_until(lambda: viewer.camera.mode is CameraMode.FOLLOW, DEADLINE_S)

        def positions():
            return np.array([m.p_enu_m for m in viewer._bus.latest_telemetry().values()])

        def camera():
            clients = list(viewer._server.get_clients().values())
            return clients[0].camera if clients else None

        def near_centroid():
            cam = camera()
            return cam is not None and np.linalg.norm(cam.look_at - positions().mean(0)) < 0.2

        # the neighbour graph is the service's formation, follower-follower edge included
        assert poll_until(lambda: viewer.scene.graph_edges == ((2, 1), (3, 1), (3, 2)), DEADLINE_S), \
            viewer.scene.graph_edges
        drawn = lambda: viewer.scene._graph is not None and viewer.scene._graph.points.shape == (3, 2, 3)  # noqa: E731
        assert poll_until(drawn, DEADLINE_S)  # the render thread draws right after choosing
        assert poll_until(near_centroid, DEADLINE_S), \
            f"look_at {camera() and camera().look_at} never reached {positions().mean(0)}"
        cam = camera()
        dist = np.linalg.norm(cam.position - cam.look_at)
        # The fit is taken when following starts, with whatever field of view and vehicles the
        # tab had reported by then (its fov arrives after it connects), so assert what a user
        # needs: the whole swarm is in view, and the camera is not absurdly far from it.
        fit = fit_distance_m(positions(), cam.fov, aspect=cam.aspect)
        assert 0.9 * fit <= dist <= max(3.0 * fit, 30.0), (dist, fit)
        choose(page, "Camera", CameraMode.FREE.value)
        assert poll_until(lambda: viewer.camera.mode is CameraMode.FREE, DEADLINE_S)
        before = np.array(cam.look_at)
        page.get_by_role("button", name="Arm all").click()
        page.get_by_role("button", name="Start scenario").click()
        assert poll_until(lambda: swarm.phase > 0.5, DEADLINE_S)  # the swarm moved ~1.5 m
        assert np.linalg.norm(camera().look_at - before) < 0.05  # and the camera stayed
        # the leader's reference trajectory is drawn as it unrolls (from its telemetry target)
        ref = lambda: list(viewer.scene._tracks[1].reference)  # noqa: E731
        assert poll_until(lambda: len(ref()) >= 10, DEADLINE_S), ref()
        assert np.linalg.norm(ref()[-1] - ref()[0]) > 0.5
    finally:
        viewer.stop()
