"""How a mavswarm Zenoh session is opened: ``BusConfig`` and its ``zenoh.Config``.

Pure configuration, apart from building the ``zenoh.Config``: the embedded default and a
multi-machine swarm differ only in the values here (docs/zenoh.md). With ``security`` the
session speaks mutual TLS with the swarm's certificates and filters by access control
(``security``); without it the bus is open to anyone who reaches its endpoints.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum
from typing import Any

import zenoh

from gcs.links.zenoh.keys import SwarmKeys
from gcs.links.zenoh.security import BusSecurity, access_control, tls_settings

__all__ = ["SessionMode", "BusConfig", "BusSecurity", "to_zenoh_config", "zenoh_config_document"]

_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


class SessionMode(Enum):
    PEER = "peer"
    CLIENT = "client"
    ROUTER = "router"


@dataclass(frozen=True, slots=True)
class BusConfig:
    """How to open the session. The embedded default is a peer with explicit loopback TCP
    endpoints and multicast scouting off (multicast does not work on loopback here); gossip
    stays on so that peers which connect to one listener learn of, and connect to, each
    other (a peer-to-peer mesh). Another machine is only other endpoints.

    ``security``: the session's credentials; then every ``tcp/`` endpoint is carried as
    ``tls/`` on the same port (TLS runs over TCP) and other protocols are refused.
    ``connect_timeout_s``: how long ``open`` waits for the connect endpoints (None: until
    they answer, Zenoh's peer default); after it the session keeps trying in the background.
    """

    swarm: str = "default"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: SessionMode = SessionMode.PEER
    multicast_scouting: bool = False
    gossip: bool = True
    security: BusSecurity | None = None
    connect_timeout_s: float | None = None

    def __post_init__(self) -> None:
        SwarmKeys(self.swarm)  # validates the name
        object.__setattr__(self, "mode", SessionMode(self.mode))
        if self.security is not None and not isinstance(self.security, BusSecurity):
            raise ValueError(f"security must be a BusSecurity or None, got {type(self.security).__name__}")
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if isinstance(eps, str) or not all(isinstance(e, str) and _ENDPOINT_RE.match(e)
                                               for e in eps):
                raise ValueError(f"{name} must be endpoints like 'tcp/127.0.0.1:7447', got {eps!r}")
            if self.security is not None:
                eps = tuple(_over_tls(e) for e in eps)
            object.__setattr__(self, name, tuple(eps))
        t = self.connect_timeout_s
        if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not t >= 0):
            raise ValueError(f"connect_timeout_s must be None or a number >= 0, got {t!r}")
        if self.mode is SessionMode.CLIENT and (self.listen or not self.connect):
            raise ValueError("a client session listens on nothing and needs connect endpoints")
        if not (self.listen or self.connect or self.multicast_scouting):
            raise ValueError("no listen or connect endpoint and no multicast: the session "
                             "could never meet anyone")

    @classmethod
    def loopback(cls, swarm: str, listen_port: int | None, connect_ports: Iterable[int] = (), *,
                 security: BusSecurity | None = None, connect_timeout_s: float | None = None) -> BusConfig:
        """Peer on ``tcp/127.0.0.1:<listen_port>`` connecting to the given local ports."""
        listen = () if listen_port is None else (f"tcp/127.0.0.1:{int(listen_port)}",)
        return cls(swarm=swarm, listen=listen, connect=tuple(f"tcp/127.0.0.1:{int(p)}" for p in connect_ports),
                   security=security, connect_timeout_s=connect_timeout_s)


def _over_tls(endpoint: str) -> str:
    proto, _, rest = endpoint.partition("/")
    if proto in ("tcp", "tls"):
        return f"tls/{rest}"
    raise ValueError(f"endpoint {endpoint!r}: an authenticated bus runs over TLS, so endpoints are tcp/ or "
                     "tls/ (run open with --no-bus-auth for other protocols)")


def zenoh_config_document(cfg: BusConfig) -> dict[str, Any]:
    """The Zenoh configuration of ``cfg`` as a JSON-ready dict (docs/zenoh.md shows one)."""
    doc: dict[str, Any] = {
        "mode": cfg.mode.value,
        "listen": {"endpoints": list(cfg.listen)},
        "connect": {"endpoints": list(cfg.connect)},
        "scouting": {
            "multicast": {"enabled": cfg.multicast_scouting},
            "gossip": {"enabled": cfg.gossip},
        },
    }
    if cfg.connect_timeout_s is not None:
        doc["connect"]["timeout_ms"] = int(round(cfg.connect_timeout_s * 1000.0))
        doc["connect"]["exit_on_failure"] = False
    if cfg.security is not None:
        doc["transport"] = {"link": {"tls": tls_settings(cfg.security)}}
        doc["access_control"] = access_control(SwarmKeys(cfg.swarm))
    return doc


def to_zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """The zenoh.Config for ``cfg`` (every setting written explicitly, nothing inherited)."""
    return zenoh.Config.from_json5(json.dumps(zenoh_config_document(cfg)))
