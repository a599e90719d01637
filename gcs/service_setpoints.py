"""The service's setpoint stream: send, remember, and keep alive.

Every setpoint the formation service sends goes through :class:`SetpointStream`, which
clips it to the vehicle's limits and remembers it with its (wall) send time. The service's
side thread calls :meth:`keep_alive` every few ms: a vehicle whose last setpoint is older
than a quarter of its onboard offboard timeout (0.5 s of SIMULATED time, so 0.125 s /
speed-up of wall time) gets it again. A slow solve on a loaded machine then only delays a
setpoint instead of dropping the vehicle into its HOLD failsafe, as PX4 users do (offboard
setpoints stream continuously; MAVSDK's offboard plugin resends at 20 Hz). A re-send keeps
its ``apply_at_s`` stamp: a timed vehicle applies it on arrival (its stamp has passed) and
does not count it late.
"""

from __future__ import annotations

import threading
import time
from typing import Collection, Mapping

import numpy as np

from gcs.links.mavlink_link import MavlinkLink
from vehicles.params import QuadParams

__all__ = ["SetpointStream"]


class SetpointStream:
    """Thread-safe: the control thread sends, the side thread keeps alive."""

    def __init__(self, params: QuadParams, speedup: float, offboard_timeout_sim_s: float = 0.5) -> None:
        self.params = params
        self.max_age_wall_s = 0.25 * offboard_timeout_sim_s / max(0.1, float(speedup))
        self._lock = threading.Lock()
        self._last: dict[int, tuple[str, tuple, float]] = {}
        self.resent = 0

    def rotors(self, link: MavlinkLink, omega_rad_s: np.ndarray, apply_at_s: float | None = None) -> None:
        p = self.params
        w = np.clip(np.asarray(omega_rad_s, dtype=float), p.omega_min_rad_s, p.omega_max_rad_s)
        with self._lock:
            link.send_rotor_speeds(w, apply_at_s)
            self._last[link.sysid] = ("rotor", (w, apply_at_s), time.monotonic())

    def attitude(self, link: MavlinkLink, q_wxyz_enu_flu: np.ndarray, thrust_n: float,
                 apply_at_s: float | None = None) -> None:
        f = min(max(0.0, float(thrust_n)), self.params.thrust_max_n)
        with self._lock:
            link.send_attitude(q_wxyz_enu_flu, f, apply_at_s)
            self._last[link.sysid] = ("att", (q_wxyz_enu_flu, f, apply_at_s), time.monotonic())

    def forget(self, sysid: int) -> None:
        with self._lock:
            self._last.pop(sysid, None)

    def keep_alive(self, links: Mapping[int, MavlinkLink], skip: Collection[int] = ()) -> int:
        """Re-send every remembered setpoint older than ``max_age_wall_s``; how many were."""
        now, n = time.monotonic(), 0
        with self._lock:
            for s, (kind, args, t) in list(self._last.items()):
                if now - t < self.max_age_wall_s or s in skip or s not in links:
                    continue
                (links[s].send_rotor_speeds if kind == "rotor" else links[s].send_attitude)(*args)
                self._last[s] = (kind, args, now)
                n += 1
            self.resent += n
        return n
