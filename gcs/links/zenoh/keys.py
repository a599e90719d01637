"""Every Zenoh key expression of mavswarm, built in one place (docs/zenoh.md).

A user who writes their own agent or viewer needs exactly these strings; ``docs/zenoh.md``
lists them. Nothing else in the code base formats a ``mavswarm/...`` key by hand, so a
change of layout is a change of this module only.

```
mavswarm/<swarm>/agent/<sysid>/state       neighbour state (P2 full or P3 limited), every step
mavswarm/<swarm>/agent/<sysid>/telemetry   per-vehicle telemetry for viewers
mavswarm/<swarm>/cmd                       commands: a Zenoh queryable, the reply is the ack
mavswarm/<swarm>/service/status            the service's phase, settings and formation
mavswarm/<swarm>/alive/<role>/<sysid>      liveliness tokens
```
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from gcs.links.wire.header import Role

__all__ = ["ROOT", "Role", "SwarmKeys", "parse_agent_key", "parse_alive_key"]

ROOT = "mavswarm"
MAX_ID = 255  # sysids are MAVLink's u8; 0 is the service / an anonymous viewer

_SWARM_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def _check_id(sysid: int, what: str = "sysid") -> int:
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 0 <= sysid <= MAX_ID:
        raise ValueError(f"{what} must be an integer in 0..{MAX_ID}, got {sysid!r}")
    return sysid


@dataclass(frozen=True, slots=True)
class SwarmKeys:
    """Key expressions of one swarm. ``swarm`` is one key chunk: letters, digits, ``_``, ``-``."""

    swarm: str

    def __post_init__(self) -> None:
        if not isinstance(self.swarm, str) or not _SWARM_RE.match(self.swarm):
            raise ValueError(
                f"swarm name must be 1..64 of [A-Za-z0-9_-] (one key chunk), got {self.swarm!r}")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.swarm}"

    def state(self, sysid: int) -> str:
        return f"{self.prefix}/agent/{_check_id(sysid)}/state"

    def telemetry(self, sysid: int) -> str:
        return f"{self.prefix}/agent/{_check_id(sysid)}/telemetry"

    @property
    def all_states(self) -> str:
        return f"{self.prefix}/agent/*/state"

    @property
    def all_telemetry(self) -> str:
        return f"{self.prefix}/agent/*/telemetry"

    @property
    def cmd(self) -> str:
        return f"{self.prefix}/cmd"

    @property
    def service_status(self) -> str:
        """The service's status: put on change and at 1 Hz, and answered by a queryable."""
        return f"{self.prefix}/service/status"

    def alive(self, role: Role, sysid: int) -> str:
        return f"{self.prefix}/alive/{Role(role).key_chunk}/{_check_id(sysid)}"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"


def parse_agent_key(keys: SwarmKeys, key: str) -> tuple[int, str] | None:
    """``mavswarm/<swarm>/agent/<sysid>/<topic>`` -> (sysid, topic); None if it is not one."""
    head = keys.prefix + "/agent/"
    if not key.startswith(head):
        return None
    parts = key[len(head):].split("/")
    if len(parts) != 2 or not parts[0].isdigit():
        return None
    sysid = int(parts[0])
    if sysid > MAX_ID or parts[0] != str(sysid):
        return None
    return sysid, parts[1]


def parse_alive_key(keys: SwarmKeys, key: str) -> tuple[Role, int] | None:
    """``mavswarm/<swarm>/alive/<role>/<sysid>`` -> (role, sysid); None if it is not one."""
    head = keys.prefix + "/alive/"
    if not key.startswith(head):
        return None
    parts = key[len(head):].split("/")
    if len(parts) != 2 or not parts[1].isdigit():
        return None
    try:
        role = Role[parts[0].upper()]
    except KeyError:
        return None
    if parts[0] != role.key_chunk:
        return None
    sysid = int(parts[1])
    if sysid > MAX_ID or parts[1] != str(sysid):
        return None
    return role, sysid
