"""The control panel: command buttons, formation editing, per-vehicle status, live plots.

Every GUI element is made on ``server.gui`` (not per client), so every browser tab shows
the same server-side state and a tab that reloads gets it all back. A button press sends one
``Command`` over Zenoh (``ZenohBus.send_command``); the service validates it, and its reply
(accepted, or refused with the reason) comes back as a notification to the tab that pressed
and as the "Last reply" line that all tabs see. The panel never touches a controller.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from typing import Callable

import numpy as np
import viser
import viser.uplot as uplot

from gcs.links.codec import InfoPattern, Telemetry
from gcs.links.command_codec import Command, ReplyStatus
from gcs.links.keys import Role
from gcs.links.status_codec import ServiceStatus
from gcs.links.zenoh_bus import CommandTimeout, ZenohBus

__all__ = ["ControlPanel", "ROTOR_LIMIT_RAD_S", "INFO_CHOICES", "INFO_UNKNOWN", "info_label"]

log = logging.getLogger(__name__)

ROTOR_LIMIT_RAD_S = 600.0  # Table 1's Omega_max (vehicles.params.PAPER_QUAD)
INFO_CHOICES = {"P2 full": InfoPattern.FULL, "P3 limited": InfoPattern.LIMITED}
# Shown until the swarm tells: the agents' state messages carry the pattern they fly (their
# kind, STATE_FULL or STATE_LIMITED, docs/zenoh.md); before the first run step nothing does.
INFO_UNKNOWN = "unknown (service default)"
_PALETTE = ("#e6462f", "#3278e6", "#2fb35a", "#9b59b6", "#f39c12", "#16a085", "#d35400",
            "#2c3e50", "#c0392b", "#7f8c8d")


def info_label(info: InfoPattern | None) -> str:
    """The dropdown entry for ``info`` (None: not known yet)."""
    return next((k for k, v in INFO_CHOICES.items() if v is info), INFO_UNKNOWN)


def _colour(i: int) -> str:
    return _PALETTE[i % len(_PALETTE)]


class _History:
    """Plot samples on one shared x axis (simulated time): x and one column per sysid."""

    def __init__(self, maxlen: int) -> None:
        self.x: deque[float] = deque(maxlen=maxlen)
        self.cols: dict[str, dict[int, deque[float]]] = {}
        self.maxlen = maxlen

    def clear(self) -> None:
        self.x.clear()
        self.cols.clear()

    def add(self, t_s: float, values: dict[str, dict[int, float]]) -> None:
        n = len(self.x)
        self.x.append(t_s)
        for name, per in values.items():
            table = self.cols.setdefault(name, {})
            for s, v in per.items():
                col = table.get(s)
                if col is None:  # a newcomer: NaN before it appeared
                    col = table[s] = deque([math.nan] * n, maxlen=self.maxlen)
                col.append(v)
            for s, col in table.items():
                if s not in per:
                    col.append(math.nan)


class ControlPanel:
    """Builds the GUI on ``server`` and sends commands on ``bus``."""

    def __init__(self, server: viser.ViserServer, bus: ZenohBus, *,
                 command_timeout_s: float = 2.0, history_s: float = 60.0,
                 sample_hz: float = 5.0) -> None:
        self._server, self._bus = server, bus
        self._timeout_s = command_timeout_s
        self._hist = _History(maxlen=int(history_s * sample_hz))
        self._plots: dict[str, viser.GuiUplotHandle] = {}
        self._plot_ids: dict[str, tuple[int, ...]] = {}
        self._latest: dict[int, Telemetry] = {}
        self._last_t_sim = -math.inf
        self.sent: list[tuple[Command, str]] = []  # (command, outcome) for the logs / tests
        gui = server.gui
        gui.configure_theme(control_width="large")
        self._summary = gui.add_markdown("**Service:** waiting for telemetry")
        self._reply_md = gui.add_markdown("Last reply: none yet")
        self._info_seen: InfoPattern | None = None
        self._svc_status: ServiceStatus | None = None  # the service's own word, once it spoke
        self._speedup_seen: float | None = None
        self._state_md = gui.add_markdown(self._state_text())
        with gui.add_folder("View"):
            self.follow = gui.add_checkbox("Follow swarm", initial_value=True,
                                           hint="keep every tab's camera on the swarm's centroid; "
                                                "orbit and zoom stay yours")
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
            self._info = gui.add_dropdown("Info pattern", (INFO_UNKNOWN, *INFO_CHOICES),
                                          initial_value=INFO_UNKNOWN,
                                          hint="what the agents' state messages show; choosing "
                                               "sends SET_INFO_PATTERN")
            self._info.on_update(self._on_info_chosen)
            self._speedup = gui.add_number("Speed-up", initial_value=1.0, min=0.01, max=1000.0, step=0.1)
            self._button("Apply speed-up", lambda: Command.set_speedup(float(self._speedup.value)))
        with gui.add_folder("Formation"):
            self._follower = gui.add_dropdown("Follower", ("-",), initial_value="-")
            self._follower.on_update(lambda _: self._fill_offset())
            self._off = [gui.add_number(f"Offset {a} (m)", initial_value=0.0, step=0.01)
                         for a in ("east", "north", "up")]
            self._button("Apply offset", self._offset_command)
            self.drag = gui.add_checkbox("Drag target slots", initial_value=False,
                                         hint="show a gizmo on each follower's slot; "
                                              "releasing it sends the new offset")
        with gui.add_folder("Vehicles"):
            self._status = gui.add_markdown("no telemetry yet")
        self._plots_folder = gui.add_folder("Live plots")

    # ------------------------------------------------------------ commands
    def _button(self, label: str, make: Callable[[], Command]) -> viser.GuiButtonHandle:
        b = self._server.gui.add_button(label)
        b.on_click(lambda ev: self._send(make, ev.client))
        return b

    def _scenario_command(self) -> Command:
        name = self._scenario.value.strip()
        if not name:
            raise ValueError("type a scenario name first (e.g. line or spiral)")
        return Command.set_scenario(name)

    def _on_info_chosen(self, ev) -> None:
        if ev.client is None:  # set by observe_info (the server), not chosen in a tab
            return
        choice = self._info.value
        if choice not in INFO_CHOICES:  # "unknown" is not a pattern: show what is known
            self._info.value = info_label(self._info_seen)
            return
        if not self._send(lambda: Command.set_info_pattern(INFO_CHOICES[choice]), ev.client):
            self._info.value = info_label(self._info_seen)  # refused or unanswered: undo

    def observe_info(self, info: InfoPattern | None) -> None:
        """The pattern the agents' state messages show (None: no state messages); used
        only while the service has published no status. The dropdown follows a change of
        it; a tab's own choice stands until the next change."""
        if self._svc_status is not None:
            info = self._svc_status.info
        if info is self._info_seen:
            return
        self._info_seen = info
        self._info.value = info_label(info)
        self._state_md.content = self._state_text()

    def observe_status(self, status: ServiceStatus | None) -> None:
        """The service's status (None: none heard, or its service has gone): phase, info
        pattern, scenario and speed-up shown from it; the speed-up box follows it."""
        if status is self._svc_status:
            return
        self._svc_status = status
        if status is not None:
            if status.speedup != self._speedup_seen:
                self._speedup_seen = status.speedup
                self._speedup.value = status.speedup
            if status.info is not self._info_seen:
                self._info_seen = status.info
                self._info.value = info_label(status.info)
        self._state_md.content = self._state_text()

    def _state_text(self) -> str:
        st = self._svc_status
        if st is not None:
            return (f"**Service phase:** {st.phase.name.lower()}  \n"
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
        return Command.set_offset(int(sel), tuple(float(n.value) for n in self._off))

    def _fill_offset(self) -> None:
        sel = self._follower.value
        off = self.offset_estimate(int(sel)) if sel.isdigit() else None
        if off is not None:
            for n, v in zip(self._off, off):
                n.value = round(float(v), 3)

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

    def send_offset(self, sysid: int, offset_enu_m, client) -> None:
        """Called when a slot gizmo is released."""
        for n, v in zip(self._off, offset_enu_m):
            n.value = float(v)
        self._send(lambda: Command.set_offset(sysid, offset_enu_m), client)

    def _send(self, make: Callable[[], Command], client) -> bool:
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
        self._report(cmd, f"{name} {'accepted' if ok else 'refused'}", reply.message or "",
                     client, ok=ok)
        return ok

    def _report(self, cmd: Command | None, title: str, body: str, client, *, ok: bool) -> None:
        (log.info if ok else log.warning)("%s: %s", title, body)
        if cmd is not None:
            self.sent.append((cmd, title))
        stamp = time.strftime("%H:%M:%S")
        self._reply_md.content = f"Last reply ({stamp}): **{title}** {body}"
        if client is not None:
            client.add_notification(title, body or title, auto_close_seconds=8.0,
                                    color="green" if ok else "red")

    # ------------------------------------------------------------ per frame
    def observe(self, telem: dict[int, Telemetry]) -> None:
        """Record a plot sample (render thread, at the sampling rate)."""
        self._latest = telem
        if not telem:
            return
        t = max(m.t_sim_s for m in telem.values())
        if t < self._last_t_sim - 1.0:  # the swarm restarted: a new time axis
            self._hist.clear()
        if t <= self._last_t_sim:
            return
        self._last_t_sim = t
        lead = {s: m.error_m for s, m in telem.items()
                if m.role is Role.LEADER and m.error_m is not None}
        form = {s: m.error_m for s, m in telem.items()
                if m.role is Role.FOLLOWER and m.error_m is not None}
        rotor = {s: max(m.rotor_rad_s) for s, m in telem.items()}
        solve = {s: 1e3 * m.solve_time_s for s, m in telem.items() if m.solve_time_s is not None}
        self._hist.add(t, {"lead": lead, "form": form, "rotor": rotor, "solve": solve})

    def refresh(self, telem: dict[int, Telemetry], rx_wall_s: dict[int, float],
                service_alive: bool, now_s: float) -> None:
        """Redraw the status table, the follower list and the plots (a few times a second)."""
        followers = tuple(str(s) for s in sorted(telem) if telem[s].role is Role.FOLLOWER)
        if followers and tuple(self._follower.options) != followers:
            keep = self._follower.value if self._follower.value in followers else followers[0]
            self._follower.options = followers
            self._follower.value = keep
            self._fill_offset()
        n_lead = sum(m.role is Role.LEADER for m in telem.values())
        self._summary.content = (f"**Service:** {'alive' if service_alive else 'not seen'} | "
                                 f"**vehicles:** {len(telem)} ({n_lead} leader, "
                                 f"{len(telem) - n_lead} followers)")
        rows = ["| sysid | role | mode | armed | link age | solve | error | failsafe |",
                "|---|---|---|---|---|---|---|---|"]
        for s in sorted(telem):
            m = telem[s]
            age = now_s - rx_wall_s[s] if s in rx_wall_s else math.nan
            solve = "-" if m.solve_time_s is None else f"{1e3 * m.solve_time_s:.2f} ms"
            err = "-" if m.error_m is None else f"{m.error_m:.3f} m"
            rows.append(f"| {s} | {m.role.name.lower()} | {m.mode.name} | "
                        f"{'yes' if m.armed else 'no'} | {age:.2f} s | {solve} | {err} | "
                        f"{m.failsafe.name} |")
        self._status.content = "\n".join(rows) if telem else "no telemetry yet"
        self._draw_plots()

    def _draw_plots(self) -> None:
        h = self._hist
        if len(h.x) < 2:
            return
        x = np.fromiter(h.x, float, len(h.x))
        specs = (("lead", "Leader tracking error (m)", "leader "),
                 ("form", "Formation error (m)", "follower "),
                 ("rotor", f"Max rotor speed (rad/s), limit {ROTOR_LIMIT_RAD_S:g}", "#"),
                 ("solve", "Solve time per controller (ms)", "#"))
        for key, title, prefix in specs:
            table = h.cols.get(key, {})
            ids = tuple(sorted(table))
            ys = [np.fromiter(table[s], float, len(table[s])) for s in ids]
            series = [uplot.Series(label="t_sim (s)")]
            series += [uplot.Series(label=f"{prefix}{s}", stroke=_colour(i), width=1.5)
                       for i, s in enumerate(ids)]
            if key == "rotor":
                ys.append(np.full(len(x), ROTOR_LIMIT_RAD_S))
                series.append(uplot.Series(label="limit", stroke="#000000", dash=(6.0, 4.0), width=1))
            if not ys:
                continue
            data = (x, *ys)
            handle = self._plots.get(key)
            if handle is None or self._plot_ids.get(key) != ids:
                if handle is not None:
                    handle.remove()
                with self._plots_folder:
                    self._plots[key] = self._server.gui.add_uplot(
                        data, tuple(series), title=title, aspect=1.6,
                        scales={"x": uplot.Scale(time=False)})
                self._plot_ids[key] = ids
            else:
                handle.data = data
