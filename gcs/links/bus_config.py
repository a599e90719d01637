"""How a mavswarm Zenoh session is opened: ``BusConfig`` and its ``zenoh.Config``.

Pure configuration, apart from building the ``zenoh.Config``: the embedded default and a
multi-machine swarm differ only in the values here (DESIGN.md section 4, docs/zenoh.md).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from enum import Enum
from typing import Iterable

import zenoh

from gcs.links.keys import SwarmKeys

__all__ = ["SessionMode", "BusConfig", "to_zenoh_config"]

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
    other (a peer-to-peer mesh). Another machine is only other endpoints."""

    swarm: str = "default"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: SessionMode = SessionMode.PEER
    multicast_scouting: bool = False
    gossip: bool = True

    def __post_init__(self) -> None:
        SwarmKeys(self.swarm)  # validates the name
        object.__setattr__(self, "mode", SessionMode(self.mode))
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if isinstance(eps, str) or not all(isinstance(e, str) and _ENDPOINT_RE.match(e)
                                               for e in eps):
                raise ValueError(f"{name} must be endpoints like 'tcp/127.0.0.1:7447', got {eps!r}")
            object.__setattr__(self, name, tuple(eps))
        if self.mode is SessionMode.CLIENT and (self.listen or not self.connect):
            raise ValueError("a client session listens on nothing and needs connect endpoints")
        if not (self.listen or self.connect or self.multicast_scouting):
            raise ValueError("no listen or connect endpoint and no multicast: the session "
                             "could never meet anyone")

    @classmethod
    def loopback(cls, swarm: str, listen_port: int | None,
                 connect_ports: Iterable[int] = ()) -> BusConfig:
        """Peer on ``tcp/127.0.0.1:<listen_port>`` connecting to the given local ports."""
        listen = () if listen_port is None else (f"tcp/127.0.0.1:{int(listen_port)}",)
        return cls(swarm=swarm, listen=listen,
                   connect=tuple(f"tcp/127.0.0.1:{int(p)}" for p in connect_ports))


def to_zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """The zenoh.Config for ``cfg`` (every setting written explicitly, nothing inherited)."""
    doc = {
        "mode": cfg.mode.value,
        "listen": {"endpoints": list(cfg.listen)},
        "connect": {"endpoints": list(cfg.connect)},
        "scouting": {
            "multicast": {"enabled": cfg.multicast_scouting},
            "gossip": {"enabled": cfg.gossip},
        },
    }
    return zenoh.Config.from_json5(json.dumps(doc))
