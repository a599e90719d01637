"""Follow the swarm with every browser's camera, without fighting the person orbiting it.

A formation flies away (Example One climbs along (1, 1, 1) at 0.2 m/s per axis; Example
Two's spiral goes 10 m out), so a camera fixed at the origin soon shows only the leader's
label at the edge of the view. While following, each frame moves every connected client's
look-at point a fraction of the way to the swarm's centroid and moves the camera by the
same vector: the user's offset from the look-at point (direction and distance, i.e. their
orbit and zoom) is kept, so orbiting and zooming work as usual while the target drifts.
The distance is fitted to the swarm only when following (re)starts for a client: when it
connects, when the checkbox is ticked again, and when the set of vehicles changes.

Runs on the render thread (``web.app``), inside ``server.atomic()``.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import viser

__all__ = ["FollowCamera", "fit_distance_m", "swarm_centroid"]

log = logging.getLogger(__name__)

MIN_DISTANCE_M = 4.0
MAX_DISTANCE_M = 300.0
_MARGIN_M = 1.0  # a drawn quadrotor, its label and its trail around each centre
_MIN_STEP_M = 0.005  # smaller moves are not sent (no websocket traffic at rest)


def swarm_centroid(p_enu_m: np.ndarray) -> np.ndarray:
    """Mean position of the vehicles, (3,) from (n, 3); n >= 1."""
    p = np.asarray(p_enu_m, float).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("swarm_centroid needs at least one position")
    return p.mean(axis=0)


def fit_distance_m(p_enu_m: np.ndarray, fov_rad: float) -> float:
    """Camera distance from the centroid at which a sphere around every vehicle fits the
    (vertical) field of view, clamped to [MIN_DISTANCE_M, MAX_DISTANCE_M]."""
    p = np.asarray(p_enu_m, float).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("fit_distance_m needs at least one position")
    if not 0.05 < fov_rad < math.pi - 0.05:
        fov_rad = math.radians(50.0)  # Viser's default, if the client reported nothing usable
    r = float(np.max(np.linalg.norm(p - p.mean(axis=0), axis=1))) + _MARGIN_M
    return float(np.clip(r / math.sin(fov_rad / 2.0), MIN_DISTANCE_M, MAX_DISTANCE_M))


class FollowCamera:
    """Moves each client's look-at point toward the swarm's centroid (first-order lag)."""

    def __init__(self, server: viser.ViserServer, *, time_constant_s: float = 0.6) -> None:
        if not time_constant_s > 0:
            raise ValueError(f"time_constant_s must be > 0, got {time_constant_s!r}")
        self._server = server
        self._tau_s = time_constant_s
        self._engaged: set[int] = set()  # client ids whose distance has been fitted
        self._n_vehicles = 0
        self.enabled = True

    def reset(self) -> None:
        """Fit every client's distance again at the next update (checkbox re-ticked)."""
        self._engaged.clear()

    def update(self, p_enu_m: np.ndarray, dt_s: float) -> None:
        """One frame: ``p_enu_m`` (n, 3) are the vehicles' positions, ``dt_s`` since the last."""
        if not self.enabled:
            self._engaged.clear()
            return
        p = np.asarray(p_enu_m, float).reshape(-1, 3)
        if len(p) == 0:
            return
        if len(p) != self._n_vehicles:
            self._n_vehicles = len(p)
            self._engaged.clear()
        centre = swarm_centroid(p)
        alpha = 1.0 - math.exp(-max(dt_s, 0.0) / self._tau_s)
        clients = self._server.get_clients()
        self._engaged &= set(clients)
        for cid, client in clients.items():
            try:
                self._follow(client, cid, p, centre, alpha)
            except ValueError as e:  # a degenerate camera a client reported: skip this frame
                log.debug("camera of client %d not moved: %s", cid, e)

    def _follow(self, client: viser.ClientHandle, cid: int, p: np.ndarray,
                centre: np.ndarray, alpha: float) -> None:
        cam = client.camera
        look, pos = np.array(cam.look_at, float), np.array(cam.position, float)
        if cid not in self._engaged:  # (re)start: aim at the swarm from the user's direction
            self._engaged.add(cid)
            rel = pos - look
            n = np.linalg.norm(rel)
            direction = rel / n if n > 1e-6 else np.array([-0.5, -0.65, 0.5]) / 0.96
            cam.position = centre + direction * fit_distance_m(p, float(cam.fov))
            cam.look_at = centre  # the position setter translated look_at: aim it
            return
        step = alpha * (centre - look)
        if np.linalg.norm(step) < _MIN_STEP_M:
            return
        cam.position = pos + step  # Viser translates look_at with the position
