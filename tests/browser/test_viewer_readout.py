"""What a person reads in the viewer, in headless Chromium against a real ``mavswarm view``
(or an in-process ``Viewer``) on a real Zenoh swarm (``swarm_fixture``): the altitude
column, values cleared after landing, the landed phase, a reply said once, the info
dropdown's choices, plot ticks and colours, drop lines and shadows, the overview camera.
"""

from __future__ import annotations

import math
import re

import numpy as np

from gcs.links.wire.command import CommandCode
from gcs.links.zenoh.bus import poll_until
from gcs.links.zenoh.config import BusConfig
from sitl.ports import free_tcp_port
from tests.browser.test_viewer import (  # noqa: F401  (fixtures)
    DEADLINE_S,
    STATUS_ROWS,
    browser,
    open_page,
    pytestmark,
    swarm,
    viewer_url,
    wait_for,
)
from web.colours import vehicle_hex, vehicle_rgb


def row_cells(page, sysid: int) -> list[str]:
    row = page.locator(STATUS_ROWS).filter(has=page.locator("td", has_text=re.compile(rf"^{sysid}$"))).first
    return [c.strip() for c in row.locator("td").all_inner_texts()]


def header(page) -> list[str]:
    return [h.strip() for h in page.locator("table.mavswarm-status th").all_inner_texts()]


def until(pred, what: str) -> None:
    assert poll_until(pred, DEADLINE_S, 0.1), what


def test_altitude_column_and_values_cleared_after_landing(viewer_url, browser, swarm):  # noqa: F811
    page = open_page(browser, viewer_url)
    cols = header(page)
    assert cols == ["sysid", "role", "mode", "armed", "alt", "link", "solve", "error", "failsafe"]
    alt, solve, err, fs = (cols.index(c) for c in ("alt", "solve", "error", "failsafe"))
    assert row_cells(page, 2)[alt] == "0.00 m"
    page.get_by_role("button", name="Arm all").click()
    page.get_by_role("button", name="Start scenario").click()
    wait_for(swarm, CommandCode.START)
    until(lambda: all(row_cells(page, s)[alt] != "0.00 m" for s in (1, 2, 3)), "altitude never rose")
    assert row_cells(page, 1)[alt] == "2.00 m"  # the fixture flies at 2 m
    until(lambda: row_cells(page, 2)[solve].endswith(" ms") and row_cells(page, 2)[err].endswith(" m"),
          f"no live solve time / error while running: {row_cells(page, 2)}")
    # the cells do not wrap: every row is one line high
    heights = page.locator(STATUS_ROWS).evaluate_all("rows => rows.map(r => r.getBoundingClientRect().height)")
    assert max(heights) < 1.6 * min(heights), heights

    page.get_by_role("button", name="Land all").click()
    wait_for(swarm, CommandCode.LAND)
    # while landing (armed, in LAND) follower 3's failsafe is shown
    until(lambda: row_cells(page, 3)[fs] == "NEIGHBOUR_STALE", f"no failsafe while landing: {row_cells(page, 3)}")
    # touch-down: the autopilot disarms; the service's status still says LANDING
    until(lambda: all(row_cells(page, s)[3] == "no" for s in (1, 2, 3)), "never disarmed")
    page.get_by_text("Service phase: landed").wait_for()
    for s in (1, 2, 3):
        cells = row_cells(page, s)
        assert cells[2] == "ON_GROUND" and cells[alt] == "0.00 m"
        assert (cells[solve], cells[err], cells[fs]) == ("-", "-", "-"), cells
    assert swarm.service_phase.name == "LANDING"  # the viewer derived "landed" itself


def test_a_refusal_is_said_once(viewer_url, browser, swarm):  # noqa: F811
    page = open_page(browser, viewer_url)
    page.get_by_role("button", name="Resume").click()
    wait_for(swarm, CommandCode.RESUME)
    line = page.get_by_text(re.compile(r"^Last reply")).first
    until(lambda: "RESUME refused" in line.inner_text(), "no reply line")
    text = line.inner_text()
    assert re.search(r"RESUME refused in phase \w+ \(allowed in HELD\)$", text), text
    assert text.count("RESUME") == 1 and text.count("refused") == 1, text


def test_info_dropdown_offers_only_the_two_patterns(viewer_url, browser):  # noqa: F811
    page = open_page(browser, viewer_url)
    page.get_by_label("Info pattern", exact=True).click()
    options = page.get_by_role("option")
    options.first.wait_for()
    assert sorted(o.strip() for o in options.all_inner_texts()) == ["P2 full", "P3 limited"]


def _uplots(page) -> list[dict]:
    """Every uPlot chart on the page: title, series strokes and the y axis' drawn labels."""
    return page.evaluate("""() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(({chart}) => ({
        title: chart.root.querySelector('.u-title')?.textContent ?? '',
        strokes: chart.series.slice(1).map(s => typeof s._stroke === 'string' ? s._stroke : null),
        labels: chart.series.slice(1).map(s => s.label),
        yvalues: (chart.axes[1]._values ?? []).map(String),
        ydistr: chart.scales.y.distr,
        xscale: [chart.scales.x.min, chart.scales.x.max],
        xdata: [chart.data[0][0], chart.data[0][chart.data[0].length - 1]],
    }))""")


def test_plots_read_well_and_colour_each_vehicle_as_the_scene(viewer_url, browser, swarm):  # noqa: F811
    page = open_page(browser, viewer_url)
    page.get_by_role("button", name="Arm all").click()
    page.get_by_role("button", name="Start scenario").click()
    wait_for(swarm, CommandCode.START)
    drawn = lambda: len(_uplots(page)) == 4 and all(len(p["yvalues"]) >= 2 for p in _uplots(page))  # noqa: E731
    until(drawn, f"plots drawn: {[(p['title'], p['yvalues']) for p in _uplots(page)]}")
    # the fixture's formation errors are ~0.05 m: readable decades, not "0 0 0 0"
    until(lambda: {"0.01", "0.1"} <= set(next(p["yvalues"] for p in _uplots(page)
                                            if p["title"].startswith("Formation error"))),
          f"formation error ticks: {[(p['title'], p['yvalues']) for p in _uplots(page)]}")
    # each chart shows its data's time span (the run started after the page opened: a new
    # whole-run window, whose first x jumped)
    span_ok = lambda: all(abs(p["xscale"][0] - p["xdata"][0]) < 1e-6  # noqa: E731
                          and abs(p["xscale"][1] - p["xdata"][1]) < 1e-6 for p in _uplots(page))
    until(span_ok, f"x ranges: {[(p['title'], p['xscale'], p['xdata']) for p in _uplots(page)]}")
    plots = {p["title"]: p for p in _uplots(page)}
    form = next(p for t, p in plots.items() if t.startswith("Formation error"))
    rotor = next(p for t, p in plots.items() if t.startswith("Highest rotor speed"))
    assert form["ydistr"] == 3  # log scale for errors
    assert rotor["ydistr"] == 1
    for p in plots.values():
        shown = [v for v in p["yvalues"] if v]
        assert len(shown) >= 2 and len(set(shown)) == len(shown), (p["title"], p["yvalues"])
    assert form["labels"] == ["#2", "#3"] and form["strokes"] == [vehicle_hex(2), vehicle_hex(3)]
    assert rotor["strokes"][:3] == [vehicle_hex(s) for s in (1, 2, 3)]
    # the current values sit beside the plots
    now = page.locator(".mavswarm-now").all_inner_texts()
    assert any(re.search(r"2\s+0\.0\d+ m", t) for t in now), now


def test_drop_lines_shadows_and_the_overview_camera(swarm, browser):  # noqa: F811
    from web.app import Viewer, ViewerConfig
    from web.camera import CameraMode

    viewer = Viewer(ViewerConfig(BusConfig(swarm="webtest", connect=(swarm.endpoint,)), port=free_tcp_port()))
    viewer.start()
    try:
        page = open_page(browser, viewer.url)
        assert page.get_by_label("Camera", exact=True).input_value() == CameraMode.OVERVIEW.value
        page.get_by_role("button", name="Arm all").click()
        page.get_by_role("button", name="Start scenario").click()
        ref = lambda: viewer.scene.reference_points()  # noqa: E731
        until(lambda: swarm.phase > 1.0 and len(ref()) >= 20, "the leader's path never grew")

        def positions():
            t = viewer._bus.latest_telemetry()
            return np.array([t[s].p_enu_m for s in sorted(t)])

        # drop lines: from each vehicle straight down to its shadow on the ground, in its colour
        drops = viewer.scene._drops
        pts, p = np.asarray(drops.points), positions()
        assert pts.shape == (3, 2, 3)
        assert np.allclose(pts[:, 0, :], p, atol=0.3)  # the vehicles moved since: within a frame
        assert np.allclose(pts[:, 1, :2], pts[:, 0, :2]) and np.allclose(pts[:, 1, 2], 0.01)
        assert [tuple(c) for c in np.asarray(drops.colors)[:, 0]] == [vehicle_rgb(s) for s in (1, 2, 3)]
        shadows = np.asarray(viewer.scene._shadows.batched_positions)
        assert np.allclose(shadows[:, 2], 0.01) and np.allclose(shadows[:, :2], pts[:, 1, :2])

        # overview: every vehicle and the whole reference path drawn so far are in view
        def in_view() -> float:
            cam = next(iter(viewer._server.get_clients().values())).camera
            axis = np.asarray(cam.look_at) - np.asarray(cam.position)
            axis /= np.linalg.norm(axis)
            half = math.atan(math.tan(cam.fov / 2) * min(1.0, cam.aspect))
            worst = 0.0
            for q in np.vstack([positions(), ref()]):
                d = q - np.asarray(cam.position)
                worst = max(worst, math.acos(np.clip(d @ axis / np.linalg.norm(d), -1, 1)) / half)
            return worst

        until(lambda: in_view() < 0.95, f"something is out of the overview: {in_view():.2f} of the half-angle")
        # the follow camera is still a choice
        page.get_by_label("Camera", exact=True).click()
        page.get_by_role("option", name=CameraMode.FOLLOW.value, exact=True).click()
        until(lambda: viewer.camera.mode is CameraMode.FOLLOW, "the camera choice did not reach the viewer")
    finally:
        viewer.stop()

