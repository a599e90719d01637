"""The vehicle's MAVLink adapter: the ONLY module in ``vehicles/`` that imports pymavlink.

It translates at the boundary and nothing else (DESIGN.md sections 2-3):

* inbound datagrams -> typed items (:func:`MavlinkDecoder.decode`): autopilot commands
  (:class:`~vehicles.commands.Arm`, ``SetMode``, ``Land``, a takeoff request), setpoints
  (``RotorSetpoint``, ``AttitudeSetpoint``) already converted to ENU/FLU and SI, parameter
  and stream requests, and the *reasons* for rejecting bad input (malformed bytes, unknown
  message ids, non-finite or out-of-range values). The decoder validates; it never applies.
* a :class:`Snapshot` of the vehicle -> encoded telemetry bytes (:class:`TelemetryEncoder`),
  NED/FRD and MAVLink scalings, every conversion through :mod:`vehicles.frames`.
* PX4's custom-mode numbering (``main_mode << 16 | sub_mode << 24``), so QGroundControl,
  MAVProxy and MAVSDK name our modes: HOLD = AUTO.LOITER, TAKEOFF = AUTO.TAKEOFF,
  LAND = AUTO.LAND, OFFBOARD = OFFBOARD.

Encoding is done once per message and the bytes are sent to every peer by the caller, since
pymavlink is pure Python and packing is the dominant cost of a stream.
"""

from __future__ import annotations

import enum
import math
import os
from dataclasses import dataclass
from typing import Union

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported (DESIGN.md section 3)

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from vehicles import frames  # noqa: E402
from vehicles.commands import (  # noqa: E402
    Arm, AttitudeSetpoint, CommandResult, Failsafe, FlightMode, Land, LandedState,
    RotorSetpoint, SetMode,
)
from vehicles.dynamics import KinematicView  # noqa: E402
from vehicles.params import QuadParams  # noqa: E402

__all__ = [
    "mav", "COMPONENT_ID", "FORCE_ARM_MAGIC", "GeoOrigin", "DEFAULT_ORIGIN", "px4_custom_mode",
    "flight_mode_from_px4", "Snapshot", "TelemetryEncoder", "MavlinkDecoder", "STREAMABLE", "P4_SOLVE_NAME",
    "Malformed", "UnknownMessage", "GcsHeartbeat", "CommandRequest", "Setpoint", "BadSetpoint", "SetpointProblem",
    "SetInterval", "GetInterval", "TakeoffRequest", "RequestMessage", "Unsupported", "Invalid", "ParamList",
    "ParamRead", "ParamSet", "TimesyncRequest", "LegacySetMode", "MissionListRequest", "MAV_RESULT_OF",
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
_LANDED_OF = {
    LandedState.ON_GROUND: mav.MAV_LANDED_STATE_ON_GROUND, LandedState.TAKING_OFF: mav.MAV_LANDED_STATE_TAKEOFF,
    LandedState.IN_AIR: mav.MAV_LANDED_STATE_IN_AIR, LandedState.LANDING: mav.MAV_LANDED_STATE_LANDING,
}
# Everything a simulated vehicle has, always healthy; PREARM_CHECK is what MAVSDK calls "armable".
_SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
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
    value: Union[RotorSetpoint, AttitudeSetpoint]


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
                ParamList, ParamRead, ParamSet, TimesyncRequest, LegacySetMode, MissionListRequest]


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


class MavlinkDecoder:
    """Datagrams -> typed inbound items for the vehicle ``sysid``. Validation only, no state."""

    def __init__(self, sysid: int, params: QuadParams, origin: GeoOrigin = DEFAULT_ORIGIN) -> None:
        self.sysid = sysid
        self.params = params
        self.origin = origin
        self._parser = mav.MAVLink(None, srcSystem=sysid, srcComponent=COMPONENT_ID)
        self._parser.robust_parsing = True

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        return target_system in (0, self.sysid) and target_component in (None, 0, COMPONENT_ID)

    def decode(self, datagram: bytes) -> list[Inbound]:
        """Every item in one UDP datagram (each datagram is parsed on its own)."""
        p = self._parser
        p.buf, p.buf_index, p.expected_length = bytearray(), 0, mav.HEADER_LEN_V1 + 2
        p.have_prefix_error = False
        try:
            msgs = p.parse_buffer(datagram) or []
        except Exception as exc:  # pymavlink raises a variety of errors on hostile bytes
            return [Malformed(f"unparsable datagram: {exc}")]
        out: list[Inbound] = []
        for m in msgs:
            item = self._item(m)
            if item is not None:
                out.append(item)
        if p.buf_len() > 0:
            out.append(Malformed(f"truncated packet ({p.buf_len()} bytes left over)"))
        return out

    def _item(self, m) -> Inbound | None:
        mid = m.get_msgId()
        if mid == mav.MAVLINK_MSG_ID_BAD_DATA:
            return Malformed(str(m.reason))
        if mid == mav.MAVLINK_MSG_ID_UNKNOWN:
            return UnknownMessage(int(m.get_type().rsplit("_", 1)[-1]))
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return GcsHeartbeat(m.get_srcSystem()) if m.type == mav.MAV_TYPE_GCS else None
        if mid in (mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT):
            if not self._for_us(m.target_system, m.target_component):
                return None
            return CommandRequest(m.command, m.get_srcSystem(), m.get_srcComponent(), self._command(m))
        if mid == mav.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
            return self._rotor_setpoint(m) if self._for_us(m.target_system, m.target_component) else None
        if mid == mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            return self._attitude_setpoint(m) if self._for_us(m.target_system, m.target_component) else None
        if mid == mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            return ParamList() if self._for_us(m.target_system, m.target_component) else None
        if mid == mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if not self._for_us(m.target_system, m.target_component):
                return None
            return ParamRead(None, m.param_index) if m.param_index >= 0 else ParamRead(_text(m.param_id), -1)
        if mid == mav.MAVLINK_MSG_ID_PARAM_SET:
            return ParamSet(_text(m.param_id), float(m.param_value)) if self._for_us(m.target_system, m.target_component) else None
        if mid == mav.MAVLINK_MSG_ID_TIMESYNC:
            return TimesyncRequest(int(m.ts1)) if m.tc1 == 0 else None
        if mid == mav.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            if not self._for_us(m.target_system, m.target_component):
                return None
            return MissionListRequest(m.get_srcSystem(), m.get_srcComponent(), int(getattr(m, "mission_type", 0)))
        if mid == mav.MAVLINK_MSG_ID_SET_MODE:
            if not self._for_us(m.target_system):
                return None
            c = int(m.custom_mode)
            return LegacySetMode(flight_mode_from_px4((c >> 16) & 0xFF, (c >> 24) & 0xFF), c)
        return None  # a known message this vehicle has no use for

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


# ---------------------------------------------------------------- outbound
@dataclass(frozen=True, slots=True)
class Snapshot:
    """What telemetry needs of the vehicle at one physics tick (ENU/FLU, SI)."""

    t_s: float  # simulated time since the epoch
    unix_time_s: float  # epoch + t_s
    view: KinematicView
    rotor_rad_s: np.ndarray
    armed: bool
    mode: FlightMode
    landed: LandedState
    failsafe: Failsafe
    home_enu_m: np.ndarray
    load_permille: int
    errors: tuple[int, int, int, int]  # comm (malformed), setpoints, unknown msgs, commands/params
    p4_solve_ms: float = math.nan  # median P4 solve time since the last P4_SOLVE_NAME message; NaN: none


class TelemetryEncoder:
    """Builds and packs outbound messages of the vehicle ``sysid`` (component 1)."""

    def __init__(self, sysid: int, origin: GeoOrigin = DEFAULT_ORIGIN) -> None:
        self.sysid = sysid
        self.origin = origin
        self._mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=COMPONENT_ID)
        self._streamers = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: self._actuator_outputs,
            mav.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: self._p4_solve_time,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }

    def pack(self, msg) -> bytes:
        buf = bytes(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        return buf

    def can_encode(self, msg_id: int) -> bool:
        return msg_id in self._streamers

    def encode(self, msg_id: int, s: Snapshot) -> bytes:
        """Encode one state message (``can_encode(msg_id)`` must hold)."""
        return self.pack(self._streamers[msg_id](s))

    # State messages.
    def _heartbeat(self, s: Snapshot):
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if s.armed else 0)
        status = mav.MAV_STATE_STANDBY
        if s.armed:
            status = mav.MAV_STATE_CRITICAL if s.failsafe is not Failsafe.NONE else mav.MAV_STATE_ACTIVE
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                                             px4_custom_mode(s.mode), status, 3)

    def _attitude(self, s: Snapshot):
        roll, pitch, yaw = frames.euler_enu_to_ned(*s.view.euler_rad)
        w = frames.flu_to_frd(s.view.w_flu_rad_s)
        return mav.MAVLink_attitude_message(_ms(s.t_s), roll, pitch, yaw, w[0], w[1], w[2])

    def _attitude_quaternion(self, s: Snapshot):
        q = frames.quat_enu_flu_to_ned_frd(s.view.q_wxyz)
        w = frames.flu_to_frd(s.view.w_flu_rad_s)
        return mav.MAVLink_attitude_quaternion_message(_ms(s.t_s), q[0], q[1], q[2], q[3], w[0], w[1], w[2])

    def _local_position(self, s: Snapshot):
        p, v = frames.enu_to_ned(s.view.p_enu_m), frames.enu_to_ned(s.view.v_enu_m_s)
        return mav.MAVLink_local_position_ned_message(_ms(s.t_s), p[0], p[1], p[2], v[0], v[1], v[2])

    def _geodetic(self, p_enu_m) -> tuple[int, int, int]:
        o = self.origin
        lat, lon, alt = frames.local_ned_to_geodetic(frames.enu_to_ned(p_enu_m), o.lat_deg, o.lon_deg, o.alt_m)
        return round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0)

    def _global_position(self, s: Snapshot):
        lat, lon, alt = self._geodetic(s.view.p_enu_m)
        v = frames.enu_to_ned(s.view.v_enu_m_s)
        yaw_ned = frames.yaw_enu_to_ned(float(s.view.euler_rad[2]))
        hdg = round(math.degrees(yaw_ned) * 100.0) % 36000
        rel_mm = round((s.view.p_enu_m[2] - s.home_enu_m[2]) * 1000.0)
        return mav.MAVLink_global_position_int_message(_ms(s.t_s), lat, lon, alt, rel_mm, _cm(v[0]), _cm(v[1]),
                                                       _cm(v[2]), hdg)

    def _home_position(self, s: Snapshot):
        lat, lon, alt = self._geodetic(s.home_enu_m)
        h = frames.enu_to_ned(s.home_enu_m)
        return mav.MAVLink_home_position_message(lat, lon, alt, h[0], h[1], h[2], (1.0, 0.0, 0.0, 0.0),
                                                 0.0, 0.0, 0.0, _us(s.t_s))

    def _sys_status(self, s: Snapshot):
        e = [min(int(v), 65535) for v in s.errors]
        return mav.MAVLink_sys_status_message(_SENSORS, _SENSORS, _SENSORS, min(s.load_permille, 1000),
                                              16800, -1, 100, 0, e[0], e[1], e[2], e[3], 0)

    def _extended_sys_state(self, s: Snapshot):
        return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, _LANDED_OF[s.landed])

    def _actuator_outputs(self, s: Snapshot):
        r = [float(v) for v in s.rotor_rad_s] + [0.0] * 28
        return mav.MAVLink_actuator_output_status_message(_us(s.t_s), 0b1111, r)

    def _system_time(self, s: Snapshot):
        return mav.MAVLink_system_time_message(round(s.unix_time_s * 1e6), _ms(s.t_s))

    def _p4_solve_time(self, s: Snapshot):
        return mav.MAVLink_named_value_float_message(_ms(s.t_s), P4_SOLVE_NAME.encode("ascii"), s.p4_solve_ms)

    def _autopilot_version(self, s: Snapshot):
        major, minor, patch = SOFTWARE_VERSION
        version = (major << 24) | (minor << 16) | (patch << 8) | 255  # 255: FIRMWARE_VERSION_TYPE_OFFICIAL
        uid = (0x6D73 << 48) | self.sysid  # "ms" + system id: unique per vehicle of a swarm
        return mav.MAVLink_autopilot_version_message(CAPABILITIES, version, version, 0, 0, [0] * 8, [0] * 8,
                                                     [0] * 8, 0, 0, uid, [0] * 18)

    # Replies.
    def command_ack(self, command: int, result: int, target_sysid: int, target_compid: int) -> bytes:
        return self.pack(mav.MAVLink_command_ack_message(command, result, 0, 0, target_sysid, target_compid))

    def param_value(self, name: str, value: float, count: int, index: int) -> bytes:
        return self.pack(mav.MAVLink_param_value_message(name.encode("ascii"), value,
                                                         mav.MAV_PARAM_TYPE_REAL32, count, index))

    def statustext(self, severity: int, text: str) -> bytes:
        return self.pack(mav.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace")))

    def timesync(self, tc1_ns: int, ts1: int) -> bytes:
        return self.pack(mav.MAVLink_timesync_message(tc1_ns, ts1))

    def mission_count_empty(self, target_sysid: int, target_compid: int, mission_type: int) -> bytes:
        return self.pack(mav.MAVLink_mission_count_message(target_sysid, target_compid, 0, mission_type))

    def message_interval(self, msg_id: int, interval_us: int) -> bytes:
        return self.pack(mav.MAVLink_message_interval_message(msg_id, interval_us))


STREAMABLE = frozenset({
    mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mav.MAVLINK_MSG_ID_HOME_POSITION, mav.MAVLINK_MSG_ID_SYS_STATUS, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, mav.MAVLINK_MSG_ID_SYSTEM_TIME, mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
})


def _ms(t_s: float) -> int:
    return int(round(t_s * 1000.0)) & 0xFFFFFFFF


def _us(t_s: float) -> int:
    return int(round(t_s * 1e6))


def _cm(v_m_s: float) -> int:
    return max(-32768, min(32767, round(float(v_m_s) * 100.0)))
