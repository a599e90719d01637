"""What the viewer shows: stale values cleared, the landed phase, replies said once, the
plots' whole-run history (web.state, web.panel's pure helpers, web.plots.PlotHistory)."""

from __future__ import annotations

import math
import re

import pytest

from gcs.control.info import InfoPattern
from gcs.links.wire import Failsafe, Telemetry, WireMode
from gcs.links.wire.status import ServicePhase, make_status
from gcs.links.zenoh.keys import Role
from web.panel import INFO_CHOICES, info_label, reply_parts, status_table_html
from web.plots import PlotHistory, PlotWindow, values_html
from web.scene import _mode_text
from web.state import controlled, on_ground, phase_text, shown_failsafe


def telem(sysid=2, *, mode=WireMode.OFFBOARD, armed=True, z=2.0, fs=Failsafe.NONE) -> Telemetry:
    return Telemetry(sysid=sysid, seq=0, t_sim_s=10.0, role=Role.LEADER if sysid == 1 else Role.FOLLOWER,
                     mode=mode, armed=armed, failsafe=fs, p_enu_m=(1.0, 2.0, z), q_wxyz=(1.0, 0.0, 0.0, 0.0),
                     v_enu_m_s=(0.0, 0.0, 0.0), rotor_rad_s=(500.0, 500.0, 500.0, 500.0),
                     solve_time_s=0.0012, error_m=0.0123, target_enu_m=(1.0, 2.0, 2.0))


def status(phase: ServicePhase):
    return make_status(phase, InfoPattern.FULL, 1.0, "line", 1, {2: (1.0, 0.0, 0.0)}, [(2, 1)])


def test_figures_are_current_only_while_the_service_flies_the_vehicle():
    assert controlled(telem(), None)
    assert controlled(telem(), status(ServicePhase.RUNNING))
    for ph in (ServicePhase.FINISHED, ServicePhase.HELD, ServicePhase.LANDING, ServicePhase.IDLE):
        assert not controlled(telem(), status(ph))
    assert not controlled(telem(mode=WireMode.HOLD), None)
    assert not controlled(telem(armed=False), None)


def test_a_disarmed_vehicle_on_the_ground_shows_no_failsafe():
    landed = telem(mode=WireMode.ON_GROUND, armed=False, z=0.0, fs=Failsafe.NEIGHBOUR_STALE)
    assert on_ground(landed)
    assert shown_failsafe(landed) is Failsafe.NONE
    flying = telem(mode=WireMode.HOLD, fs=Failsafe.NEIGHBOUR_STALE)
    assert not on_ground(flying) and shown_failsafe(flying) is Failsafe.NEIGHBOUR_STALE
    # the scene's label says the same
    assert _mode_text(landed) == "2 ON_GROUND"
    assert _mode_text(flying) == "2 HOLD armed FS:NEIGHBOUR_STALE"
    assert _mode_text(telem(1)) == "1 leader"  # the usual flight: no mode on the label
    assert _mode_text(telem(2, mode=WireMode.LAND)) == "2 LAND armed"


def test_landing_reads_landed_once_every_vehicle_is_down():
    down = {1: telem(1, mode=WireMode.ON_GROUND, armed=False, z=0.0),
            2: telem(2, mode=WireMode.ON_GROUND, armed=False, z=0.0)}
    assert phase_text(status(ServicePhase.LANDING), down) == "landed"
    still = {**down, 2: telem(2, mode=WireMode.LAND, z=0.8)}
    assert phase_text(status(ServicePhase.LANDING), still) == "landing"
    assert phase_text(status(ServicePhase.FINISHED), down) == "finished"


def test_status_table_has_altitude_and_clears_stale_cells():
    live = {2: telem(2, z=1.234)}
    html = status_table_html(live, {2: 9.9}, status(ServicePhase.RUNNING), 10.0)
    assert "white-space:nowrap" in html
    cells = re.findall(r"<td[^>]*>([^<]*)</td>", html)
    assert cells[:5] == ["2", "follower", "OFFBOARD", "yes", "1.23 m"]
    assert "1.20 ms" in cells and "0.012 m" in cells
    down = {2: telem(2, mode=WireMode.ON_GROUND, armed=False, z=0.0, fs=Failsafe.NEIGHBOUR_STALE)}
    cells = re.findall(r"<td[^>]*>([^<]*)</td>", status_table_html(down, {}, status(ServicePhase.IDLE), 10.0))
    assert cells[-3:] == ["-", "-", "-"]  # solve, error, failsafe
    assert "NEIGHBOUR_STALE" not in cells


@pytest.mark.parametrize("name, ok, message, title, detail", [
    ("START", False, "START refused in phase FINISHED (allowed in ARMED, IDLE)",
     "START refused", "in phase FINISHED (allowed in ARMED, IDLE)"),
    ("DISARM", False, "DISARM refused: a vehicle is in the air (LAND first)",
     "DISARM refused", "a vehicle is in the air (LAND first)"),
    ("SET_SCENARIO", False, "SET_SCENARIO refused while RUNNING: HOLD first",
     "SET_SCENARIO refused", "while RUNNING: HOLD first"),
    ("HOLD", True, "holding every vehicle", "HOLD accepted", "holding every vehicle"),
    ("LAND", True, "", "LAND accepted", ""),
    ("SET_OFFSET", True, "SET_OFFSETTING", "SET_OFFSET accepted", "SET_OFFSETTING"),  # not a prefix
])
def test_a_reply_says_each_thing_once(name, ok, message, title, detail):
    assert reply_parts(name, ok, message) == (title, detail)


def test_the_info_dropdown_offers_only_patterns():
    assert set(INFO_CHOICES) == {"P2 full", "P3 limited"}
    assert info_label(None) in INFO_CHOICES  # not known yet: the service's default
    assert INFO_CHOICES[info_label(InfoPattern.LIMITED)] is InfoPattern.LIMITED


def test_whole_run_history_is_bounded_and_keeps_the_start():
    h = PlotHistory(sample_hz=5.0, recent_s=60.0, whole_points=40)
    for k in range(1000):
        h.add(0.2 * k, {"form": {2: float(k)}})
    x, cols = h.window(PlotWindow.WHOLE_RUN)
    assert len(x) < 40 and x[0] == 0.0 and x[-1] > 190.0  # thinned, but the whole run
    assert list(cols["form"][2]) == pytest.approx([xi / 0.2 for xi in x])
    x60, _ = h.window(PlotWindow.LAST_60_S)
    assert x60[0] >= x60[-1] - 60.0 and len(x60) == 300
    x10, _ = h.window(PlotWindow.LAST_10_S)
    assert x10[-1] - x10[0] <= 10.0


def test_a_new_run_restarts_the_whole_run_window_and_newcomers_are_padded():
    h = PlotHistory(sample_hz=5.0)
    for k in range(100):
        h.add(0.2 * k, {"form": {2: 1.0}})
    h.new_run(20.0)
    h.add(20.0, {"form": {2: 1.0, 3: 2.0}})
    x, cols = h.window(PlotWindow.WHOLE_RUN)
    assert x[0] >= 20.0 - 3.0 - 1e-9
    assert math.isnan(cols["form"][3][0]) and cols["form"][3][-1] == 2.0


def test_current_values_line():
    assert "no current values" in values_html({}, "m")
    few = values_html({2: 0.0123, 3: math.nan}, "m")
    assert "0.0123 m" in few and "&nbsp;3&nbsp;" not in few
    many = values_html({s: s / 1000 for s in range(2, 102)}, "m")
    assert "max" in many and "median" in many and "min" in many and "(100 vehicles)" in many
