"""A passive witness of a swarm: every vehicle pushes its telemetry here (``--out``), and this
records, on the vehicles' own clock, each vehicle's mode, armed state, failsafe, landing and
touch-down speed. It sends nothing, so it feeds no failsafe and commands nothing.

``mavswarm demo`` uses it to tell what a killed service left behind (the vehicles holding,
then landing, on their own failsafes: docs/faults.md), and the tests use it to see what the
vehicles did. Only HEARTBEAT, LOCAL_POSITION_NED and EXTENDED_SYS_STATE are decoded.
"""

from __future__ import annotations

import collections
import logging
import os
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav

from gcs.links.mavlink.peek import split_frames
from gcs.links.mavlink.telemetry import FlightMode, mode_from_custom_mode

__all__ = ["VehicleSeen", "VehicleMonitor"]

log = logging.getLogger(__name__)

_WANTED = {mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
           mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE}
_FLYING_ABOVE_M = 0.3  # a vehicle above this has flown; its next ground contact is a touch-down
_GROUND_BELOW_M = 0.02
_TOUCHDOWN_WINDOW_S = 0.5  # the touch-down speed: the fastest descent over this long before contact


@dataclass
class VehicleSeen:
    """What the monitor knows of one vehicle (times are the vehicle's simulated seconds)."""

    sysid: int
    t_sim_s: float = -1.0
    mode: FlightMode | None = None
    armed: bool = False
    critical: bool = False  # MAV_STATE_CRITICAL: a failsafe is active
    landed_state: int = 0
    z_m: float = 0.0
    vz_m_s: float = 0.0
    flown: bool = False
    touchdown_t_s: float | None = None
    touchdown_speed_m_s: float | None = None
    changes: list[tuple[float, str]] = field(default_factory=list)  # (t_sim, "HOLD armed critical")
    _recent: collections.deque[tuple[float, float]] = field(default_factory=lambda: collections.deque(maxlen=64))

    def first(self, pred: Callable[[str], bool], after_s: float = -1.0) -> float | None:
        """The sim time of the first change after ``after_s`` whose text satisfies ``pred``."""
        return next((t for t, what in self.changes if t > after_s and pred(what)), None)


class VehicleMonitor:
    """One UDP socket on loopback; give its :attr:`address` to the vehicles as ``--out``."""

    def __init__(self, host: str = "127.0.0.1") -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, 0))
        self._sock.setblocking(False)
        self._parsers: dict[int, mav.MAVLink] = {}
        self._lock = threading.Lock()
        self._seen: dict[int, VehicleSeen] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vehicle-monitor", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._sock.getsockname()
        return str(host), int(port)

    def seen(self, sysid: int) -> VehicleSeen | None:
        with self._lock:
            v = self._seen.get(sysid)
            return None if v is None else VehicleSeen(**{k: getattr(v, k) for k in (
                "sysid", "t_sim_s", "mode", "armed", "critical", "landed_state", "z_m", "vz_m_s", "flown",
                "touchdown_t_s", "touchdown_speed_m_s")}, changes=list(v.changes))

    def all(self) -> dict[int, VehicleSeen]:
        with self._lock:
            ids = sorted(self._seen)
        return {s: v for s in ids if (v := self.seen(s)) is not None}

    def wait(self, pred: Callable[[dict[int, VehicleSeen]], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred(self.all()):
                return True
            time.sleep(0.05)
        return pred(self.all())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._sock.close()

    def __enter__(self) -> VehicleMonitor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            r, _, _ = select.select([self._sock], [], [], 0.2)
            if not r:
                continue
            while True:
                try:
                    data, _addr = self._sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    continue
                for f in split_frames(data) or ():
                    if f.msgid in _WANTED:
                        self._take(f.sysid, data[f.start:f.end])

    def _take(self, sysid: int, packet: bytes) -> None:
        parser = self._parsers.get(sysid)
        if parser is None:
            parser = self._parsers[sysid] = mav.MAVLink(None)
            parser.robust_parsing = True
        for m in parser.parse_buffer(packet) or ():
            if m.get_type() == "BAD_DATA":
                continue
            with self._lock:
                v = self._seen.setdefault(sysid, VehicleSeen(sysid))
                self._update(v, m)

    @staticmethod
    def _update(v: VehicleSeen, m: mav.MAVLink_message) -> None:
        name = m.get_type()
        if name == "LOCAL_POSITION_NED":
            v.t_sim_s = m.time_boot_ms / 1000.0
            v.z_m, v.vz_m_s = -float(m.z), -float(m.vz)
            v._recent.append((v.t_sim_s, v.vz_m_s))
            if v.z_m > _FLYING_ABOVE_M:
                v.flown, v.touchdown_t_s, v.touchdown_speed_m_s = True, None, None
            elif v.flown and v.touchdown_t_s is None and v.z_m < _GROUND_BELOW_M:
                v.touchdown_t_s = v.t_sim_s
                v.touchdown_speed_m_s = max((-vz for t, vz in v._recent if v.t_sim_s - t <= _TOUCHDOWN_WINDOW_S),
                                            default=0.0)
                v.changes.append((v.t_sim_s, f"touch-down at {v.touchdown_speed_m_s:.2f} m/s"))
        elif name == "HEARTBEAT" and m.type != mav.MAV_TYPE_GCS:
            mode = mode_from_custom_mode(m.custom_mode)
            armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            critical = m.system_status == mav.MAV_STATE_CRITICAL
            if (mode, armed, critical) != (v.mode, v.armed, v.critical) or not v.changes:
                v.mode, v.armed, v.critical = mode, armed, critical
                v.changes.append((v.t_sim_s, f"{mode.name if mode else 'UNKNOWN'} "
                                             f"{'armed' if armed else 'disarmed'}{' critical' if critical else ''}"))
        elif name == "EXTENDED_SYS_STATE":
            v.landed_state = int(m.landed_state)
