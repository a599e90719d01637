"""Seeing vehicles come up: one ground-station socket that pings vehicle ports and sees their
heartbeats (:class:`HeartbeatWatcher`), and free UDP ports for a swarm (tests, benches)."""

from __future__ import annotations

import logging
import os
import select
import socket
from collections.abc import Sequence

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common

__all__ = ["GCS_SYSID", "GCS_COMPID", "HeartbeatWatcher", "free_base_port", "port_is_free", "SwarmPortsError"]

log = logging.getLogger(__name__)

GCS_SYSID = 255
GCS_COMPID = common.MAV_COMP_ID_MISSIONPLANNER


class SwarmPortsError(RuntimeError):
    """No run of free ports was found."""


class HeartbeatWatcher:
    """One UDP socket that pings vehicle ports with a GCS heartbeat and sees theirs.

    Only datagrams whose MAVLink header says HEARTBEAT are given to pymavlink's parser
    (which checks the CRC), so the 50 Hz telemetry streams cost almost nothing here.
    """

    def __init__(self, host: str = "127.0.0.1"):
        self._host = host
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, 0))
        self._sock.setblocking(False)
        self._mav = common.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self._parsers: dict[tuple[str, int], common.MAVLink] = {}

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def ping(self, ports: Sequence[int]) -> None:
        msg = self._mav.heartbeat_encode(common.MAV_TYPE_GCS, common.MAV_AUTOPILOT_INVALID, 0, 0,
                                         common.MAV_STATE_ACTIVE)
        data = msg.pack(self._mav)
        for port in ports:
            try:
                self._sock.sendto(data, (self._host, port))
            except OSError as exc:  # e.g. ECONNREFUSED echoed from an earlier ICMP error
                log.debug("ping to port %d: %s", port, exc)

    def receive(self, timeout_s: float) -> set[int]:
        """System ids (component 1) whose heartbeat arrived within ``timeout_s``."""
        seen: set[int] = set()
        readable, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
        while readable:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            if not _is_heartbeat(data):
                continue
            parser = self._parsers.get(addr)
            if parser is None:
                parser = self._parsers[addr] = common.MAVLink(None)
                parser.robust_parsing = True
            for m in parser.parse_buffer(data) or ():
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    seen.add(m.get_srcSystem())
        return seen

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> HeartbeatWatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _is_heartbeat(data: bytes) -> bool:
    """Whether a datagram holds a HEARTBEAT frame (a host packs several frames in one)."""
    i, n = 0, len(data)
    while i < n:
        if data[i] == 0xFD and i + 10 <= n:
            if data[i + 7] == 0 and data[i + 8] == 0 and data[i + 9] == 0:
                return True
            i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elif data[i] == 0xFE and i + 6 <= n:
            if data[i + 5] == 0:
                return True
            i += 8 + data[i + 1]
        else:
            return False
    return False


def free_base_port(n_vehicles: int, host: str = "127.0.0.1") -> int:
    """A base port whose base+1..base+n are all free UDP ports right now (for tests, benches)."""
    for _ in range(200):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind((host, 0))
            base = probe.getsockname()[1] - 1
        if base >= 1024 and base + n_vehicles <= 65535 and all(
                port_is_free(base + k, host) for k in range(1, n_vehicles + 1)):
            return base
    raise SwarmPortsError(f"found no run of {n_vehicles} free UDP ports on {host}")


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True
