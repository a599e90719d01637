"""Where the formation service reaches each vehicle: ``host:port`` per system id.

By default vehicle s is on 127.0.0.1, UDP base + s (:func:`sitl.ports.vehicle_port`). For a
swarm spread over machines (docs/across-machines.md) either

- a host per range of system ids, ``--vehicle-host 1-50=10.0.0.2`` (the port stays base + s), or
- a swarm file, TOML, one entry per vehicle::

      [vehicles]
      1 = "10.0.0.2:14541"
      2 = "10.0.0.3:14542"

overrides the default, the file last. Addresses are IPv4 literals (no name look-ups).
"""

from __future__ import annotations

import ipaddress
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from sitl.ports import MAX_SYSID, vehicle_port

__all__ = ["VehicleAddress", "HostRange", "parse_host_range", "load_swarm_file", "vehicle_addresses"]

LOOPBACK = "127.0.0.1"


def _ipv4(text: str, where: str) -> str:
    try:
        return str(ipaddress.IPv4Address(text.strip()))
    except ValueError:
        raise ValueError(f"{where}: {text.strip()!r} is not an IPv4 address") from None


@dataclass(frozen=True)
class VehicleAddress:
    """One vehicle's MAVLink endpoint."""

    host: str
    port: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "host", _ipv4(self.host, "vehicle address"))
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise ValueError(f"vehicle port must be in 1..65535, got {self.port!r}")


@dataclass(frozen=True)
class HostRange:
    """System ids ``first..last`` are on ``host``."""

    first: int
    last: int
    host: str


def parse_host_range(text: str) -> HostRange:
    """``FIRST-LAST=ADDR`` or ``SYSID=ADDR``, e.g. ``1-50=10.0.0.2``."""
    ids, sep, host = text.partition("=")
    if not sep:
        raise ValueError(f"--vehicle-host {text!r}: expected FIRST-LAST=ADDR (e.g. 1-50=10.0.0.2)")
    lo, dash, hi = ids.partition("-")
    try:
        first, last = int(lo), int(hi if dash else lo)
    except ValueError:
        raise ValueError(f"--vehicle-host {text!r}: bad system id range {ids!r}") from None
    if not 1 <= first <= last <= MAX_SYSID:
        raise ValueError(f"--vehicle-host {text!r}: the range must lie in 1..{MAX_SYSID}, first <= last")
    return HostRange(first, last, _ipv4(host, f"--vehicle-host {text!r}"))


def load_swarm_file(path: str | Path) -> dict[int, VehicleAddress]:
    """A swarm file's ``[vehicles]`` table: sysid -> address."""
    where = f"swarm file {path}"
    try:
        with open(path, "rb") as f:
            table = tomllib.load(f)
    except OSError as e:
        raise ValueError(f"{where}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{where}: not TOML: {e}") from None
    vehicles = table.get("vehicles")
    if not isinstance(vehicles, dict) or not vehicles:
        raise ValueError(f"{where}: needs a [vehicles] table of SYSID = \"HOST:PORT\"")
    out: dict[int, VehicleAddress] = {}
    for key, value in vehicles.items():
        try:
            sysid = int(key)
        except ValueError:
            raise ValueError(f"{where}: {key!r} is not a system id") from None
        if not 1 <= sysid <= MAX_SYSID:
            raise ValueError(f"{where}: system id {sysid} outside 1..{MAX_SYSID}")
        host, sep, port = str(value).rpartition(":")
        if not isinstance(value, str) or not sep or not port.isdigit():
            raise ValueError(f"{where}: vehicle {sysid}: expected \"HOST:PORT\", got {value!r}")
        out[sysid] = VehicleAddress(_ipv4(host, f"{where}: vehicle {sysid}"), int(port))
    return out


def vehicle_addresses(sysids: Iterable[int], base_port: int, ranges: Iterable[HostRange] = (),
                      swarm_file: Mapping[int, VehicleAddress] | None = None) -> dict[int, VehicleAddress]:
    """Every vehicle's address: loopback at base + sysid, then the ranges' hosts, then the file."""
    out = {s: VehicleAddress(LOOPBACK, vehicle_port(s, base_port)) for s in sysids}
    for r in ranges:
        for s in out:
            if r.first <= s <= r.last:
                out[s] = VehicleAddress(r.host, out[s].port)
    for s, addr in (swarm_file or {}).items():
        if s in out:
            out[s] = addr
    return out
