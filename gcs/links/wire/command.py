"""Command and command-reply payloads (kinds 4 and 5) (docs/zenoh.md); the header is ``gcs.links.wire.header``.

A viewer sends a Command as the payload of a Zenoh query on ``mavswarm/<swarm>/cmd``; the
service answers with one CommandReply (accepted / refused + a message) echoing the command's
seq in ``in_reply_to``. Body after the 17-byte header:

    COMMAND:        code u8 | target_sysid u8 | info u8 | values 3 x f64 | text_len u8 | text
    COMMAND_REPLY:  status u8 | code u8 | in_reply_to u32 | msg_len u16 | msg (UTF-8)

``values`` carry TAKEOFF's altitude, SET_OFFSET's offset (ENU, m) or SET_SPEEDUP's factor;
``text`` (ASCII) carries SET_SCENARIO's name; ``info`` SET_INFO_PATTERN's pattern. Fields a
command does not use are zero on the wire and None in the dataclass.
"""

from __future__ import annotations

import math
import re
import struct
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

__all__ = ["CommandCode", "Command", "ReplyStatus", "CommandReply", "encode_command",
           "encode_command_reply", "COMMAND_FIXED", "REPLY_FIXED", "MAX_TEXT", "MAX_MESSAGE"]

COMMAND_FIXED = struct.Struct("<2sBBBIdBBB3dB")  # 45 bytes + text
REPLY_FIXED = struct.Struct("<2sBBBIdBBIH")  # 25 bytes + message
MAX_TEXT = 64
MAX_MESSAGE = 1024
_SCENARIO_RE = re.compile(r"^[a-z0-9_\-]{1,64}$")


class CommandCode(IntEnum):
    ARM_ALL = 1
    TAKEOFF = 2  # altitude_m
    START = 3  # begin the formation run
    HOLD = 4
    RESUME = 5
    LAND = 6
    DISARM = 7
    SET_SCENARIO = 8  # scenario
    SET_INFO_PATTERN = 9  # info
    SET_OFFSET = 10  # target_sysid (a follower), offset_enu_m: p_i = p_leader + d_i
    SET_SPEEDUP = 11  # speedup


_ARG_OF = {CommandCode.TAKEOFF: "altitude_m", CommandCode.SET_SCENARIO: "scenario",
           CommandCode.SET_INFO_PATTERN: "info", CommandCode.SET_OFFSET: "offset_enu_m",
           CommandCode.SET_SPEEDUP: "speedup"}
_ARGS = ("altitude_m", "scenario", "info", "offset_enu_m", "speedup")


@dataclass(frozen=True, slots=True)
class Command:
    """One command from a viewer. Build with the class methods, e.g. ``Command.takeoff(2.0)``."""

    KIND: ClassVar[Kind] = Kind.COMMAND
    code: CommandCode
    target_sysid: int = 0  # 0 = the whole swarm; SET_OFFSET names one follower (>= 2)
    altitude_m: float | None = None
    scenario: str | None = None
    info: InfoPattern | None = None
    offset_enu_m: tuple[float, float, float] | None = None
    speedup: float | None = None
    sysid: int = 0  # sender (a viewer's id; 0 = anonymous)
    seq: int = 0
    t_sim_s: float = 0.0

    def __post_init__(self) -> None:
        check_header_fields(self.sysid, self.seq, self.t_sim_s)
        try:
            object.__setattr__(self, "code", CommandCode(self.code))
        except ValueError:
            raise ValueError(f"unknown command code {self.code!r}") from None
        need = _ARG_OF.get(self.code)
        for name in _ARGS:
            given = getattr(self, name) is not None
            if given != (name == need):
                raise ValueError(f"{self.code.name} {'needs' if not given else 'takes no'} {name}")
        t = self.target_sysid
        if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t <= 255:
            raise ValueError(f"target_sysid must be an integer in 0..255, got {t!r}")
        if self.code is CommandCode.SET_OFFSET:
            if t < 2:
                raise ValueError(f"SET_OFFSET needs a follower target_sysid >= 2, got {t}")
        elif t != 0:
            raise ValueError(f"{self.code.name} addresses the whole swarm: target_sysid must be 0")
        if self.altitude_m is not None:
            _positive("altitude_m", self.altitude_m)
        if self.speedup is not None:
            _positive("speedup", self.speedup)
        if self.scenario is not None and (not isinstance(self.scenario, str)
                                          or not _SCENARIO_RE.match(self.scenario)):
            raise ValueError(f"scenario must be 1..64 of [a-z0-9_-], got {self.scenario!r}")
        if self.info is not None:
            object.__setattr__(self, "info", InfoPattern(self.info))
        if self.offset_enu_m is not None:
            off = tuple(float(v) for v in self.offset_enu_m)
            if len(off) != 3 or not all(math.isfinite(v) for v in off):
                raise ValueError(f"offset_enu_m must be 3 finite numbers, got {self.offset_enu_m!r}")
            object.__setattr__(self, "offset_enu_m", off)

    # Readable constructors, one per command.
    @classmethod
    def arm_all(cls) -> Command: return cls(CommandCode.ARM_ALL)
    @classmethod
    def takeoff(cls, altitude_m: float) -> Command: return cls(CommandCode.TAKEOFF, altitude_m=altitude_m)
    @classmethod
    def start(cls) -> Command: return cls(CommandCode.START)
    @classmethod
    def hold(cls) -> Command: return cls(CommandCode.HOLD)
    @classmethod
    def resume(cls) -> Command: return cls(CommandCode.RESUME)
    @classmethod
    def land(cls) -> Command: return cls(CommandCode.LAND)
    @classmethod
    def disarm(cls) -> Command: return cls(CommandCode.DISARM)
    @classmethod
    def set_scenario(cls, name: str) -> Command: return cls(CommandCode.SET_SCENARIO, scenario=name)
    @classmethod
    def set_info_pattern(cls, info: InfoPattern) -> Command:
        return cls(CommandCode.SET_INFO_PATTERN, info=info)
    @classmethod
    def set_offset(cls, follower_sysid: int, offset_enu_m) -> Command:
        return cls(CommandCode.SET_OFFSET, target_sysid=follower_sysid, offset_enu_m=tuple(offset_enu_m))
    @classmethod
    def set_speedup(cls, speedup: float) -> Command: return cls(CommandCode.SET_SPEEDUP, speedup=speedup)


def _positive(name: str, v: object) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


class ReplyStatus(IntEnum):
    ACCEPTED = 0
    REFUSED = 1


@dataclass(frozen=True, slots=True)
class CommandReply:
    """The service's answer; ``code`` is None when the command itself could not be decoded."""

    KIND: ClassVar[Kind] = Kind.COMMAND_REPLY
    status: ReplyStatus
    code: CommandCode | None
    in_reply_to: int  # the command's seq
    message: str = ""
    sysid: int = 0  # the service
    seq: int = 0
    t_sim_s: float = 0.0

    def __post_init__(self) -> None:
        check_header_fields(self.sysid, self.seq, self.t_sim_s)
        object.__setattr__(self, "status", ReplyStatus(self.status))
        if self.code is not None:
            object.__setattr__(self, "code", CommandCode(self.code))
        r = self.in_reply_to
        if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r <= 0xFFFFFFFF:
            raise ValueError(f"in_reply_to must be a u32, got {r!r}")
        if not isinstance(self.message, str) or len(self.message.encode()) > MAX_MESSAGE:
            raise ValueError(f"message must be a str of at most {MAX_MESSAGE} UTF-8 bytes")

    @property
    def accepted(self) -> bool:
        return self.status is ReplyStatus.ACCEPTED


def encode_command(cmd: Command) -> bytes:
    if cmd.offset_enu_m is not None:
        values = cmd.offset_enu_m
    else:
        values = (cmd.altitude_m or cmd.speedup or 0.0, 0.0, 0.0)
    text = (cmd.scenario or "").encode("ascii")
    return COMMAND_FIXED.pack(MAGIC, VERSION, Kind.COMMAND, cmd.sysid, cmd.seq, cmd.t_sim_s,
                              cmd.code, cmd.target_sysid, 0 if cmd.info is None else info_code(cmd.info), *values,
                              len(text)) + text


def encode_command_reply(reply: CommandReply) -> bytes:
    msg = reply.message.encode("utf-8")
    return REPLY_FIXED.pack(MAGIC, VERSION, Kind.COMMAND_REPLY, reply.sysid, reply.seq,
                            reply.t_sim_s, reply.status, reply.code or 0, reply.in_reply_to,
                            len(msg)) + msg


def decode_command(buf: bytes, h: Header) -> Command:
    if len(buf) < COMMAND_FIXED.size:
        raise DecodeError(RejectReason.BAD_LENGTH, f"COMMAND shorter than {COMMAND_FIXED.size} bytes")
    v = COMMAND_FIXED.unpack_from(buf)
    code, target, info, x, y, z, n = v[6:]
    if len(buf) != COMMAND_FIXED.size + n:
        raise DecodeError(RejectReason.BAD_LENGTH,
                          f"COMMAND with text_len={n} is {COMMAND_FIXED.size + n} bytes, got {len(buf)}")
    if not all(math.isfinite(f) for f in (x, y, z)):
        raise DecodeError(RejectReason.NON_FINITE, "COMMAND has a non-finite value")
    try:
        c = CommandCode(code)
        text = buf[COMMAND_FIXED.size:].decode("ascii")
        arg = _ARG_OF.get(c)
        used = {"offset_enu_m": 3, "altitude_m": 1, "speedup": 1}.get(arg, 0)  # type: ignore[arg-type]
        if any(f != 0.0 for f in (x, y, z)[used:]):
            raise ValueError(f"{c.name}: unused values must be zero")
        if (text != "") != (arg == "scenario") or (info != 0) != (arg == "info"):
            raise ValueError(f"{c.name} carries fields it does not use")
        kw = {}
        if arg == "altitude_m" or arg == "speedup":
            kw[arg] = x
        elif arg == "offset_enu_m":
            kw[arg] = (x, y, z)
        elif arg == "scenario":
            kw[arg] = text
        elif arg == "info":
            kw[arg] = info_of_code(info)
        return Command(c, target_sysid=target, sysid=h.sysid, seq=h.seq, t_sim_s=h.t_sim_s, **kw)
    except (ValueError, UnicodeDecodeError) as e:
        raise DecodeError(RejectReason.BAD_FIELD, f"COMMAND: {e}") from None


def decode_command_reply(buf: bytes, h: Header) -> CommandReply:
    if len(buf) < REPLY_FIXED.size:
        raise DecodeError(RejectReason.BAD_LENGTH, f"COMMAND_REPLY shorter than {REPLY_FIXED.size} bytes")
    status, code, in_reply_to, n = REPLY_FIXED.unpack_from(buf)[6:]
    if len(buf) != REPLY_FIXED.size + n:
        raise DecodeError(RejectReason.BAD_LENGTH,
                          f"COMMAND_REPLY with msg_len={n} is {REPLY_FIXED.size + n} bytes, got {len(buf)}")
    try:
        return CommandReply(ReplyStatus(status), CommandCode(code) if code else None, in_reply_to,
                            buf[REPLY_FIXED.size:].decode("utf-8"), sysid=h.sysid, seq=h.seq,
                            t_sim_s=h.t_sim_s)
    except (ValueError, UnicodeDecodeError) as e:
        raise DecodeError(RejectReason.BAD_FIELD, f"COMMAND_REPLY: {e}") from None
