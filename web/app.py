"""``mavswarm view``: the browser viewer and control panel, fed from Zenoh only.

Threads, and why: Zenoh delivers telemetry on its own threads, and those callbacks only
store (the bus keeps the latest message per sysid; ours stamps its wall-clock arrival).
One render thread wakes at ``rate_hz``, takes a snapshot and draws it inside
``server.atomic()`` (one batch of websocket messages per frame), moving every tab's camera
as the panel's Camera choice says (``web.camera``). Viser runs GUI callbacks on
its thread pool, where commands are sent and their replies awaited. So a slow or stalled
browser delays only the render thread, never a Zenoh callback and never a controller,
which lives in another process and publishes whatever the viewer does.

What the service is doing comes from its status (``mavswarm/<swarm>/service/status``,
docs/zenoh.md): phase, info pattern, scenario, speed-up and the formation, whose edges the
scene draws. Before any status has come (or after its service left) the viewer falls back
to what telemetry and the state messages show.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from gcs.control.info import InfoPattern
from gcs.links.wire import StateFull, Telemetry
from gcs.links.zenoh.bus import ZenohBus
from gcs.links.zenoh.config import BusConfig
from gcs.links.zenoh.keys import Role
from web.camera import CameraMode, SceneCamera
from web.panel import ControlPanel
from web.scene import SwarmScene

__all__ = ["Viewer", "ViewerConfig", "ViewerStats"]

log = logging.getLogger(__name__)

VIEWER_NODE_ID = 0  # viewers send anonymously (docs/zenoh.md: 0 = an anonymous viewer)


@dataclass(frozen=True, slots=True)
class ViewerConfig:
    """Where the viewer joins the swarm and where it serves; checked when built."""

    bus: BusConfig
    port: int = 8080  # HTTP port; 0 picks a free one
    host: str = "127.0.0.1"
    rate_hz: float = 25.0  # render frames per second
    command_timeout_s: float = 2.0  # how long a command waits for the service's reply
    trail_points: int = 120  # positions kept per vehicle trail

    def __post_init__(self) -> None:
        if not isinstance(self.bus, BusConfig):
            raise ValueError(f"bus must be a BusConfig, got {type(self.bus).__name__}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"port must be an integer in 0..65535, got {self.port!r}")
        if not isinstance(self.host, str) or not self.host:
            raise ValueError(f"host must be a non-empty string, got {self.host!r}")
        if not 1.0 <= self.rate_hz <= 120.0:
            raise ValueError(f"rate_hz must be in 1..120, got {self.rate_hz!r}")
        if not self.command_timeout_s > 0:
            raise ValueError(f"command_timeout_s must be > 0, got {self.command_timeout_s!r}")
        if isinstance(self.trail_points, bool) or not isinstance(self.trail_points, int) \
                or self.trail_points < 2:
            raise ValueError(f"trail_points must be an integer >= 2, got {self.trail_points!r}")


@dataclass(frozen=True, slots=True)
class ViewerStats:
    """What the render thread has done since start (for the benchmark and the logs)."""

    frames: int  # render-loop iterations that drew
    fresh_frames: int  # frames that carried at least one new telemetry message
    elapsed_s: float
    vehicles: int
    telemetry_rx: int  # telemetry messages accepted by the callback

    @property
    def frame_hz(self) -> float:
        return self.frames / self.elapsed_s if self.elapsed_s > 0 else 0.0

    @property
    def fresh_hz(self) -> float:
        return self.fresh_frames / self.elapsed_s if self.elapsed_s > 0 else 0.0


class Viewer:
    """A Viser server that shows one swarm and sends its commands.

    ``Viewer(ViewerConfig(bus_config, port=8080)).start()`` returns the URL; ``stop()``
    undoes everything.
    ``mavswarm demo`` can start it in-process (it opens its own Zenoh session, so it sees
    exactly what a viewer in another process would) or run ``mavswarm view`` as a subprocess.
    """

    def __init__(self, config: ViewerConfig) -> None:
        if not isinstance(config, ViewerConfig):
            raise ValueError(f"config must be a ViewerConfig, got {type(config).__name__}")
        self.config = config
        self.bus_config, self.host, self._port = config.bus, config.host, config.port
        self.rate_hz = config.rate_hz
        self._bus: ZenohBus | None = None
        self._server: viser.ViserServer | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._rx_wall_s: dict[int, float] = {}
        self._rx_count = 0
        self._frames = self._fresh = 0
        self._t0 = 0.0
        self.scene: SwarmScene | None = None
        self.panel: ControlPanel | None = None
        self.camera: SceneCamera | None = None

    # ------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Open the Zenoh session and the web server, start drawing; returns the URL."""
        if self._server is not None:
            return self.url
        self._bus = ZenohBus(self.bus_config, node_id=VIEWER_NODE_ID).open()
        try:
            self._bus.subscribe_telemetry(self._on_telemetry)
            self._bus.subscribe_states(None)  # the info pattern flown, while no status came
            self._bus.subscribe_service_status()  # phase, info, scenario, speed-up, formation
            self._bus.watch_alive()
            self._server = viser.ViserServer(host=self.host, port=self._port,
                                             label="mavswarm", verbose=False)
            self.panel = ControlPanel(self._server, self._bus,
                                      command_timeout_s=self.config.command_timeout_s)
            self.scene = SwarmScene(self._server, trail_points=self.config.trail_points,
                                    on_slot_dropped=self.panel.send_offset)
            self.camera = SceneCamera(self._server)
        except BaseException:
            self.stop()
            raise
        self._stop.clear()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._render_loop, name="viewer-render", daemon=True)
        self._thread.start()
        log.info("viewer at %s (swarm %r)", self.url, self.bus_config.swarm)
        return self.url

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._server is not None:
            self._server.stop()
            self._server = None
        if self._bus is not None:
            self._bus.close()
            self._bus = None

    def __enter__(self) -> Viewer:
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    @property
    def port(self) -> int:
        return self._server.get_port() if self._server is not None else self._port

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}"

    def stats(self) -> ViewerStats:
        return ViewerStats(self._frames, self._fresh, time.monotonic() - self._t0,
                           len(self._rx_wall_s), self._rx_count)

    # ------------------------------------------------------------ threads
    def _on_telemetry(self, msg: Telemetry) -> None:
        """Zenoh thread: stamp and return (the bus has already stored the message)."""
        self._rx_wall_s[msg.sysid] = time.monotonic()
        self._rx_count += 1

    def info_flown(self) -> InfoPattern | None:
        """The pattern of the newest state message on the bus (P2 agents publish STATE_FULL,
        P3 agents STATE_LIMITED); None when no agent has published one yet. An agent's
        entry is forgotten when its liveliness token goes (``watch_alive``)."""
        if self._bus is None:
            return None
        states = self._bus.latest_states()
        if not states:
            return None
        newest = max(states.values(), key=lambda m: m.t_sim_s)
        return InfoPattern.FULL if isinstance(newest, StateFull) else InfoPattern.LIMITED

    def _render_loop(self) -> None:
        bus, server = self._bus, self._server
        scene, panel, camera = self.scene, self.panel, self.camera
        assert bus is not None and server is not None
        assert scene is not None and panel is not None and camera is not None
        period = 1.0 / self.rate_hz
        slow_every = max(1, round(self.rate_hz / 5.0))  # trails, labels, plot samples: 5 Hz
        panel_every = max(1, round(self.rate_hz / 2.0))  # table and plots: 2 Hz (plots: less, if large)
        last_seq: dict[int, int] = {}
        next_t = last_t = time.monotonic()
        k = 0
        while not self._stop.is_set():
            try:
                telem = bus.latest_telemetry()
                fresh = any(last_seq.get(s) != m.seq for s, m in telem.items())
                last_seq = {s: m.seq for s, m in telem.items()}
                slow = k % slow_every == 0
                scene.drag_enabled = bool(panel.drag.value)
                camera.mode = CameraMode(panel.camera.value)
                now = time.monotonic()
                dt, last_t = now - last_t, now
                status = bus.latest_service_status()
                with server.atomic():
                    scene.update(telem, slow=slow, status=status, fresh=fresh)
                    if telem:
                        camera.update(np.array([m.p_enu_m for m in telem.values()]),
                                      scene.reference_points(), dt)
                    if k % panel_every == 0:
                        panel.observe_status(status)
                        panel.observe_info(self.info_flown())
                    if slow:
                        panel.observe(telem)
                    if k % panel_every == 0:
                        alive = any(r is Role.SERVICE for r, _ in bus.alive())
                        panel.refresh(telem, dict(self._rx_wall_s), alive, time.monotonic())
                self._frames += 1
                self._fresh += fresh
            except Exception:  # keep drawing: one bad frame must not end the viewer
                log.exception("render frame failed")
            k += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (a slow machine): do not try to catch up
                next_t = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)
