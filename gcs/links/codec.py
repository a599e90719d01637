"""Binary payloads on the Zenoh bus: a versioned, little-endian layout (docs/zenoh.md).

Why binary and not JSON: neighbour state goes out every control step for up to ~20 agents,
and the point of Problem P3 over P2 is bytes saved, so the size on the wire must be the
size of the numbers. Every message starts with the same 17-byte header

    offset size  field
    0      2     magic  b"MS"
    2      1     layout version (VERSION = 1)
    3      1     kind (Kind)
    4      1     sender sysid (u8; 0 = the service or an anonymous viewer)
    5      4     seq (u32, per sender and key, +1 per message)
    9      8     t_sim_s (f64, simulated time of the vehicles' shared epoch)

and a body fixed by the kind. A receiver that cannot decode a payload raises DecodeError
with a RejectReason (the bus counts them per key) and never hands it on.

Encoders take plain numbers (and check them: bad input is a ValueError, nothing is sent);
decoders use one precompiled struct.Struct per kind and numpy.frombuffer for float blocks.
Decoded float arrays are read-only views over the received bytes.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar, NamedTuple

import numpy as np

from gcs.links.keys import Role

__all__ = [
    "MAGIC", "VERSION", "HEADER", "Kind", "RejectReason", "DecodeError", "InfoPattern",
    "WireMode", "Failsafe", "StateLimited", "StateFull", "Telemetry", "MAX_HORIZON",
    "encode_state_limited", "encode_state_full", "encode_telemetry", "decode",
    "decode_header", "Header", "message_size",
]

MAGIC = b"MS"
VERSION = 1
MAX_HORIZON = 1000
HEADER = struct.Struct("<2sBBBId")  # 17 bytes
_F64 = np.dtype("<f8")


class Kind(IntEnum):
    """Message kind, byte 3 of the header."""

    STATE_LIMITED = 1  # P3: x_tr(k-1) and u_tr*(k-1)
    STATE_FULL = 2  # P2: x_tr(k-1) and the whole plan U_tr*(k-1)
    TELEMETRY = 3
    COMMAND = 4
    COMMAND_REPLY = 5
    SERVICE_STATUS = 6  # the service's phase, settings and formation (status_codec)


class RejectReason(IntEnum):
    BAD_MAGIC = 1
    BAD_VERSION = 2
    BAD_KIND = 3  # unknown kind, or a kind that does not belong on this key
    BAD_LENGTH = 4
    NON_FINITE = 5
    SYSID_MISMATCH = 6  # header sender differs from the sysid in the key
    BAD_FIELD = 7  # a field out of its range (enum value, flag, unit quaternion, ...)


class DecodeError(ValueError):
    """A payload that cannot be decoded; ``reason`` says which check failed."""

    def __init__(self, reason: RejectReason, message: str) -> None:
        super().__init__(f"{reason.name}: {message}")
        self.reason = reason


class InfoPattern(IntEnum):
    """What neighbours share: FULL is the paper's Problem P2, LIMITED is P3."""

    FULL = 1
    LIMITED = 2


class WireMode(IntEnum):
    """Flight mode as reported in telemetry (the wire's own, stable numbering)."""

    UNKNOWN = 0
    ON_GROUND = 1
    TAKEOFF = 2
    HOLD = 3
    OFFBOARD = 4
    LAND = 5


class Failsafe(IntEnum):
    NONE = 0
    SETPOINT_TIMEOUT = 1  # onboard hold (DESIGN.md section 3)
    LINK_LOST = 2  # onboard land
    NEIGHBOUR_STALE = 3  # the service stopped trusting a neighbour's state
    OTHER = 255


class Header(NamedTuple):
    """The decoded header (a NamedTuple: it is built for every message received)."""

    kind: Kind
    sysid: int
    seq: int
    t_sim_s: float


def _check_header_fields(sysid: int, seq: int, t_sim_s: float) -> None:
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 0 <= sysid <= 255:
        raise ValueError(f"sysid must be an integer in 0..255, got {sysid!r}")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= 0xFFFFFFFF:
        raise ValueError(f"seq must be an integer in 0..2**32-1, got {seq!r}")
    if not isinstance(t_sim_s, (int, float)) or not math.isfinite(t_sim_s):
        raise ValueError(f"t_sim_s must be a finite number, got {t_sim_s!r}")


def _floats(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(value, dtype=_F64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite, got {a!r}")
    return a


_COUNT_STRUCTS: dict[int, struct.Struct] = {}


def _all_finite(buf: bytes, offset: int, count: int) -> bool:
    """Finite check on raw little-endian f64s; for a few dozen floats struct + math beats
    a numpy call several times over."""
    s = _COUNT_STRUCTS.get(count)
    if s is None:
        s = _COUNT_STRUCTS[count] = struct.Struct(f"<{count}d")
    return all(map(math.isfinite, s.unpack_from(buf, offset)))


def _float_bytes(name: str, value: object, shape: tuple[int, ...]) -> bytes:
    """Little-endian f64 bytes of ``value`` after checking its shape and finiteness."""
    a = np.asarray(value, dtype=_F64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    b = a.tobytes()
    if not _all_finite(b, 0, a.size):
        raise ValueError(f"{name} must be finite, got {a!r}")
    return b


def _frozen(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """A read-only float64 copy, so a frozen message cannot change under its reader."""
    a = np.array(_floats(name, value, shape), dtype=_F64)
    a.flags.writeable = False
    return a


def _trusted(cls, **fields):
    """Build a frozen message without re-running the checks decode has just done."""
    obj = object.__new__(cls)
    for k, v in fields.items():
        object.__setattr__(obj, k, v)
    return obj


# ---------------------------------------------------------------- state (P2, P3)

_LIMITED = struct.Struct("<2sBBBId9d")  # header + x_tr(6) + u_tr_first(3): 89 bytes
_FULL_HEAD = struct.Struct("<2sBBBIdH")  # header + horizon N (u16), then (6 + 3N) f64


@dataclass(frozen=True, slots=True, eq=False)
class StateLimited:
    """P3 neighbour state: x_tr(k-1) = (p_enu_m, v_enu_m_s) and u_tr*(k-1) (m/s^2, ENU)."""

    KIND: ClassVar[Kind] = Kind.STATE_LIMITED
    sysid: int
    seq: int
    t_sim_s: float
    x_tr: np.ndarray  # (6,)
    u_tr_first_m_s2: np.ndarray  # (3,)

    def __post_init__(self) -> None:
        _check_header_fields(self.sysid, self.seq, self.t_sim_s)
        object.__setattr__(self, "x_tr", _frozen("x_tr", self.x_tr, (6,)))
        object.__setattr__(self, "u_tr_first_m_s2",
                           _frozen("u_tr_first_m_s2", self.u_tr_first_m_s2, (3,)))

    @property
    def p_enu_m(self) -> np.ndarray:
        return self.x_tr[:3]

    @property
    def v_enu_m_s(self) -> np.ndarray:
        return self.x_tr[3:]


@dataclass(frozen=True, slots=True, eq=False)
class StateFull:
    """P2 neighbour state: x_tr(k-1) and the whole plan U_tr*(k-1), shape (N, 3), m/s^2 ENU."""

    KIND: ClassVar[Kind] = Kind.STATE_FULL
    sysid: int
    seq: int
    t_sim_s: float
    x_tr: np.ndarray  # (6,)
    plan_tr_m_s2: np.ndarray  # (N, 3)

    def __post_init__(self) -> None:
        _check_header_fields(self.sysid, self.seq, self.t_sim_s)
        object.__setattr__(self, "x_tr", _frozen("x_tr", self.x_tr, (6,)))
        plan = np.asarray(self.plan_tr_m_s2, dtype=_F64)
        if plan.ndim != 2 or plan.shape[1] != 3 or not 1 <= plan.shape[0] <= MAX_HORIZON:
            raise ValueError(f"plan_tr_m_s2 must have shape (N, 3), 1 <= N <= {MAX_HORIZON}, "
                             f"got {plan.shape}")
        object.__setattr__(self, "plan_tr_m_s2", _frozen("plan_tr_m_s2", plan, plan.shape))

    @property
    def horizon(self) -> int:
        return self.plan_tr_m_s2.shape[0]

    @property
    def u_tr_first_m_s2(self) -> np.ndarray:
        return self.plan_tr_m_s2[0]

    @property
    def p_enu_m(self) -> np.ndarray:
        return self.x_tr[:3]

    @property
    def v_enu_m_s(self) -> np.ndarray:
        return self.x_tr[3:]


def encode_state_limited(sysid: int, seq: int, t_sim_s: float, x_tr, u_tr_first_m_s2) -> bytes:
    """P3 payload (89 bytes). Raises ValueError on bad input."""
    _check_header_fields(sysid, seq, t_sim_s)
    x = _float_bytes("x_tr", x_tr, (6,))
    u = _float_bytes("u_tr_first_m_s2", u_tr_first_m_s2, (3,))
    return HEADER.pack(MAGIC, VERSION, Kind.STATE_LIMITED, sysid, seq, t_sim_s) + x + u


def encode_state_full(sysid: int, seq: int, t_sim_s: float, x_tr, plan_tr_m_s2) -> bytes:
    """P2 payload (19 + 8 * (6 + 3N) bytes; 307 for N = 10). Raises ValueError on bad input."""
    _check_header_fields(sysid, seq, t_sim_s)
    x = _float_bytes("x_tr", x_tr, (6,))
    plan = np.asarray(plan_tr_m_s2, dtype=_F64)
    if plan.ndim != 2 or plan.shape[1] != 3 or not 1 <= plan.shape[0] <= MAX_HORIZON:
        raise ValueError(f"plan_tr_m_s2 must have shape (N, 3), 1 <= N <= {MAX_HORIZON}, "
                         f"got {plan.shape}")
    p = _float_bytes("plan_tr_m_s2", plan, plan.shape)
    head = _FULL_HEAD.pack(MAGIC, VERSION, Kind.STATE_FULL, sysid, seq, t_sim_s, plan.shape[0])
    return head + x + p


def _decode_limited(buf: bytes, h: Header) -> StateLimited:
    if len(buf) != _LIMITED.size:
        raise DecodeError(RejectReason.BAD_LENGTH,
                          f"STATE_LIMITED is {_LIMITED.size} bytes, got {len(buf)}")
    if not _all_finite(buf, HEADER.size, 9):
        raise DecodeError(RejectReason.NON_FINITE, "STATE_LIMITED has a non-finite float")
    a = np.frombuffer(buf, dtype=_F64, count=9, offset=HEADER.size)
    return _trusted(StateLimited, sysid=h.sysid, seq=h.seq, t_sim_s=h.t_sim_s,
                    x_tr=a[:6], u_tr_first_m_s2=a[6:])


def _decode_full(buf: bytes, h: Header) -> StateFull:
    if len(buf) < _FULL_HEAD.size:
        raise DecodeError(RejectReason.BAD_LENGTH, f"STATE_FULL shorter than {_FULL_HEAD.size}")
    n = _FULL_HEAD.unpack_from(buf)[6]
    if not 1 <= n <= MAX_HORIZON:
        raise DecodeError(RejectReason.BAD_FIELD, f"horizon N={n} outside 1..{MAX_HORIZON}")
    want = _FULL_HEAD.size + 8 * (6 + 3 * n)
    if len(buf) != want:
        raise DecodeError(RejectReason.BAD_LENGTH,
                          f"STATE_FULL with N={n} is {want} bytes, got {len(buf)}")
    if not _all_finite(buf, _FULL_HEAD.size, 6 + 3 * n):
        raise DecodeError(RejectReason.NON_FINITE, "STATE_FULL has a non-finite float")
    a = np.frombuffer(buf, dtype=_F64, count=6 + 3 * n, offset=_FULL_HEAD.size)
    return _trusted(StateFull, sysid=h.sysid, seq=h.seq, t_sim_s=h.t_sim_s,
                    x_tr=a[:6], plan_tr_m_s2=a[6:].reshape(n, 3))


# ---------------------------------------------------------------- telemetry

# header + role, mode, armed, failsafe, valid-flags (5 x u8) + 19 f64: 174 bytes
_TELEM = struct.Struct("<2sBBBId5B19d")
_VALID_SOLVE, _VALID_ERROR, _VALID_TARGET = 1, 2, 4


def _tuple(name: str, value: object, n: int) -> tuple[float, ...]:
    t = tuple(float(v) for v in value)  # type: ignore[union-attr]
    if len(t) != n or not all(math.isfinite(v) for v in t):
        raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
    return t


@dataclass(frozen=True, slots=True)
class Telemetry:
    """What a viewer shows of one vehicle and its agent. None = not known yet."""

    KIND: ClassVar[Kind] = Kind.TELEMETRY
    sysid: int
    seq: int
    t_sim_s: float
    role: Role  # LEADER or FOLLOWER
    mode: WireMode
    armed: bool
    failsafe: Failsafe
    p_enu_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]  # body FLU -> world ENU, unit
    v_enu_m_s: tuple[float, float, float]
    rotor_rad_s: tuple[float, float, float, float]  # rotors 1 front, 2 right, 3 back, 4 left
    solve_time_s: float | None = None  # the agent's last solve (wall time)
    error_m: float | None = None  # leader: tracking error; follower: formation error
    target_enu_m: tuple[float, float, float] | None = None  # leader: reference; follower: slot

    def __post_init__(self) -> None:
        _check_header_fields(self.sysid, self.seq, self.t_sim_s)
        if self.role not in (Role.LEADER, Role.FOLLOWER):
            raise ValueError(f"telemetry role must be LEADER or FOLLOWER, got {self.role!r}")
        object.__setattr__(self, "role", Role(self.role))
        object.__setattr__(self, "mode", WireMode(self.mode))
        object.__setattr__(self, "failsafe", Failsafe(self.failsafe))
        if not isinstance(self.armed, (bool, np.bool_)):
            raise ValueError(f"armed must be a bool, got {self.armed!r}")
        object.__setattr__(self, "armed", bool(self.armed))
        object.__setattr__(self, "p_enu_m", _tuple("p_enu_m", self.p_enu_m, 3))
        q = _tuple("q_wxyz", self.q_wxyz, 4)
        if abs(math.fsum(v * v for v in q) - 1.0) > 1e-6:
            raise ValueError(f"q_wxyz must be a unit quaternion, got {q!r}")
        object.__setattr__(self, "q_wxyz", q)
        object.__setattr__(self, "v_enu_m_s", _tuple("v_enu_m_s", self.v_enu_m_s, 3))
        w = _tuple("rotor_rad_s", self.rotor_rad_s, 4)
        if min(w) < 0.0:
            raise ValueError(f"rotor_rad_s must be >= 0, got {w!r}")
        object.__setattr__(self, "rotor_rad_s", w)
        for name in ("solve_time_s", "error_m"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0):
                raise ValueError(f"{name} must be None or a finite number >= 0, got {v!r}")
        if self.target_enu_m is not None:
            object.__setattr__(self, "target_enu_m",
                               _tuple("target_enu_m", self.target_enu_m, 3))


def encode_telemetry(msg: Telemetry, *, seq: int | None = None) -> bytes:
    """174 bytes. ``msg`` was validated when it was built; ``seq`` overrides its seq."""
    if seq is None:
        seq = msg.seq
    elif isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= 0xFFFFFFFF:
        raise ValueError(f"seq must be an integer in 0..2**32-1, got {seq!r}")
    valid = ((_VALID_SOLVE if msg.solve_time_s is not None else 0)
             | (_VALID_ERROR if msg.error_m is not None else 0)
             | (_VALID_TARGET if msg.target_enu_m is not None else 0))
    return _TELEM.pack(MAGIC, VERSION, Kind.TELEMETRY, msg.sysid, seq, msg.t_sim_s,
                       msg.role, msg.mode, int(msg.armed), msg.failsafe, valid,
                       *msg.p_enu_m, *msg.q_wxyz, *msg.v_enu_m_s, *msg.rotor_rad_s,
                       msg.solve_time_s or 0.0, msg.error_m or 0.0,
                       *(msg.target_enu_m or (0.0, 0.0, 0.0)))


def _decode_telemetry(buf: bytes, h: Header) -> Telemetry:
    if len(buf) != _TELEM.size:
        raise DecodeError(RejectReason.BAD_LENGTH, f"TELEMETRY is {_TELEM.size} bytes, got {len(buf)}")
    v = _TELEM.unpack(buf)
    role, mode, armed, failsafe, valid = v[6:11]
    f = v[11:]
    if not all(math.isfinite(x) for x in f):
        raise DecodeError(RejectReason.NON_FINITE, "TELEMETRY has a non-finite float")
    if valid & ~7 or armed > 1:
        raise DecodeError(RejectReason.BAD_FIELD, f"TELEMETRY flags armed={armed} valid={valid:#x}")
    try:
        return Telemetry(
            sysid=h.sysid, seq=h.seq, t_sim_s=h.t_sim_s, role=Role(role), mode=WireMode(mode),
            armed=bool(armed), failsafe=Failsafe(failsafe), p_enu_m=f[0:3], q_wxyz=f[3:7],
            v_enu_m_s=f[7:10], rotor_rad_s=f[10:14],
            solve_time_s=f[14] if valid & _VALID_SOLVE else None,
            error_m=f[15] if valid & _VALID_ERROR else None,
            target_enu_m=f[16:19] if valid & _VALID_TARGET else None)
    except ValueError as e:  # enum value out of range, non-unit quaternion, negative rotor...
        raise DecodeError(RejectReason.BAD_FIELD, f"TELEMETRY: {e}") from None


# ---------------------------------------------------------------- dispatch

_KINDS = {k.value: k for k in Kind}


def decode_header(buf: bytes) -> Header:
    """Check magic, version and kind; raise DecodeError otherwise."""
    if len(buf) < HEADER.size:
        raise DecodeError(RejectReason.BAD_LENGTH, f"{len(buf)} bytes is shorter than the header")
    magic, version, kind, sysid, seq, t = HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise DecodeError(RejectReason.BAD_MAGIC, f"magic {magic!r}, want {MAGIC!r}")
    if version != VERSION:
        raise DecodeError(RejectReason.BAD_VERSION, f"layout version {version}, this reads {VERSION}")
    k = _KINDS.get(kind)
    if k is None:
        raise DecodeError(RejectReason.BAD_KIND, f"unknown kind {kind}")
    if not math.isfinite(t):
        raise DecodeError(RejectReason.NON_FINITE, "t_sim_s is not finite")
    return Header(k, sysid, seq, t)


def decode(buf: bytes, *, kinds: frozenset[Kind] | None = None, sysid: int | None = None):
    """Decode any payload; ``kinds``: the kinds allowed on this key; ``sysid``: the key's sysid.

    Returns StateLimited | StateFull | Telemetry | Command | CommandReply | ServiceStatus.
    """
    buf = bytes(buf)
    h = decode_header(buf)
    if kinds is not None and h.kind not in kinds:
        raise DecodeError(RejectReason.BAD_KIND, f"kind {h.kind.name} does not belong on this key")
    if sysid is not None and h.sysid != sysid:
        raise DecodeError(RejectReason.SYSID_MISMATCH,
                          f"sender sysid {h.sysid} on the key of sysid {sysid}")
    if h.kind is Kind.STATE_LIMITED:
        return _decode_limited(buf, h)
    if h.kind is Kind.STATE_FULL:
        return _decode_full(buf, h)
    if h.kind is Kind.TELEMETRY:
        return _decode_telemetry(buf, h)
    if h.kind is Kind.COMMAND:
        return _cmd.decode_command(buf, h)
    if h.kind is Kind.SERVICE_STATUS:
        return _status.decode_service_status(buf, h)
    return _cmd.decode_command_reply(buf, h)


def message_size(kind: Kind, horizon: int = 10) -> int:
    """Bytes on the wire of a message of ``kind`` (commands: without their text; service
    status: its fixed part, without scenario, slots and edges)."""
    return {Kind.STATE_LIMITED: _LIMITED.size,
            Kind.STATE_FULL: _FULL_HEAD.size + 8 * (6 + 3 * horizon),
            Kind.TELEMETRY: _TELEM.size,
            Kind.COMMAND: _cmd.COMMAND_FIXED.size,
            Kind.COMMAND_REPLY: _cmd.REPLY_FIXED.size,
            Kind.SERVICE_STATUS: _status.STATUS_FIXED.size}[Kind(kind)]


# The command kinds live in their own module (it imports this one for the header); bound
# last so that either module may be imported first.
from gcs.links import command_codec as _cmd  # noqa: E402
from gcs.links import status_codec as _status  # noqa: E402
