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
from tests.browser.test_viewer import (CHROMIUM, DEADLINE_S, REPO, browser, free_tcp_port,  # noqa: F401
                                       pytestmark)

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
        m = _read_until(proc, r"zenoh (?:listen )?(tcp/127\.0\.0\.1:\d+)", 120.0)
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
