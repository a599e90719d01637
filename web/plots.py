"""The panel's live plots: leader tracking error, formation errors, rotor speeds, solve times.

Each vehicle is one line in its own colour (``web.colours``, the scene's too); errors and
solve times are on log axes, rotor speeds on a linear one with the limit drawn. The y axes'
ticks come from ``web.ticks`` (uPlot's own labels round to three decimals). A line of
current values sits above each plot (every vehicle for a small swarm; the worst, the median
and the best for a large one). The window is a choice: the whole run (since the service
last started one, or since the viewer first saw the swarm; thinned by halves to at most
``WHOLE_RUN_POINTS`` samples, so it costs the same after an hour), or the last 60 or 10 s.

Values are sampled only while they are current (``web.state.controlled``): a landed
vehicle's last error does not go on being drawn.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from enum import Enum

import numpy as np
import viser
import viser.uplot as uplot

from gcs.links.wire import Telemetry
from gcs.links.wire.status import ServicePhase, ServiceStatus
from gcs.links.zenoh.keys import Role
from web.colours import vehicle_hex
from web.state import controlled
from web.ticks import AxisTicks, StickyAxis

__all__ = ["PlotWindow", "PlotHistory", "LivePlots", "WHOLE_RUN_POINTS", "ROTOR_LIMIT_RAD_S",
           "values_html"]

ROTOR_LIMIT_RAD_S = 600.0  # Table 1's Omega_max (vehicles.params.PAPER_QUAD)
WHOLE_RUN_POINTS = 300  # about one per pixel of a plot in the panel
PANEL_WIDTH_PX = 380
LEGEND_MAX_SERIES = 10  # above this the legend is hidden; the values line names the extremes
_ERROR_FLOOR_M = 1e-4  # 0.1 mm: below this an error is drawn at the floor of its log axis
_SOLVE_FLOOR_MS = 1e-2
_LEAD_IN_S = 3.0  # a new run's whole-run window starts this long before its start


class PlotWindow(Enum):
    """How much of the past the plots show."""

    WHOLE_RUN = "whole run"
    LAST_60_S = "last 60 s"
    LAST_10_S = "last 10 s"

    @property
    def seconds(self) -> float | None:
        return {PlotWindow.LAST_60_S: 60.0, PlotWindow.LAST_10_S: 10.0}.get(self)


@dataclass(frozen=True, slots=True)
class _Spec:
    key: str
    title: str
    unit: str
    log: bool
    floor: float = _ERROR_FLOOR_M
    include: tuple[float, ...] = ()


SPECS = (
    _Spec("lead", "Leader tracking error (m, log)", "m", True),
    _Spec("form", "Formation error per follower (m, log)", "m", True),
    _Spec("rotor", f"Highest rotor speed (rad/s), limit {ROTOR_LIMIT_RAD_S:g}", "rad/s", False,
          include=(ROTOR_LIMIT_RAD_S,)),
    _Spec("solve", "Solve time per controller (ms, log)", "ms", True, floor=_SOLVE_FLOOR_MS),
)


class _Columns:
    """Samples on one shared x axis: x and, per plot key, one column per sysid."""

    def __init__(self, maxlen: int | None) -> None:
        self.maxlen = maxlen
        self.x: deque[float] = deque(maxlen=maxlen)
        self.cols: dict[str, dict[int, deque[float]]] = {}

    def clear(self) -> None:
        self.x.clear()
        self.cols.clear()

    def add(self, t_s: float, values: Mapping[str, Mapping[int, float]]) -> None:
        n = len(self.x)
        self.x.append(t_s)
        for name, per in values.items():
            table = self.cols.setdefault(name, {})
            for s, v in per.items():
                if s not in table:  # a newcomer: NaN before it appeared
                    table[s] = deque([math.nan] * n, maxlen=self.maxlen)
                table[s].append(v)
            for s, col in table.items():
                if s not in per:
                    col.append(math.nan)

    def thin(self) -> None:
        """Keep every other sample (the oldest first)."""
        self.x = deque(list(self.x)[::2], maxlen=self.maxlen)
        for table in self.cols.values():
            for s, col in table.items():
                table[s] = deque(list(col)[::2], maxlen=self.maxlen)

    def arrays(self, since_s: float = -math.inf) -> tuple[np.ndarray, dict[str, dict[int, np.ndarray]]]:
        x = np.fromiter(self.x, float, len(self.x))
        i0 = int(np.searchsorted(x, since_s)) if since_s > -math.inf else 0
        out = {k: {s: np.fromiter(c, float, len(c))[i0:] for s, c in t.items()} for k, t in self.cols.items()}
        return x[i0:], out


class PlotHistory:
    """The whole run, thinned to at most ``whole_points`` samples, and the last
    ``recent_s`` at full rate."""

    def __init__(self, sample_hz: float = 5.0, recent_s: float = 60.0,
                 whole_points: int = WHOLE_RUN_POINTS) -> None:
        if not sample_hz > 0 or not recent_s > 0 or whole_points < 4:
            raise ValueError("sample_hz and recent_s must be > 0, whole_points >= 4")
        self.whole = _Columns(None)
        self.recent = _Columns(max(2, int(math.ceil(recent_s * sample_hz))))
        self.whole_points = whole_points
        self._stride = 1
        self._count = 0

    def clear(self) -> None:
        self.whole.clear()
        self.recent.clear()
        self._stride, self._count = 1, 0

    def add(self, t_s: float, values: Mapping[str, Mapping[int, float]]) -> None:
        self.recent.add(t_s, values)
        if self._count % self._stride == 0:
            self.whole.add(t_s, values)
            if len(self.whole.x) >= self.whole_points:
                self.whole.thin()
                self._stride *= 2
        self._count += 1

    def new_run(self, t_s: float) -> None:
        """A run starts at ``t_s``: the whole-run window restarts a little before it."""
        self.whole.clear()
        self._stride, self._count = 1, 0
        x, cols = self.recent.arrays(t_s - _LEAD_IN_S)
        for i, t in enumerate(x):
            self.whole.add(float(t), {k: {s: float(c[i]) for s, c in per.items()} for k, per in cols.items()})

    def window(self, w: PlotWindow) -> tuple[np.ndarray, dict[str, dict[int, np.ndarray]]]:
        if w is PlotWindow.WHOLE_RUN:
            return self.whole.arrays()
        latest = self.recent.x[-1] if self.recent.x else 0.0
        return self.recent.arrays(latest - (w.seconds or 0.0))


def _fmt(v: float, unit: str) -> str:
    return f"{v:.3g} {unit}" if math.isfinite(v) else "-"


def _swatch(sysid: int) -> str:
    return f'<span style="color:{vehicle_hex(sysid)}">&#9632;</span>&nbsp;{sysid}'


def values_html(latest: Mapping[int, float], unit: str, *, max_listed: int = 6) -> str:
    """The current values line: every vehicle up to ``max_listed``, else the highest, the
    median and the lowest (with their vehicles)."""
    vals = {s: v for s, v in latest.items() if math.isfinite(v)}
    if not vals:
        body = "no current values"
    elif len(vals) <= max_listed:
        body = " &nbsp; ".join(f"{_swatch(s)}&nbsp;{_fmt(v, unit)}" for s, v in sorted(vals.items()))
    else:
        order = sorted(vals, key=lambda s: vals[s])
        hi, lo = order[-1], order[0]
        med = float(np.median(list(vals.values())))
        body = (f"max {_swatch(hi)}&nbsp;{_fmt(vals[hi], unit)} &nbsp; median&nbsp;{_fmt(med, unit)}"
                f" &nbsp; min {_swatch(lo)}&nbsp;{_fmt(vals[lo], unit)} &nbsp; ({len(vals)} vehicles)")
    return (f'<div class="mavswarm-now" style="font-size:0.78em;white-space:nowrap;overflow-x:auto;'
            f'padding:2px 4px">now: {body}</div>')


def _last_finite(col: np.ndarray) -> float:
    finite = col[np.isfinite(col)]
    return float(finite[-1]) if len(finite) and np.isfinite(col[-1]) else math.nan


class LivePlots:
    """The plots folder of the panel. ``observe`` samples (render thread, ~5 Hz), ``draw``
    sends what changed (a few times a second at most, less for a large swarm)."""

    def __init__(self, server: viser.ViserServer, *, sample_hz: float = 5.0) -> None:
        self._server = server
        self.history = PlotHistory(sample_hz=sample_hz)
        self._last_t_sim = -math.inf
        self._last_phase: ServicePhase | None = None
        self._axes = {sp.key: StickyAxis(log=sp.log, floor=sp.floor, include=sp.include) for sp in SPECS}
        self._plots: dict[str, viser.GuiUplotHandle] = {}
        self._plot_ids: dict[str, tuple[int, ...]] = {}
        self._values: dict[str, viser.GuiHtmlHandle] = {}
        self._last_draw_s = -math.inf
        gui = server.gui
        self.panel = gui.add_panel()  # its own window, docked left of the 3D view
        self.tab = self.panel.add_tab("Live plots")
        with self.tab:
            self.window = gui.add_dropdown("Plot window", tuple(w.value for w in PlotWindow),
                                           initial_value=PlotWindow.WHOLE_RUN.value,
                                           hint="the whole run (since the last Start), or a recent window")
            self.window.on_update(lambda _: self._invalidate())
            for sp in SPECS:
                self._values[sp.key] = gui.add_html(values_html({}, sp.unit))
        self.panel.dock_left()
        self.panel.set_width(PANEL_WIDTH_PX)
        # each plot goes just above its line of current values
        self._order = {sp.key: self._values[sp.key].order - 0.5 for sp in SPECS}

    def _invalidate(self) -> None:
        """Draw afresh at the next ``draw``: new axes, and new charts. (Viser's chart keeps
        its x range relative to the data's first and last x, which goes wrong when the first
        one jumps, as on a new run or another window: a new chart starts right.)"""
        self._last_draw_s = -math.inf
        for ax in self._axes.values():
            ax.current = None
        self._plot_ids.clear()  # every chart is made again

    def observe(self, telem: Mapping[int, Telemetry], status: ServiceStatus | None) -> None:
        """Record one sample at the swarm's newest simulated time."""
        phase = None if status is None else status.phase
        if not telem:
            return
        t = max(m.t_sim_s for m in telem.values())
        if t < self._last_t_sim - 1.0:  # the swarm restarted: a new time axis
            self.history.clear()
            self._last_t_sim = -math.inf
            self._invalidate()
        new_run = phase is ServicePhase.RUNNING and self._last_phase not in (ServicePhase.RUNNING, ServicePhase.HELD)
        if new_run and self._last_phase is not None:  # a new run (not the viewer joining one)
            self.history.new_run(t)
            self._invalidate()
        self._last_phase = phase
        if t <= self._last_t_sim:
            return
        self._last_t_sim = t
        live = {s: m for s, m in telem.items() if controlled(m, status)}
        self.history.add(t, {
            "lead": {s: m.error_m for s, m in live.items()
                     if m.role is Role.LEADER and m.error_m is not None},
            "form": {s: m.error_m for s, m in live.items()
                     if m.role is Role.FOLLOWER and m.error_m is not None},
            "rotor": {s: max(m.rotor_rad_s) for s, m in telem.items()},
            "solve": {s: 1e3 * m.solve_time_s for s, m in live.items() if m.solve_time_s is not None},
        })

    def draw(self, now_s: float, n_vehicles: int) -> bool:
        """Send the plots if due (every 0.5 s, every n/100 s for n vehicles); True if sent."""
        if now_s - self._last_draw_s < max(0.5, n_vehicles / 100.0):
            return False
        x, cols = self.history.window(PlotWindow(self.window.value))
        if len(x) < 2:
            return False
        self._last_draw_s = now_s
        for sp in SPECS:
            self._draw_one(sp, x, cols.get(sp.key, {}))
        return True

    def _draw_one(self, sp: _Spec, x: np.ndarray, table: Mapping[int, np.ndarray]) -> None:
        ids = tuple(s for s in sorted(table) if np.isfinite(table[s]).any())
        self._values[sp.key].content = values_html({s: _last_finite(table[s]) for s in ids}, sp.unit)
        # a log axis draws values below its floor (0 m, say) at the floor
        ys = [np.maximum(table[s], sp.floor) if sp.log else table[s] for s in ids]
        if sp.key == "rotor" and ids:
            ys.append(np.full(len(x), ROTOR_LIMIT_RAD_S))
        handle = self._plots.get(sp.key)
        if not ids:
            if handle is not None:
                handle.remove()
                del self._plots[sp.key]
                self._plot_ids.pop(sp.key, None)
                self._axes[sp.key].current = None
            return
        finite = np.concatenate([y[np.isfinite(y)] for y in ys])
        axis = self._axes[sp.key].update(float(finite.min()), float(finite.max()))
        data = (x, *ys)
        if handle is None or self._plot_ids.get(sp.key) != ids or axis is not None:
            # a new chart for new series or a new y axis (rare: the axis is sticky)
            if handle is not None:
                handle.remove()
            ax = self._axes[sp.key].current
            assert ax is not None
            with self.tab:
                self._plots[sp.key] = self._server.gui.add_uplot(
                    data, _series(ids, sp), title=sp.title, aspect=1.5, order=self._order[sp.key],
                    padding=(10, 16, 0, 0),  # room for the top tick's label
                    scales=_scales(ax), axes=_axes(ax),
                    legend={"show": len(ids) <= LEGEND_MAX_SERIES, "live": True})
            self._plot_ids[sp.key] = ids
            return
        handle.data = data


def _series(ids: Iterable[int], sp: _Spec) -> tuple[uplot.Series, ...]:
    out = [uplot.Series(label="t (s)")]
    out += [uplot.Series(label=f"#{s}", stroke=vehicle_hex(s), width=1.5) for s in ids]
    if sp.key == "rotor":
        out.append(uplot.Series(label="limit", stroke="#000000", dash=(6.0, 4.0), width=1))
    return tuple(out)


def _scales(ax: AxisTicks) -> dict[str, uplot.Scale]:
    y = uplot.Scale(auto=False, range=(ax.lo, ax.hi))
    if ax.log:
        y = uplot.Scale(auto=False, range=(ax.lo, ax.hi), distr=3, log=10)
    return {"x": uplot.Scale(time=False), "y": y}


def _axes(ax: AxisTicks) -> tuple[uplot.Axis, ...]:
    width = 16 + 7.5 * max(len(lb) for lb in ax.labels)
    return (uplot.Axis(), uplot.Axis(splits=ax.splits, values=ax.labels, size=max(44.0, width)))
