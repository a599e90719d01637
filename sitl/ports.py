"""The one function that decides ports from system ids (docs/mavlink.md), and a free
TCP port for a Zenoh endpoint (demo, tests, benches; ``sitl.launcher.free_base_port`` finds
a free block of UDP ports for a swarm)."""

from __future__ import annotations

import socket

__all__ = ["DEFAULT_BASE_PORT", "vehicle_port", "MAX_SYSID", "free_tcp_port", "tcp_port_is_free"]

DEFAULT_BASE_PORT = 14540
MAX_SYSID = 250  # MAVLink system ids are 1..255; keep 251..255 for ground stations


def vehicle_port(sysid: int, base_port: int = DEFAULT_BASE_PORT) -> int:
    """UDP port the vehicle with system id ``sysid`` binds on 127.0.0.1: base + sysid."""
    if not isinstance(sysid, int) or not 1 <= sysid <= MAX_SYSID:
        raise ValueError(f"system id must be an integer in 1..{MAX_SYSID}, got {sysid!r}")
    port = base_port + sysid
    if not (base_port >= 1024 and port <= 65535):
        raise ValueError(f"base port {base_port} gives port {port}, outside 1024..65535")
    return port


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def tcp_port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    """Nothing listens on ``host:port`` now (bound as a server would, with SO_REUSEADDR)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True
