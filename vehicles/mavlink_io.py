"""The vehicle's MAVLink adapter (with :mod:`vehicles.mavlink_out` and :mod:`vehicles.mavlink_signing`,
the only modules of ``vehicles/`` that import pymavlink).

It translates at the boundary and nothing else (docs/mavlink.md):

* inbound datagrams -> typed items (:func:`MavlinkDecoder.decode`): autopilot commands
  (:class:`~vehicles.commands.Arm`, ``SetMode``, ``Land``, a takeoff request), setpoints
  (``RotorSetpoint``, ``AttitudeSetpoint``) already converted to ENU/FLU and SI, parameter
  and stream requests, and the *reasons* for rejecting bad input (malformed bytes, unknown
  message ids, non-finite or out-of-range values). The decoder validates; it never applies.
  With a signing key, every message that could change the vehicle (:func:`needs_signature`)
  must be validly signed, else it becomes :class:`Unauthenticated`; read-only ones stay open.
  A datagram is decoded up to a given number of messages; the rest is counted, not parsed.
* (outbound, in :mod:`vehicles.mavlink_out`: a snapshot of the vehicle -> telemetry bytes);
* PX4's custom-mode numbering (``main_mode << 16 | sub_mode << 24``), so QGroundControl,
  MAVProxy and MAVSDK name our modes: HOLD = AUTO.LOITER, TAKEOFF = AUTO.TAKEOFF,
  LAND = AUTO.LAND, OFFBOARD = OFFBOARD.
"""

from __future__ import annotations

import enum
import math
import os
from dataclasses import dataclass
from typing import Union

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported (docs/mavlink.md)

import numpy as np
from pymavlink.dialects.v20 import common as mav

from vehicles import frames
from vehicles.commands import (
    Arm,
    AttitudeSetpoint,
    CommandResult,
    FlightMode,
    Land,
    LandedState,
    RotorSetpoint,
    SetMode,
)
from vehicles.mavlink_signing import SIGNED_MESSAGES, AuthProblem, SigningKey, VerifyingParser, needs_signature
from vehicles.params import QuadParams

__all__ = [
    "mav", "COMPONENT_ID", "FORCE_ARM_MAGIC", "GeoOrigin", "DEFAULT_ORIGIN", "px4_custom_mode",
    "flight_mode_from_px4", "MavlinkDecoder", "P4_SOLVE_NAME", "SOFTWARE_VERSION", "CAPABILITIES", "SENSORS",
    "LANDED_OF",
    "Malformed", "UnknownMessage", "GcsHeartbeat", "CommandRequest", "Setpoint", "BadSetpoint", "SetpointProblem",
    "SetInterval", "GetInterval", "TakeoffRequest", "RequestMessage", "Unsupported", "Invalid", "ParamList",
    "ParamRead", "ParamSet", "TimesyncRequest", "LegacySetMode", "MissionListRequest", "MAV_RESULT_OF",
    "SetupSigning", "Unauthenticated", "Decoded", "count_frames",
]

COMPONENT_ID = mav.MAV_COMP_ID_AUTOPILOT1
FORCE_ARM_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces (dis)arming
SOFTWARE_VERSION = (0, 1, 0)
# NAMED_VALUE_FLOAT.name of the attitude MPC's (P4) solve time, ms: the median of the solves since
# the previous message, NaN when P4 did not run (disarmed, rotor setpoints). char[10] on the wire.
P4_SOLVE_NAME = "P4_MS"

# PX4 custom mode (px4_custom_mode.h): main modes and AUTO sub-modes.
_PX4_MAIN_AUTO, _PX4_MAIN_OFFBOARD = 4, 6
_PX4_AUTO_TAKEOFF, _PX4_AUTO_LOITER, _PX4_AUTO_LAND = 2, 3, 6
_PX4_OF_MODE = {
    FlightMode.HOLD: (_PX4_MAIN_AUTO, _PX4_AUTO_LOITER),
    FlightMode.TAKEOFF: (_PX4_MAIN_AUTO, _PX4_AUTO_TAKEOFF),
    FlightMode.LAND: (_PX4_MAIN_AUTO, _PX4_AUTO_LAND),
    FlightMode.OFFBOARD: (_PX4_MAIN_OFFBOARD, 0),
}
_MODE_OF_PX4 = {v: k for k, v in _PX4_OF_MODE.items()}

MAV_RESULT_OF = {
    CommandResult.ACCEPTED: mav.MAV_RESULT_ACCEPTED, CommandResult.DENIED: mav.MAV_RESULT_DENIED,
    CommandResult.FAILED: mav.MAV_RESULT_FAILED, CommandResult.UNSUPPORTED: mav.MAV_RESULT_UNSUPPORTED,
}
LANDED_OF = {
    LandedState.ON_GROUND: mav.MAV_LANDED_STATE_ON_GROUND, LandedState.TAKING_OFF: mav.MAV_LANDED_STATE_TAKEOFF,
    LandedState.IN_AIR: mav.MAV_LANDED_STATE_IN_AIR, LandedState.LANDING: mav.MAV_LANDED_STATE_LANDING,
}
# Everything a simulated vehicle has, always healthy; PREARM_CHECK is what MAVSDK calls "armable".
SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_PREARM_CHECK)
# MAV_PROTOCOL_CAPABILITY_RESERVED3 (1024) was SET_ACTUATOR_TARGET before it was deprecated.
CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mav.MAV_PROTOCOL_CAPABILITY_RESERVED3)
_RATE_IGNORE_BITS = (mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,
                     mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
                     mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
_THRUST_BODY_SET = 32  # ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET (newer dialects)


def px4_custom_mode(mode: FlightMode) -> int:
    """HEARTBEAT.custom_mode of a flight mode in PX4's encoding."""
    main, sub = _PX4_OF_MODE[mode]
    return (main << 16) | (sub << 24)


def flight_mode_from_px4(main_mode: int, sub_mode: int) -> FlightMode | None:
    """The flight mode of a PX4 (main, sub) pair, or None if this vehicle has no such mode."""
    return _MODE_OF_PX4.get((int(main_mode), int(sub_mode)))


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """Geodetic point of the world ENU origin, shared by a swarm (default: PX4 SITL's home)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def __post_init__(self) -> None:
        if not (abs(self.lat_deg) <= 89.0 and abs(self.lon_deg) <= 180.0 and math.isfinite(self.alt_m)):
            raise ValueError(f"GeoOrigin out of range: {self}")


DEFAULT_ORIGIN = GeoOrigin()


# ---------------------------------------------------------------- inbound items
@dataclass(frozen=True, slots=True)
class Malformed:
    reason: str


@dataclass(frozen=True, slots=True)
class UnknownMessage:
    msg_id: int


@dataclass(frozen=True, slots=True)
class GcsHeartbeat:
    sysid: int
    authenticated: bool = True  # signed, or the vehicle has no key: it feeds the GCS-loss failsafe


@dataclass(frozen=True, slots=True)
class Unauthenticated:
    """A message that could change the vehicle, not (validly) signed while the vehicle has a key."""

    what: str  # e.g. "COMMAND_LONG 400", "PARAM_SET"
    problem: AuthProblem
    src_sysid: int
    src_compid: int


@dataclass(frozen=True, slots=True)
class SetupSigning:
    """SETUP_SIGNING (validly signed, or to a vehicle without a key): refused, keys are set at start."""

    src_sysid: int


@dataclass(frozen=True, slots=True)
class SetInterval:
    msg_id: int
    interval_us: int  # -1 disables, 0 restores the default


@dataclass(frozen=True, slots=True)
class GetInterval:
    msg_id: int


@dataclass(frozen=True, slots=True)
class RequestMessage:
    msg_id: int


@dataclass(frozen=True, slots=True)
class TakeoffRequest:
    """NAV_TAKEOFF in the world frame: ``z_enu_m`` absolute, or ``above_home_m``; neither = default.

    The caller turns it into :class:`~vehicles.commands.Takeoff`, whose
    altitude is relative to where the vehicle is.
    """

    z_enu_m: float | None = None
    above_home_m: float | None = None


@dataclass(frozen=True, slots=True)
class Unsupported:
    reason: str


@dataclass(frozen=True, slots=True)
class Invalid:
    reason: str


Request = Union[Arm, SetMode, TakeoffRequest, Land, SetInterval, GetInterval, RequestMessage, Unsupported, Invalid]


@dataclass(frozen=True, slots=True)
class CommandRequest:
    """A COMMAND_LONG / COMMAND_INT for us: it must be answered with a COMMAND_ACK."""

    command: int
    src_sysid: int
    src_compid: int
    request: Request


@dataclass(frozen=True, slots=True)
class Setpoint:
    value: RotorSetpoint | AttitudeSetpoint


class SetpointProblem(enum.Enum):
    """Why a setpoint was refused at the boundary (each kind is reported on its own)."""

    NON_FINITE = "non-finite"
    OUT_OF_RANGE = "out of range"
    UNSUPPORTED = "unsupported"


@dataclass(frozen=True, slots=True)
class BadSetpoint:
    problem: SetpointProblem
    reason: str


@dataclass(frozen=True, slots=True)
class ParamList:
    pass


@dataclass(frozen=True, slots=True)
class ParamRead:
    name: str | None  # None: by index
    index: int


@dataclass(frozen=True, slots=True)
class ParamSet:
    name: str
    value: float


@dataclass(frozen=True, slots=True)
class TimesyncRequest:
    ts1: int


@dataclass(frozen=True, slots=True)
class MissionListRequest:
    """A ground station asking for the mission (QGroundControl does on connect): we have none."""

    src_sysid: int
    src_compid: int
    mission_type: int


@dataclass(frozen=True, slots=True)
class LegacySetMode:
    mode: FlightMode | None
    custom_mode: int


Inbound = Union[Malformed, UnknownMessage, GcsHeartbeat, CommandRequest, Setpoint, BadSetpoint,
                ParamList, ParamRead, ParamSet, TimesyncRequest, LegacySetMode, MissionListRequest,
                Unauthenticated, SetupSigning]


@dataclass(frozen=True, slots=True)
class Decoded:
    """What one datagram held: its items, the messages parsed (a run of bad bytes is one),
    how many frames were left unparsed (over the cap), and whether any frame was validly signed."""

    items: list[Inbound]
    parsed: int = 0
    dropped: int = 0
    signed: bool = False


def count_frames(data: bytes | bytearray, start: int = 0) -> int:
    """How many MAVLink frames ``data[start:]`` holds, read from their headers only (a run of
    bytes that is not a frame counts as one); what a capped datagram was not decoded for."""
    n, i, end = 0, start, len(data)
    while i < end:
        stx = data[i]
        if stx == 0xFD and i + 3 <= end:
            i += 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif stx == 0xFE and i + 2 <= end:
            i += 8 + data[i + 1]
        else:
            return n + 1
        n += 1
    return n


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


class MavlinkDecoder:
    """Datagrams -> typed inbound items for the vehicle ``sysid``. Validation only, no state
    (but the signature timestamps of each sender's stream, which replay protection needs)."""

    def __init__(self, sysid: int, params: QuadParams, origin: GeoOrigin = DEFAULT_ORIGIN,
                 signing: SigningKey | None = None) -> None:
        self.sysid = sysid
        self.params = params
        self.origin = origin
        self._parser = VerifyingParser(signing, sysid, COMPONENT_ID)

    @property
    def signing(self) -> bool:
        return self._parser.keyed

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        return target_system in (0, self.sysid) and target_component in (None, 0, COMPONENT_ID)

    def decode(self, datagram: bytes, max_messages: int = 1 << 30) -> Decoded:
        """The items of one UDP datagram (parsed on its own), at most ``max_messages`` messages
        (a run of bad bytes counts as one); the frames beyond are counted in ``dropped``."""
        p = self._parser
        p.reset()
        out: list[Inbound] = []
        if max_messages <= 0:
            return Decoded(out, 0, count_frames(datagram))
        n, signed = 0, False
        try:
            m = p.parse_char(datagram)
            while m is not None:
                n += 1
                signed = signed or m.get_signed()
                item = self._item(m)
                if item is not None:
                    out.append(item)
                if n >= max_messages:
                    break
                m = p.parse_char(b"")
        except Exception as exc:  # pymavlink raises a variety of errors on hostile bytes
            return Decoded([*out, Malformed(f"unparsable datagram: {exc}")], n + 1)
        left = p.buf_len()
        if left > 0 and n >= max_messages:
            return Decoded(out, n, count_frames(p.buf, p.buf_index), signed)
        if left > 0:
            out.append(Malformed(f"truncated packet ({left} bytes left over)"))
        return Decoded(out, n, 0, signed)

    def _unauthenticated(self, m, what: str) -> Unauthenticated | None:
        problem = self._parser.problem(m)
        if problem is None:
            return None
        return Unauthenticated(what, problem, m.get_srcSystem(), m.get_srcComponent())

    def _item(self, m) -> Inbound | None:
        mid = m.get_msgId()
        if mid == mav.MAVLINK_MSG_ID_BAD_DATA:
            return Malformed(str(m.reason))
        if mid == mav.MAVLINK_MSG_ID_UNKNOWN:
            return UnknownMessage(int(m.get_type().rsplit("_", 1)[-1]))
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return GcsHeartbeat(m.get_srcSystem(), self._parser.problem(m) is None) if m.type == mav.MAV_TYPE_GCS else None
        if mid in SIGNED_MESSAGES:
            if not self._for_us(m.target_system, getattr(m, "target_component", None)):
                return None
            command = m.command if mid in (mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT) else None
            if needs_signature(mid, command):
                bad = self._unauthenticated(m, m.get_type() if command is None else f"{m.get_type()} {command}")
                if bad is not None:
                    return bad
            return self._signed_item(m, mid)
        if mid == mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            return ParamList() if self._for_us(m.target_system, m.target_component) else None
        if mid == mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if not self._for_us(m.target_system, m.target_component):
                return None
            return ParamRead(None, m.param_index) if m.param_index >= 0 else ParamRead(_text(m.param_id), -1)
        if mid == mav.MAVLINK_MSG_ID_TIMESYNC:
            return TimesyncRequest(int(m.ts1)) if m.tc1 == 0 else None
        if mid == mav.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            if not self._for_us(m.target_system, m.target_component):
                return None
            return MissionListRequest(m.get_srcSystem(), m.get_srcComponent(), int(getattr(m, "mission_type", 0)))
        return None  # a known message this vehicle has no use for

    def _signed_item(self, m, mid: int) -> Inbound:
        """A message of SIGNED_MESSAGES for us, authenticated (or no key)."""
        if mid in (mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT):
            return CommandRequest(m.command, m.get_srcSystem(), m.get_srcComponent(), self._command(m))
        if mid == mav.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
            return self._rotor_setpoint(m)
        if mid == mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            return self._attitude_setpoint(m)
        if mid == mav.MAVLINK_MSG_ID_PARAM_SET:
            return ParamSet(_text(m.param_id), float(m.param_value))
        if mid == mav.MAVLINK_MSG_ID_SETUP_SIGNING:
            return SetupSigning(m.get_srcSystem())
        c = int(m.custom_mode)  # SET_MODE
        return LegacySetMode(flight_mode_from_px4((c >> 16) & 0xFF, (c >> 24) & 0xFF), c)

    def _command(self, m) -> Request:
        c = m.command
        is_int = m.get_msgId() == mav.MAVLINK_MSG_ID_COMMAND_INT
        p1, p2, p3, p7 = float(m.param1), float(m.param2), float(m.param3), float(m.z if is_int else m.param7)
        if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 not in (0.0, 1.0):
                return Invalid(f"arm param1 must be 0 or 1, got {p1}")
            return Arm(arm=p1 == 1.0, force=int(p2) == FORCE_ARM_MAGIC if _finite(p2) else False)
        if c == mav.MAV_CMD_DO_SET_MODE:
            if not _finite(p1, p2) or not int(p1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return Invalid("DO_SET_MODE needs param1 with CUSTOM_MODE_ENABLED and a PX4 main mode")
            mode = flight_mode_from_px4(int(p2), int(p3) if _finite(p3) else 0)
            if mode is None:
                return Invalid(f"no PX4 mode ({int(p2)},{int(p3) if _finite(p3) else 0}) on this vehicle")
            return SetMode(mode)
        if c == mav.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(m, p7)
        if c == mav.MAV_CMD_NAV_LAND:
            return Land()
        if c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not _finite(p1, p2) or p2 < -1:
                return Invalid(f"bad SET_MESSAGE_INTERVAL params ({p1}, {p2})")
            return SetInterval(int(p1), int(p2))
        if c == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            return GetInterval(int(p1)) if _finite(p1) else Invalid("GET_MESSAGE_INTERVAL needs a message id")
        if c == mav.MAV_CMD_REQUEST_MESSAGE:
            return RequestMessage(int(p1)) if _finite(p1) else Invalid("REQUEST_MESSAGE needs a message id")
        if c == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return RequestMessage(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if c == mav.MAV_CMD_GET_HOME_POSITION:
            return RequestMessage(mav.MAVLINK_MSG_ID_HOME_POSITION)
        return Unsupported(f"command {c} is not supported")

    def _takeoff(self, m, alt: float) -> Request:
        """NAV_TAKEOFF: param7/z is the altitude (AMSL, or above home in a relative frame); NaN = default."""
        if math.isnan(alt):
            return TakeoffRequest()
        if not math.isfinite(alt):
            return Invalid(f"takeoff altitude must be finite or NaN, got {alt}")
        frame = getattr(m, "frame", mav.MAV_FRAME_GLOBAL)
        if frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return TakeoffRequest(above_home_m=alt)
        if frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            return TakeoffRequest(z_enu_m=alt - self.origin.alt_m)
        return Invalid(f"takeoff in frame {frame} is not supported")

    def _rotor_setpoint(self, m) -> Inbound:
        if m.group_mlx != 0:
            return BadSetpoint(SetpointProblem.UNSUPPORTED, f"actuator group {m.group_mlx} (only group 0: rotors)")
        c = [float(v) for v in m.controls[:4]]
        if not _finite(*c):
            return BadSetpoint(SetpointProblem.NON_FINITE, "non-finite rotor speed")
        if not all(0.0 <= v <= 1.0 for v in c):
            return BadSetpoint(SetpointProblem.OUT_OF_RANGE, f"rotor out of [0, 1]: {max(c, key=lambda v: abs(v - 0.5)):.3g}")
        w = self.params.omega_max_rad_s
        return Setpoint(RotorSetpoint(np.array([v * w for v in c]), m.time_usec * 1e-6 or None))  # 0: no stamp

    def _attitude_setpoint(self, m) -> Inbound:
        mask = int(m.type_mask)
        if mask & (mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE | mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
                   | _THRUST_BODY_SET):
            return BadSetpoint(SetpointProblem.UNSUPPORTED, f"SET_ATTITUDE_TARGET type_mask {mask}: only attitude + thrust")
        q = [float(v) for v in m.q]
        rates = (float(m.body_roll_rate), float(m.body_pitch_rate), float(m.body_yaw_rate))
        thrust = float(m.thrust)
        used_rates = [r for r, bit in zip(rates, _RATE_IGNORE_BITS) if not mask & bit]
        if not _finite(*q, thrust, *used_rates):
            return BadSetpoint(SetpointProblem.NON_FINITE, "non-finite attitude setpoint")
        if any(r != 0.0 for r in used_rates):
            return BadSetpoint(SetpointProblem.UNSUPPORTED, "body-rate feed-forward is not supported")
        norm = math.sqrt(sum(v * v for v in q))
        if abs(norm - 1.0) > 0.05:
            return BadSetpoint(SetpointProblem.OUT_OF_RANGE, f"attitude quaternion norm {norm:.3g} is not 1")
        if not 0.0 <= thrust <= 1.0:
            return BadSetpoint(SetpointProblem.OUT_OF_RANGE, f"thrust {thrust:.3g} out of [0, 1]")
        q_enu_flu = frames.quat_ned_frd_to_enu_flu(q)
        return Setpoint(AttitudeSetpoint(q_enu_flu, thrust * self.params.thrust_max_n, m.time_boot_ms * 1e-3 or None))


def _text(v) -> str:
    return (v.decode("ascii", "replace") if isinstance(v, (bytes, bytearray)) else str(v)).rstrip("\x00")
