"""The formation service's status payload (kind 6) (docs/zenoh.md); the header is ``gcs.links.wire.header``.

What a viewer needs to show the service as it is, not as guessed from telemetry: its phase,
the info pattern it flies, its speed-up, its scenario's name, and the formation itself (the
leader, every follower's slot d_i relative to the leader, and the neighbour graph, which
telemetry cannot show: a follower-follower edge is invisible in positions). Body after the
17-byte header (sender sysid 0, the service):

    phase u8 | info u8 | speedup f64 | leader u8 | scenario_len u8 | n_followers u8
    | scenario (UTF-8) | n_followers x (sysid u8, d_i 3 x f64 ENU m) | n_edges u16
    | n_edges x (follower u8, neighbour u8)

The slot list and the edge list are sorted (by sysid; by (follower, neighbour)), so one
formation always encodes to the same bytes.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar

from gcs.control.info import InfoPattern
from gcs.links.wire.header import (
    MAGIC,
    VERSION,
    DecodeError,
    Header,
    Kind,
    RejectReason,
    check_header_fields,
    info_code,
    info_of_code,
)

__all__ = ["ServicePhase", "ServiceStatus", "encode_service_status", "decode_service_status",
           "STATUS_FIXED", "MAX_SCENARIO_BYTES", "MAX_EDGES", "make_status"]

STATUS_FIXED = struct.Struct("<2sBBBIdBBdBBB")  # 30 bytes, then the variable part
_SLOT = struct.Struct("<B3d")  # 25 bytes per follower
_N_EDGES = struct.Struct("<H")
_EDGE = struct.Struct("<BB")
MAX_SCENARIO_BYTES = 64
MAX_EDGES = 65535


class ServicePhase(IntEnum):
    """The service's phase on the wire (``gcs.service.commands.Phase``, same names)."""

    IDLE = 1  # connected, disarmed on the ground
    ARMED = 2  # armed, no scenario running
    RUNNING = 3  # the scenario runs
    HELD = 4  # paused, every vehicle in HOLD
    FINISHED = 5  # the scenario ran for its duration
    LANDING = 6  # LAND sent to every vehicle


def _sysid(v: object, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
        raise ValueError(f"{what} must be a sysid in 1..255, got {v!r}")
    return v


@dataclass(frozen=True, slots=True)
class ServiceStatus:
    """The service's phase, settings and formation. ``slots_enu_m``: follower -> d_i
    (p_i = p_leader + d_i, ENU metres); ``edges``: (follower, neighbour) pairs, the
    neighbour being the leader or another follower. Both are stored sorted, as tuples."""

    KIND: ClassVar[Kind] = Kind.SERVICE_STATUS
    phase: ServicePhase
    info: InfoPattern
    speedup: float
    scenario: str
    leader: int
    slots_enu_m: tuple[tuple[int, tuple[float, float, float]], ...]
    edges: tuple[tuple[int, int], ...]
    sysid: int = 0  # the service
    seq: int = 0
    t_sim_s: float = 0.0

    def __post_init__(self) -> None:
        check_header_fields(self.sysid, self.seq, self.t_sim_s)
        try:
            object.__setattr__(self, "phase", ServicePhase(self.phase))
        except ValueError:
            raise ValueError(f"unknown service phase {self.phase!r}") from None
        try:
            object.__setattr__(self, "info", InfoPattern(self.info))
        except ValueError:
            raise ValueError(f"unknown info pattern {self.info!r}") from None
        s = self.speedup
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s) or s <= 0:
            raise ValueError(f"speedup must be a finite number > 0, got {s!r}")
        object.__setattr__(self, "speedup", float(s))
        if not isinstance(self.scenario, str) or len(self.scenario.encode("utf-8")) > MAX_SCENARIO_BYTES:
            raise ValueError(f"scenario must be a str of at most {MAX_SCENARIO_BYTES} UTF-8 bytes, "
                             f"got {self.scenario!r}")
        leader = _sysid(self.leader, "leader")
        raw = self.slots_enu_m.items() if isinstance(self.slots_enu_m, Mapping) else self.slots_enu_m
        slots: dict[int, tuple[float, float, float]] = {}
        for item in raw:
            f, d = item
            _sysid(f, "follower")
            if f == leader or f in slots:
                raise ValueError(f"follower {f} is the leader or listed twice")
            d = tuple(float(v) for v in d)
            if len(d) != 3 or not all(math.isfinite(v) for v in d):
                raise ValueError(f"slot d_{f} must be 3 finite numbers, got {item[1]!r}")
            slots[f] = d
        if len(slots) > 254:
            raise ValueError(f"at most 254 followers, got {len(slots)}")
        edges = set()
        for e in self.edges:
            f, n = e
            if f not in slots:
                raise ValueError(f"edge {e!r}: {f!r} is not a follower")
            if (n != leader and n not in slots) or n == f:
                raise ValueError(f"edge {e!r}: neighbour {n!r} is not the leader or another follower")
            if (f, n) in edges:
                raise ValueError(f"edge {e!r} listed twice")
            edges.add((f, n))
        if len(edges) > MAX_EDGES:
            raise ValueError(f"at most {MAX_EDGES} edges, got {len(edges)}")
        lonely = sorted(set(slots) - {f for f, _ in edges})
        if lonely:
            raise ValueError(f"followers {lonely} have no neighbour")
        object.__setattr__(self, "slots_enu_m", tuple(sorted(slots.items())))
        object.__setattr__(self, "edges", tuple(sorted(edges)))

    @property
    def followers(self) -> tuple[int, ...]:
        return tuple(f for f, _ in self.slots_enu_m)

    def slot(self, follower: int) -> tuple[float, float, float]:
        """d_i of ``follower`` (KeyError if it is not one)."""
        return dict(self.slots_enu_m)[follower]

    def neighbours(self, follower: int) -> tuple[int, ...]:
        return tuple(n for f, n in self.edges if f == follower)


def make_status(phase: ServicePhase, info: InfoPattern, speedup: float, scenario: str, leader: int,
                slots_enu_m: Mapping[int, Sequence[float]], edges: Iterable[tuple[int, int]],
                *, t_sim_s: float = 0.0) -> ServiceStatus:
    """Keyword-free convenience: a ServiceStatus from a slot mapping and any edge iterable."""
    slots = tuple((f, (float(d[0]), float(d[1]), float(d[2]))) for f, d in slots_enu_m.items())
    return ServiceStatus(phase, info, speedup, scenario, leader, slots,
                         tuple(edges), t_sim_s=t_sim_s)


def encode_service_status(msg: ServiceStatus, *, seq: int | None = None) -> bytes:
    """30 + len(scenario) + 25 n_followers + 2 + 2 n_edges bytes; ``seq`` overrides msg.seq."""
    if seq is None:
        seq = msg.seq
    elif isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= 0xFFFFFFFF:
        raise ValueError(f"seq must be an integer in 0..2**32-1, got {seq!r}")
    text = msg.scenario.encode("utf-8")
    parts = [STATUS_FIXED.pack(MAGIC, VERSION, Kind.SERVICE_STATUS, msg.sysid, seq, msg.t_sim_s,
                               msg.phase, info_code(msg.info), msg.speedup, msg.leader, len(text),
                               len(msg.slots_enu_m)), text]
    parts += [_SLOT.pack(f, *d) for f, d in msg.slots_enu_m]
    parts.append(_N_EDGES.pack(len(msg.edges)))
    parts += [_EDGE.pack(f, n) for f, n in msg.edges]
    return b"".join(parts)


def decode_service_status(buf: bytes, h: Header) -> ServiceStatus:
    if len(buf) < STATUS_FIXED.size:
        raise DecodeError(RejectReason.BAD_LENGTH, f"SERVICE_STATUS shorter than {STATUS_FIXED.size} bytes")
    phase, info, speedup, leader, n_text, n_f = STATUS_FIXED.unpack_from(buf)[6:]
    if n_text > MAX_SCENARIO_BYTES:
        raise DecodeError(RejectReason.BAD_FIELD, f"SERVICE_STATUS scenario_len {n_text} > {MAX_SCENARIO_BYTES}")
    at_edges = STATUS_FIXED.size + n_text + _SLOT.size * n_f
    if len(buf) < at_edges + _N_EDGES.size:
        raise DecodeError(RejectReason.BAD_LENGTH,
                          f"SERVICE_STATUS with {n_f} followers is at least {at_edges + 2} bytes, got {len(buf)}")
    (n_e,) = _N_EDGES.unpack_from(buf, at_edges)
    want = at_edges + _N_EDGES.size + _EDGE.size * n_e
    if len(buf) != want:
        raise DecodeError(RejectReason.BAD_LENGTH,
                          f"SERVICE_STATUS with {n_f} followers, {n_e} edges is {want} bytes, got {len(buf)}")
    slots = [_SLOT.unpack_from(buf, STATUS_FIXED.size + n_text + _SLOT.size * k) for k in range(n_f)]
    if not math.isfinite(speedup) or not all(math.isfinite(v) for s in slots for v in s[1:]):
        raise DecodeError(RejectReason.NON_FINITE, "SERVICE_STATUS has a non-finite float")
    e0 = at_edges + _N_EDGES.size
    edges = tuple(_EDGE.unpack_from(buf, e0 + _EDGE.size * k) for k in range(n_e))
    try:
        scenario = buf[STATUS_FIXED.size:STATUS_FIXED.size + n_text].decode("utf-8")
        return ServiceStatus(ServicePhase(phase), info_of_code(info), speedup, scenario, leader,
                             tuple((s[0], s[1:]) for s in slots), edges,
                             sysid=h.sysid, seq=h.seq, t_sim_s=h.t_sim_s)
    except (ValueError, UnicodeDecodeError) as e:
        raise DecodeError(RejectReason.BAD_FIELD, f"SERVICE_STATUS: {e}") from None
