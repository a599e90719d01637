"""The service's setpoint stream: send (clipped to the vehicle's limits), remember, keep alive.

The side thread re-sends a vehicle's last setpoint once it is older than ``KEEP_ALIVE_OF_LOSS``
of the onboard offboard timeout (0.5 s of sim time: 0.125 s), so a slow solve delays a
setpoint instead of dropping the vehicle into HOLD, as PX4 users stream offboard setpoints;
a step on time (every T = 0.3 s) needs none. A re-send keeps its stamp: a timed vehicle
applies it on arrival and does not count it late. Disarmed vehicles get none. Each new
setpoint goes out ``SETPOINT_COPIES`` times back to back: one lost datagram (docs/faults.md)
then costs the vehicle nothing, where it would otherwise wait for the next re-send (lockstep)
or go without for a step. A stream that has had no new setpoint for twice the re-send age
(the first steps after OFFBOARD entry, whose u_0 goes out early; a slow step) is re-sent in
``SETPOINT_COPIES`` too: under 20 % loss three single re-sends in a row are lost often enough
(0.8 %) to trip a vehicle's offboard-loss failsafe once in a few runs.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Collection, Mapping
from typing import TYPE_CHECKING

import numpy as np

from vehicles.params import QuadParams

if TYPE_CHECKING:  # (annotations only: mavswarm simulate takes SETPOINT_COPIES without the MAVLink stack)
    from gcs.links.mavlink.link import MavlinkLink
    from gcs.links.mavlink.protocol import mav

__all__ = ["SetpointStream", "KEEP_ALIVE_OF_LOSS", "SETPOINT_COPIES"]

KEEP_ALIVE_OF_LOSS = 0.25  # re-send a setpoint this far into the vehicle's offboard timeout
SETPOINT_COPIES = 2  # datagrams per new setpoint (a vehicle takes a same-stamp copy as a re-send)


class SetpointStream:
    """Thread-safe: the control thread sends, the side thread keeps alive."""

    def __init__(self, params: QuadParams, speedup: float, offboard_timeout_sim_s: float = 0.5) -> None:
        self.params = params
        self.max_age_wall_s = KEEP_ALIVE_OF_LOSS * offboard_timeout_sim_s / max(0.1, float(speedup))
        self._lock = threading.Lock()
        self._last: dict[int, tuple[mav.MAVLink_message, float, float]] = {}  # message, last sent, new at
        self.resent = 0

    def rotors(self, link: MavlinkLink, omega_rad_s: np.ndarray, apply_at_s: float | None = None) -> None:
        p = self.params
        w = np.clip(np.asarray(omega_rad_s, dtype=float), p.omega_min_rad_s, p.omega_max_rad_s)
        with self._lock:
            self._sent(link, link.send_rotor_speeds(w, apply_at_s))

    def attitude(self, link: MavlinkLink, q_wxyz_enu_flu: np.ndarray, thrust_n: float,
                 apply_at_s: float | None = None) -> None:
        f = min(max(0.0, float(thrust_n)), self.params.thrust_max_n)
        with self._lock:
            self._sent(link, link.send_attitude(q_wxyz_enu_flu, f, apply_at_s))

    def _sent(self, link: MavlinkLink, msg: mav.MAVLink_message) -> None:
        """A new setpoint just went: its other copies, and remember it (call with the lock held)."""
        for _ in range(SETPOINT_COPIES - 1):
            link.resend(msg)
        now = time.monotonic()
        self._last[link.sysid] = (msg, now, now)

    def forget(self, sysid: int) -> None:
        with self._lock:
            self._last.pop(sysid, None)

    def keep_alive(self, links: Mapping[int, MavlinkLink], skip: Collection[int] = ()) -> int:
        """Re-send every remembered setpoint older than ``max_age_wall_s``; how many datagrams went."""
        now, n = time.monotonic(), 0
        with self._lock:
            for s, (msg, t, new_t) in list(self._last.items()):
                if now - t < self.max_age_wall_s or s in skip or s not in links:
                    continue
                for _ in range(SETPOINT_COPIES if now - new_t >= 2 * self.max_age_wall_s else 1):
                    links[s].resend(msg)  # (the values as sent: no conversion again)
                    n += 1
                self._last[s] = (msg, now, new_t)
            self.resent += n
        return n
