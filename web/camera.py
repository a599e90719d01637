"""Every browser's camera: an overview of the whole flight, or following the swarm, or free.

- **Overview** (the default) frames the formation *and* the leader's reference path drawn
  so far: the look-at point drifts to the centre of their bounding box and the camera is
  never closer than the distance that shows all of it (``framing``). A person may orbit
  (the direction is theirs) or zoom out, not in: that is what Follow and Free are for.
- **Follow swarm** keeps looking at the swarm's centroid from close up: each frame the
  look-at point moves part of the way there and the camera moves by the same vector, so
  the person's orbit and zoom (the camera's offset from the look-at point) stay theirs.
- **Free** leaves the camera where the person puts it.

Each mode fits the distance when it starts for a client (it connects, the mode is chosen
again, the set of vehicles changes, or the page's field of view or aspect changes, as when
its panels dock). Runs on the render thread (``web.app``), inside
``server.atomic()``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from enum import Enum

import numpy as np
import viser

__all__ = ["CameraMode", "SceneCamera", "fit_distance_m", "swarm_centroid", "framing"]

log = logging.getLogger(__name__)

MIN_DISTANCE_M = 4.0
MAX_DISTANCE_M = 600.0
_MARGIN_M = 1.0  # a drawn quadrotor, its label and its trail around each centre
_MIN_STEP_M = 0.005  # smaller moves are not sent (no websocket traffic at rest)
_GROW = 1.05  # overview: back off in steps of at least 5 %
_ADOPT_S = 1.0  # overview: a page's camera this long away from the command was moved by a person
_OVERVIEW_DIR = np.array([-0.4, -0.75, 0.65])  # from south-south-west, 40 degrees above
_OVERVIEW_DIR = _OVERVIEW_DIR / np.linalg.norm(_OVERVIEW_DIR)


class CameraMode(Enum):
    OVERVIEW = "overview"
    FOLLOW = "follow swarm"
    FREE = "free"


def swarm_centroid(p_enu_m: np.ndarray) -> np.ndarray:
    """Mean position of the vehicles, (3,) from (n, 3); n >= 1."""
    p = np.asarray(p_enu_m, float).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("swarm_centroid needs at least one position")
    return p.mean(axis=0)


def _half_angle(fov_rad: float, aspect: float = 1.0) -> float:
    """Half the narrower field of view: the vertical ``fov_rad``, or the horizontal one of
    a canvas narrower than tall (``aspect`` = width / height)."""
    if not 0.05 < fov_rad < math.pi - 0.05:
        fov_rad = math.radians(50.0)  # Viser's default, if the client reported nothing usable
    t = math.tan(fov_rad / 2.0)
    if math.isfinite(aspect) and 0.05 < aspect < 1.0:
        t *= aspect
    return math.atan(t)


def fit_distance_m(p_enu_m: np.ndarray, fov_rad: float, centre: np.ndarray | None = None,
                   aspect: float = 1.0) -> float:
    """Camera distance from ``centre`` (default: the centroid) at which a sphere around
    every point fits the field of view (vertical ``fov_rad``; the horizontal one if the
    canvas is narrower than tall), clamped to [MIN_DISTANCE_M, MAX_DISTANCE_M]."""
    p = np.asarray(p_enu_m, float).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("fit_distance_m needs at least one position")
    c = p.mean(axis=0) if centre is None else np.asarray(centre, float)
    r = float(np.max(np.linalg.norm(p - c, axis=1))) + _MARGIN_M
    return float(np.clip(r / math.sin(_half_angle(fov_rad, aspect)), MIN_DISTANCE_M, MAX_DISTANCE_M))


def framing(points_enu_m: np.ndarray, fov_rad: float, aspect: float = 1.0,
            direction: np.ndarray | None = None, fill: float = 0.85) -> tuple[np.ndarray, float]:
    """(centre, distance) that frame every point from ``direction`` (unit, look-at point to
    camera; default the overview's): the centre of their bounding box (grown by the
    margin), and the least distance at which its eight corners fill at most ``fill`` of
    the view's half-width and half-height (``fov_rad`` vertical, ``aspect`` width/height),
    clamped to [MIN_DISTANCE_M, MAX_DISTANCE_M]."""
    p = np.asarray(points_enu_m, float).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("framing needs at least one point")
    lo, hi = p.min(axis=0) - _MARGIN_M / 2, p.max(axis=0) + _MARGIN_M / 2
    centre = (lo + hi) / 2.0
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    d_hat = _OVERVIEW_DIR if direction is None else np.asarray(direction, float) / np.linalg.norm(direction)
    fwd = -d_hat
    right = np.cross(fwd, (0.0, 0.0, 1.0))
    right = right / np.linalg.norm(right) if np.linalg.norm(right) > 1e-6 else np.array([1.0, 0.0, 0.0])
    up = np.cross(right, fwd)
    if not 0.05 < fov_rad < math.pi - 0.05:
        fov_rad = math.radians(50.0)
    tan_v = math.tan(fov_rad / 2.0) * fill
    tan_h = tan_v * (aspect if math.isfinite(aspect) and aspect > 0.05 else 1.0)

    def fits(d: float) -> bool:
        rel = corners - (centre + d_hat * d)
        depth = rel @ fwd
        return bool(np.all(depth > 0.1) and np.all(np.abs(rel @ right) <= tan_h * depth)
                    and np.all(np.abs(rel @ up) <= tan_v * depth))

    a, b = MIN_DISTANCE_M, MAX_DISTANCE_M
    if fits(a):
        return centre, a
    for _ in range(40):  # bisection: farther always fits better
        mid = (a + b) / 2.0
        a, b = (a, mid) if fits(mid) else (mid, b)
    return centre, b


@dataclass
class _Aim:
    """The overview's last command to one page: look-at point, distance, fit distance."""

    look: np.ndarray
    dist: float
    fit: float
    t_s: float
    away_since: float | None = None  # when the page's camera left the command (the person's)


class SceneCamera:
    """Moves each client's camera per ``mode`` (first-order lag of ``time_constant_s``)."""

    def __init__(self, server: viser.ViserServer, *, time_constant_s: float = 0.6,
                 mode: CameraMode = CameraMode.OVERVIEW) -> None:
        if not time_constant_s > 0:
            raise ValueError(f"time_constant_s must be > 0, got {time_constant_s!r}")
        self._server = server
        self._tau_s = time_constant_s
        self._engaged: dict[int, float] = {}  # client id -> the fit distance last applied
        self._lens: dict[int, tuple[float, float]] = {}  # client id -> (fov, aspect) at the fit
        self._aims: dict[int, _Aim] = {}  # overview: client id -> its last command
        self._n_vehicles = 0
        self._mode = mode

    @property
    def mode(self) -> CameraMode:
        return self._mode

    @mode.setter
    def mode(self, mode: CameraMode) -> None:
        if mode is not self._mode:
            self._mode = mode
            self._engaged.clear()  # the new mode fits every client afresh

    def reset(self) -> None:
        """Fit every client again at the next update."""
        self._engaged.clear()

    def update(self, vehicles_enu_m: np.ndarray, context_enu_m: np.ndarray | None, dt_s: float) -> None:
        """One frame: ``vehicles_enu_m`` (n, 3) the vehicles' positions, ``context_enu_m``
        (m, 3) what the overview frames as well (the reference path; the vehicles' shadows
        always), ``dt_s`` since the last."""
        if self._mode is CameraMode.FREE:
            self._engaged.clear()
            return
        p = np.asarray(vehicles_enu_m, float).reshape(-1, 3)
        if len(p) == 0:
            return
        if len(p) != self._n_vehicles:
            self._n_vehicles = len(p)
            self._engaged.clear()
        frame = p
        if self._mode is CameraMode.OVERVIEW:  # the vehicles, their shadows, the path
            ground = p * (1.0, 1.0, 0.0)
            extra = [] if context_enu_m is None else [np.asarray(context_enu_m, float).reshape(-1, 3)]
            frame = np.vstack([p, ground, *extra])
        alpha = 1.0 - math.exp(-max(dt_s, 0.0) / self._tau_s)
        clients = self._server.get_clients()
        for cid in set(self._engaged) - set(clients):
            del self._engaged[cid]
            self._aims.pop(cid, None)
        for cid, client in clients.items():
            lens = (float(client.camera.fov), float(client.camera.aspect))
            old = self._lens.get(cid)
            if old is None or not np.allclose(lens, old, rtol=0.02):
                self._lens[cid] = lens  # the page's layout or lens changed (docked panels): fit again
                self._engaged.pop(cid, None)
            try:
                if self._mode is CameraMode.OVERVIEW:
                    self._overview(client, cid, frame, alpha)
                else:
                    self._follow(client, cid, p, alpha)
            except ValueError as e:  # a degenerate camera a client reported: skip this frame
                log.debug("camera of client %d not moved: %s", cid, e)

    def _follow(self, client: viser.ClientHandle, cid: int, p: np.ndarray, alpha: float) -> None:
        cam = client.camera
        centre = swarm_centroid(p)
        look, pos = np.array(cam.look_at, float), np.array(cam.position, float)
        if cid not in self._engaged:  # (re)start: aim at the swarm from the user's direction
            rel = pos - look
            n = np.linalg.norm(rel)
            direction = rel / n if n > 1e-6 else _OVERVIEW_DIR
            d = fit_distance_m(p, float(cam.fov), aspect=float(cam.aspect))
            self._engaged[cid] = d
            cam.position = centre + direction * d
            cam.look_at = centre  # the position setter translated look_at: aim it
            return
        step = alpha * (centre - look)
        if np.linalg.norm(step) < _MIN_STEP_M:
            return
        cam.position = pos + step  # Viser translates look_at with the position

    def _overview(self, client: viser.ClientHandle, cid: int, frame: np.ndarray, alpha: float) -> None:
        """Commands are computed from what was last commanded (``_Aim``), not from what the
        page reports: the page glides to each command, so its reports lag, and chasing them
        would fall short frame after frame. The person's own orbit, pan or zoom is taken
        over once the page has stayed away from the command for ``_ADOPT_S``."""
        cam = client.camera
        now = time.monotonic()
        look, pos = np.array(cam.look_at, float), np.array(cam.position, float)
        rel = pos - look
        rep_dist = float(np.linalg.norm(rel))
        direction = rel / rep_dist if rep_dist > 1e-6 else _OVERVIEW_DIR
        aim = self._aims.get(cid)
        if cid not in self._engaged or aim is None:  # (re)start: from the south and above, fitted
            centre, d_fit = framing(frame, float(cam.fov), float(cam.aspect))
            self._engaged[cid] = d_fit
            self._aims[cid] = _Aim(centre, d_fit, d_fit, now)
            self._command(cam, centre, _OVERVIEW_DIR, d_fit)
            return
        off = max(abs(rep_dist - aim.dist), float(np.linalg.norm(look - aim.look))) > 0.1 * aim.dist
        if not off:
            aim.away_since = None
        elif aim.away_since is None:
            aim.away_since = now
        elif now - aim.away_since > _ADOPT_S:  # the person moved the camera: theirs now
            aim.look, aim.dist, aim.away_since = look, rep_dist, None
        centre, d_fit = framing(frame, float(cam.fov), float(cam.aspect), direction)
        aim.fit = self._engaged[cid] = d_fit
        dist = max(aim.dist, d_fit)  # never closer than what shows everything
        if dist > aim.dist and dist < aim.dist * _GROW:
            dist = aim.dist * _GROW  # back off in steps, not a little every frame
        new_look = aim.look + alpha * (centre - aim.look)
        if np.linalg.norm(new_look - aim.look) < max(_MIN_STEP_M, 0.002 * dist) and dist == aim.dist:
            return
        aim.look, aim.dist = new_look, dist
        self._command(cam, new_look, direction, dist)

    @staticmethod
    def _command(cam: viser.CameraHandle, look: np.ndarray, direction: np.ndarray, dist: float) -> None:
        cam.position = look + direction * dist
        cam.look_at = look  # the position setter translated look_at: aim it
