"""The control panel: command buttons, formation editing, per-vehicle status, live plots.

Every GUI element is made on ``server.gui`` (not per client), so every browser tab shows
the same server-side state and a tab that reloads gets it all back. A button press sends one
``Command`` over Zenoh (``ZenohBus.send_command``); the service validates it, and its reply
(accepted, or refused with the reason) comes back as a notification to the tab that pressed
and as the "Last reply" line that all tabs see. The panel never touches a controller.
"""

from __future__ import annotations

import functools
import html
import logging
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import viser

from gcs.control.info import InfoPattern
from gcs.links.wire import Telemetry
from gcs.links.wire.command import Command, ReplyStatus
from gcs.links.wire.status import ServiceStatus
from gcs.links.zenoh.bus import CommandTimeout, ZenohBus
from gcs.links.zenoh.keys import Role
from web.camera import CameraMode
from web.colours import vehicle_hex
from web.plots import LivePlots
from web.state import controlled, phase_text, shown_failsafe

__all__ = ["ControlPanel", "INFO_CHOICES", "info_label", "reply_parts", "status_table_html"]

log = logging.getLogger(__name__)

# `handle.value = ...` lines carry `type: ignore[misc]`: viser's `value` setter takes more
# types than its getter returns, and mypy reads that property as read-only.

INFO_CHOICES = {"P2 full": InfoPattern.FULL, "P3 limited": InfoPattern.LIMITED}
_DEFAULT_INFO = "P2 full"  # the service's default, shown until the swarm tells
_TABLE_SCROLL_ROWS = 12
MAIN_PANEL_WIDTH_PX = 450  # a longer table scrolls inside the panel


def info_label(info: InfoPattern | None) -> str:
    """The dropdown entry for ``info`` (None, not known yet: the service's default)."""
    return next((k for k, v in INFO_CHOICES.items() if v is info), _DEFAULT_INFO)


def reply_parts(name: str, ok: bool, message: str) -> tuple[str, str]:
    """(title, detail) of a reply to command ``name``: "START refused" and the service's
    message without the words the title already says (its messages often start with them:
    "START refused in phase FINISHED ..." gives "in phase FINISHED ...")."""
    title = f"{name} {'accepted' if ok else 'refused'}"
    detail = message.strip()
    for prefix in (title, name):  # as the service writes them: upper-case code names
        rest = detail[len(prefix):]
        if detail.startswith(prefix) and not (rest[:1].isalnum() or rest[:1] == "_"):
            detail = rest.lstrip(" :,-")
            break
    return title, detail


def _cell(text: str, style: str = "") -> str:
    return f'<td style="padding:1px 3px;{style}">{html.escape(text)}</td>'


def status_table_html(telem: Mapping[int, Telemetry], rx_wall_s: Mapping[int, float],
                      status: ServiceStatus | None, now_s: float) -> str:
    """One row per vehicle: role, mode, armed, altitude, link age ("link"), solve time, error and
    failsafe. Solve time and error only while current (``web.state.controlled``); cells
    never wrap (the table scrolls sideways instead)."""
    heads = ("sysid", "role", "mode", "armed", "alt", "link", "solve", "error", "failsafe")
    rows = []
    for s in sorted(telem):
        m = telem[s]
        live = controlled(m, status)
        age = now_s - rx_wall_s[s] if s in rx_wall_s else math.nan
        solve = f"{1e3 * m.solve_time_s:.2f} ms" if live and m.solve_time_s is not None else "-"
        err = f"{m.error_m:.3f} m" if live and m.error_m is not None else "-"
        fs = shown_failsafe(m)
        rows.append("<tr>" + _cell(str(s), f"border-left:5px solid {vehicle_hex(s)}") + "".join(
            _cell(c) for c in (m.role.name.lower(), m.mode.name, "yes" if m.armed else "no",
                               f"{m.p_enu_m[2]:.2f} m", f"{age:.2f} s", solve, err,
                               "-" if fs.value == 0 else fs.name)) + "</tr>")
    scroll = "max-height:22em;overflow-y:auto;" if len(rows) > _TABLE_SCROLL_ROWS else ""
    head = "".join(f'<th style="padding:1px 3px;text-align:left">{h}</th>' for h in heads)
    return (f'<div style="overflow-x:auto;{scroll}"><table class="mavswarm-status" '
            f'style="white-space:nowrap;border-collapse:collapse;font-size:0.74em">'
            f"<thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table></div>")


class ControlPanel:
    """Builds the GUI on ``server`` and sends commands on ``bus``."""

    def __init__(self, server: viser.ViserServer, bus: ZenohBus, *,
                 command_timeout_s: float = 2.0, sample_hz: float = 5.0) -> None:
        self._server, self._bus = server, bus
        self._timeout_s = command_timeout_s
        self._latest: Mapping[int, Telemetry] = {}
        self.sent: list[tuple[Command, str]] = []  # (command, outcome) for the logs / tests
        gui = server.gui
        gui.configure_theme(control_width="large")
        gui.main_panel.dock_right()  # beside the 3D view, not over it (the camera frames what shows)
        gui.main_panel.set_width(MAIN_PANEL_WIDTH_PX)
        self._summary = gui.add_markdown("**Service:** waiting for telemetry")
        self._reply_md = gui.add_markdown("Last reply: none yet")
        self._info_seen: InfoPattern | None = None
        self._svc_status: ServiceStatus | None = None  # the service's own word, once it spoke
        self._speedup_seen: float | None = None
        self._state_shown = self._state_text()
        self._state_md = gui.add_markdown(self._state_shown)
        with gui.add_folder("View"):
            self.camera = gui.add_dropdown(
                "Camera", tuple(m.value for m in CameraMode), initial_value=CameraMode.OVERVIEW.value,
                hint="overview: the whole formation and the reference path; follow swarm: close "
                     "on its centroid (orbit and zoom stay yours); free: yours alone")
        with gui.add_folder("Commands"):
            self._button("Arm all", Command.arm_all)
            self._alt = gui.add_number("Take-off altitude (m)", initial_value=2.0, min=0.1, max=100.0, step=0.1)
            self._button("Take off", lambda: Command.takeoff(float(self._alt.value)))
            # The box is for SET_SCENARIO: the scenario flown is shown above, from the
            # service's status (mavswarm demo/formation --scenario decides it).
            self._scenario = gui.add_text("Scenario", initial_value="")
            self._button("Set scenario", self._scenario_command)
            self._button("Start scenario", Command.start)
            self._button("Pause (hold)", Command.hold)
            self._button("Resume", Command.resume)
            self._button("Land all", Command.land)
            self._button("Disarm", Command.disarm)
            self._info = gui.add_dropdown("Info pattern", tuple(INFO_CHOICES), initial_value=_DEFAULT_INFO,
                                          hint="the pattern flown (the service's status, else the "
                                               "agents' state messages); choosing sends SET_INFO_PATTERN")
            self._info.on_update(self._on_info_chosen)
            self._speedup = gui.add_number("Speed-up", initial_value=1.0, min=0.01, max=1000.0, step=0.1)
            self._button("Apply speed-up", lambda: Command.set_speedup(float(self._speedup.value)))
        with gui.add_folder("Formation"):
            self._follower = gui.add_dropdown("Follower", ("-",), initial_value="-")
            self._follower.on_update(lambda _: self._fill_offset())
            # One vector input, not three numbers: Viser's client sends every edit and click
            # through one 50 ms throttle that holds only the newest pending message, so an
            # edit followed inside the window by another element's message is never sent
            # (three number inputs typed in quick succession lost the middle one). Every edit
            # of the vector carries all three components: the last one sent is what it shows.
            self._off = gui.add_vector3("Offset (m)", initial_value=(0.0, 0.0, 0.0), step=0.01,
                                        hint="d_i: east, north, up (metres)")
            self._button("Apply offset", self._offset_command)
            self.drag = gui.add_checkbox("Drag target slots", initial_value=False,
                                         hint="show a gizmo on each follower's slot; "
                                              "releasing it sends the new offset")
        with gui.add_folder("Vehicles"):
            self._status = gui.add_html("no telemetry yet")
        self.plots = LivePlots(server, sample_hz=sample_hz)

    # ------------------------------------------------------------ commands
    def _button(self, label: str, make: Callable[[], Command]) -> viser.GuiButtonHandle:
        b = self._server.gui.add_button(label)
        b.on_click(functools.partial(self._press, make))
        return b

    def _press(self, make: Callable[[], Command], ev: Any) -> None:
        self._send(make, ev.client)

    def _scenario_command(self) -> Command:
        name = self._scenario.value.strip()
        if not name:
            raise ValueError("type a scenario name first (e.g. line or spiral)")
        return Command.set_scenario(name)

    def _on_info_chosen(self, ev: Any) -> None:
        if ev.client is None:  # set by observe_info (the server), not chosen in a tab
            return
        choice = self._info.value
        if not self._send(lambda: Command.set_info_pattern(INFO_CHOICES[choice]), ev.client):
            self._info.value = info_label(self._info_seen)  # type: ignore[misc]  # refused or unanswered: undo

    def observe_info(self, info: InfoPattern | None) -> None:
        """The pattern the agents' state messages show (None: no state messages); used
        only while the service has published no status. The dropdown follows a change of
        it; a tab's own choice stands until the next change."""
        if self._svc_status is not None:
            info = self._svc_status.info
        if info is self._info_seen:
            return
        self._info_seen = info
        self._info.value = info_label(info)  # type: ignore[misc]

    def observe_status(self, status: ServiceStatus | None) -> None:
        """The service's status (None: none heard, or its service has gone): phase, info
        pattern, scenario and speed-up shown from it; the speed-up box follows it."""
        if status is self._svc_status:
            return
        self._svc_status = status
        if status is not None:
            if status.speedup != self._speedup_seen:
                self._speedup_seen = status.speedup
                self._speedup.value = status.speedup  # type: ignore[misc]
            if status.info is not self._info_seen:
                self._info_seen = status.info
                self._info.value = info_label(status.info)  # type: ignore[misc]

    def _state_text(self) -> str:
        st = self._svc_status
        if st is not None:
            return (f"**Service phase:** {phase_text(st, self._latest)}  \n"
                    f"**Info pattern flown:** {info_label(st.info)} (from the service)  \n"
                    f"**Scenario:** {st.scenario or '(unnamed)'}  \n"
                    f"**Speed-up:** {st.speedup:g}x")
        flown = ("unknown: no state messages yet (the service's default until a run step)"
                 if self._info_seen is None else
                 f"{info_label(self._info_seen)} (from the agents' state messages)")
        return f"**Info pattern flown:** {flown}  \n**Scenario:** not published by the service"

    def _offset_command(self) -> Command:
        sel = self._follower.value
        if not sel.isdigit():
            raise ValueError("choose a follower first")
        e, n, u = (float(v) for v in self._off.value)
        return Command.set_offset(int(sel), (e, n, u))

    def _fill_offset(self) -> None:
        sel = self._follower.value
        off = self.offset_estimate(int(sel)) if sel.isdigit() else None
        if off is not None:
            e, n, u = (round(float(v), 3) for v in off)
            self._off.value = (e, n, u)  # type: ignore[misc]

    def offset_estimate(self, sysid: int) -> np.ndarray | None:
        """d_i: the service's (its status), else as telemetry shows it: the follower's
        slot minus the leader's position."""
        st = self._svc_status
        if st is not None and sysid in st.followers:
            return np.array(st.slot(sysid))
        f = self._latest.get(sysid)
        leader = next((t for t in self._latest.values() if t.role is Role.LEADER), None)
        if f is None or leader is None or f.target_enu_m is None:
            return None
        return np.subtract(f.target_enu_m, leader.p_enu_m)

    def send_offset(self, sysid: int, offset_enu_m: tuple[float, float, float], client: Any) -> None:
        """Called when a slot gizmo is released."""
        e, n, u = (float(v) for v in offset_enu_m)
        self._off.value = (e, n, u)  # type: ignore[misc]
        self._send(lambda: Command.set_offset(sysid, offset_enu_m), client)

    def _send(self, make: Callable[[], Command], client: Any) -> bool:
        """Build, send, and report; True if the service accepted. Runs on Viser's thread
        pool, never on a Zenoh thread."""
        try:
            cmd = make()
        except ValueError as e:  # a bad value typed in the panel: never sent
            self._report(None, "Not sent", str(e), client, ok=False)
            return False
        name = cmd.code.name
        try:
            reply = self._bus.send_command(cmd, timeout_s=self._timeout_s)
        except CommandTimeout:
            self._report(cmd, f"{name}: no answer", "no formation service answered "
                         f"within {self._timeout_s:g} s", client, ok=False)
            return False
        ok = reply.status is ReplyStatus.ACCEPTED
        title, detail = reply_parts(name, ok, reply.message or "")
        self._report(cmd, title, detail, client, ok=ok)
        return ok

    def _report(self, cmd: Command | None, title: str, body: str, client: Any, *, ok: bool) -> None:
        (log.info if ok else log.warning)("%s: %s", title, body)
        if cmd is not None:
            self.sent.append((cmd, title))
        stamp = time.strftime("%H:%M:%S")
        self._reply_md.content = f"Last reply ({stamp}): **{title}**" + (f" {body}" if body else "")
        if client is not None:
            client.add_notification(title, body or title, auto_close_seconds=8.0,
                                    color="green" if ok else "red")

    # ------------------------------------------------------------ per frame
    def observe(self, telem: Mapping[int, Telemetry]) -> None:
        """Record a plot sample (render thread, at the sampling rate)."""
        self._latest = telem
        self.plots.observe(telem, self._svc_status)

    def refresh(self, telem: Mapping[int, Telemetry], rx_wall_s: Mapping[int, float],
                service_alive: bool, now_s: float) -> None:
        """Redraw the status table, the follower list and the plots (a few times a second)."""
        self._latest = telem
        followers = tuple(str(s) for s in sorted(telem) if telem[s].role is Role.FOLLOWER)
        if followers and tuple(self._follower.options) != followers:
            # Viser keeps the chosen follower if it is still listed (what the user typed for
            # it stays), else chooses the first, whose on_update fills in its offset
            self._follower.options = followers
        n_lead = sum(m.role is Role.LEADER for m in telem.values())
        self._summary.content = (f"**Service:** {'alive' if service_alive else 'not seen'} | "
                                 f"**vehicles:** {len(telem)} ({n_lead} leader, "
                                 f"{len(telem) - n_lead} followers)")
        self._status.content = status_table_html(telem, rx_wall_s, self._svc_status, now_s) \
            if telem else "no telemetry yet"
        text = self._state_text()
        if text != self._state_shown:
            self._state_shown = self._state_md.content = text
        self.plots.draw(now_s, len(telem))
