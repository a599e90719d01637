"""Neighbour state (P2 full, P3 limited) and viewer telemetry payloads (docs/zenoh.md).

Encoders take plain numbers and check them (bad input is a ValueError, nothing is sent);
decoders use one precompiled struct.Struct per kind and numpy.frombuffer for float blocks.
Decoded float arrays are read-only views over the received bytes.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from gcs.links.wire.header import (
    HEADER,
    MAGIC,
    VERSION,
    DecodeError,
    Failsafe,
    Header,
    Kind,
    RejectReason,
    Role,
    WireMode,
    check_header_fields,
)

__all__ = ["MAX_HORIZON", "StateLimited", "StateFull", "Telemetry", "encode_state_limited", "encode_state_full",
           "encode_telemetry", "decode_limited", "decode_full", "decode_telemetry", "STATE_LIMITED_SIZE",
           "TELEMETRY_SIZE", "state_full_size"]

MAX_HORIZON = 1000
_F64 = np.dtype("<f8")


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
        check_header_fields(self.sysid, self.seq, self.t_sim_s)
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
        check_header_fields(self.sysid, self.seq, self.t_sim_s)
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
    check_header_fields(sysid, seq, t_sim_s)
    x = _float_bytes("x_tr", x_tr, (6,))
    u = _float_bytes("u_tr_first_m_s2", u_tr_first_m_s2, (3,))
    return HEADER.pack(MAGIC, VERSION, Kind.STATE_LIMITED, sysid, seq, t_sim_s) + x + u


def encode_state_full(sysid: int, seq: int, t_sim_s: float, x_tr, plan_tr_m_s2) -> bytes:
    """P2 payload (19 + 8 * (6 + 3N) bytes; 307 for N = 10). Raises ValueError on bad input."""
    check_header_fields(sysid, seq, t_sim_s)
    x = _float_bytes("x_tr", x_tr, (6,))
    plan = np.asarray(plan_tr_m_s2, dtype=_F64)
    if plan.ndim != 2 or plan.shape[1] != 3 or not 1 <= plan.shape[0] <= MAX_HORIZON:
        raise ValueError(f"plan_tr_m_s2 must have shape (N, 3), 1 <= N <= {MAX_HORIZON}, "
                         f"got {plan.shape}")
    p = _float_bytes("plan_tr_m_s2", plan, plan.shape)
    head = _FULL_HEAD.pack(MAGIC, VERSION, Kind.STATE_FULL, sysid, seq, t_sim_s, plan.shape[0])
    return head + x + p


def decode_limited(buf: bytes, h: Header) -> StateLimited:
    if len(buf) != _LIMITED.size:
        raise DecodeError(RejectReason.BAD_LENGTH,
                          f"STATE_LIMITED is {_LIMITED.size} bytes, got {len(buf)}")
    if not _all_finite(buf, HEADER.size, 9):
        raise DecodeError(RejectReason.NON_FINITE, "STATE_LIMITED has a non-finite float")
    a = np.frombuffer(buf, dtype=_F64, count=9, offset=HEADER.size)
    return _trusted(StateLimited, sysid=h.sysid, seq=h.seq, t_sim_s=h.t_sim_s,
                    x_tr=a[:6], u_tr_first_m_s2=a[6:])


def decode_full(buf: bytes, h: Header) -> StateFull:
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


def _tuple(name: str, value: Any, n: int) -> Any:
    t = tuple(float(v) for v in value)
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
        check_header_fields(self.sysid, self.seq, self.t_sim_s)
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


def decode_telemetry(buf: bytes, h: Header) -> Telemetry:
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




STATE_LIMITED_SIZE = _LIMITED.size
TELEMETRY_SIZE = _TELEM.size


def state_full_size(horizon: int) -> int:
    """Bytes of a STATE_FULL message with a plan of ``horizon`` stages."""
    return _FULL_HEAD.size + 8 * (6 + 3 * horizon)
