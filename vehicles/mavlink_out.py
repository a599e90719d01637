"""The vehicle's outbound MAVLink: telemetry and replies as MAVLink 2 bytes.

:class:`TelemetryEncoder` builds every message the vehicle sends from a :class:`Snapshot`
(NED/FRD and MAVLink scalings, every conversion through :mod:`vehicles.frames`) with
pymavlink's message classes. The three streams that run at 10-50 Hz (LOCAL_POSITION_NED,
ATTITUDE_QUATERNION, ATTITUDE) skip the message objects: :meth:`TelemetryEncoder.frame`
packs their values with the message class's own ``struct`` layout and writes the MAVLink 2
header, CRC (with the message's CRC_EXTRA, pymavlink's CRC) and trailing-zero truncation as
pymavlink's ``pack`` would, at a fifth of its cost; every other message is a pymavlink
object framed the same way (:meth:`TelemetryEncoder.pack`), so one sequence number runs
through all. (A signing vehicle would frame with pymavlink's ``pack`` instead.)
A host computes the values of those streams for all its vehicles at once (see
:mod:`vehicles.frames`' row functions) and packs them with :meth:`TelemetryEncoder.frame`.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.generator import mavcrc

from vehicles import frames
from vehicles.commands import Failsafe, FlightMode, LandedState
from vehicles.dynamics import KinematicView
from vehicles.mavlink_io import (
    CAPABILITIES,
    COMPONENT_ID,
    DEFAULT_ORIGIN,
    LANDED_OF,
    P4_SOLVE_NAME,
    SENSORS,
    SOFTWARE_VERSION,
    GeoOrigin,
    mav,
    px4_custom_mode,
)
from vehicles.mavlink_signing import SIGNED_FLAG, Signer, SigningKey

__all__ = ["Snapshot", "TelemetryEncoder", "STATUSTEXT_CHARS", "STREAMABLE", "FAST", "READS_VIEW", "COUNTERS",
           "wire_count"]

STATUSTEXT_CHARS = 50  # STATUSTEXT.text: longer texts go out in chunks
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
FAST = (mav.MAVLink_local_position_ned_message, mav.MAVLink_attitude_quaternion_message, mav.MAVLink_attitude_message)
"""Message classes :meth:`TelemetryEncoder.frame` packs (their wire order is their field order)."""
assert all(c.ordered_fieldnames == c.fieldnames for c in FAST)


_PLANS: dict[type, list[tuple[str, int]]] = {}  # per message class: (field, 0 scalar / 1 array / 2 char[])


def _wire_values(msg: Any) -> list[Any]:
    """A pymavlink message's payload values in wire order, arrays flattened (as its ``pack``)."""
    cls = type(msg)
    plan = _PLANS.get(cls)
    if plan is None:
        plan = []
        for j, name in enumerate(cls.ordered_fieldnames):  # array_lengths: wire order; fieldtypes: field order
            kind = 2 if cls.fieldtypes[cls.fieldnames.index(name)] == "char" else (1 if cls.array_lengths[j] else 0)
            plan.append((f"_{name}_raw" if kind == 2 else name, kind))
        _PLANS[cls] = plan
    out: list[Any] = []
    for name, kind in plan:
        v = getattr(msg, name)
        if kind == 1:
            out.extend(v)
        else:
            out.append(v)
    return out


COUNTERS = ("RX_MALFORM", "RX_BADSP", "RX_UNKNOWN", "RX_DENIED", "SIG_UNSIGN", "SIG_BAD", "SIG_REPLAY",
            "RX_DROPPED", "PEER_EVICT", "PEERS")
"""The vehicle's counters, in :attr:`Snapshot.errors` order, as NAMED_VALUE_INT names (char[10]):
malformed datagrams, rejected setpoints, unknown message ids, denied commands/parameter writes,
unsigned / badly signed / replayed messages that needed a signature, messages dropped by the
work caps, peers evicted or refused; and, not a counter, the peers in its table now
(docs/mavlink.md, "Counters")."""
_SYS_STATUS_OF = (0, 1, 2, 3)  # errors_comm, errors_count1..3; errors_count4 = the three SIG_* summed


def wire_count(value: int, bits: int) -> int:
    """A counter as a ``bits``-bit unsigned field: modulo 2^bits, so it wraps (never sticks)."""
    return int(value) % (1 << bits)


READS_VIEW = frozenset({mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                        mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT})
"""The messages whose encoding reads ``Snapshot.view``; the others may get a snapshot without one."""


def _crc(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX (pymavlink's: compiled when its fastcrc is installed)."""
    fast = getattr(mavcrc, "mcrf4xx", None)
    return int(fast(data, 0xFFFF)) if fast is not None else int(mavcrc.x25crc(data).crc)


@dataclass(frozen=True, slots=True)
class Snapshot:
    """What telemetry needs of the vehicle at one physics tick (ENU/FLU, SI)."""

    t_s: float  # simulated time since the epoch
    unix_time_s: float  # epoch + t_s
    view: KinematicView | None  # None: only for messages outside READS_VIEW
    rotor_rad_s: np.ndarray
    armed: bool
    mode: FlightMode
    landed: LandedState
    failsafe: Failsafe
    home_enu_m: np.ndarray
    load_permille: int
    errors: tuple[int, ...]  # the counters, in COUNTERS order (Python ints: they never saturate)
    p4_solve_ms: float = math.nan  # median P4 solve time since the last P4_SOLVE_NAME message; NaN: none


class TelemetryEncoder:
    """Builds and packs outbound messages of the vehicle ``sysid`` (component 1)."""

    def __init__(self, sysid: int, origin: GeoOrigin = DEFAULT_ORIGIN, signing: SigningKey | None = None) -> None:
        self.sysid = sysid
        self.origin = origin
        self._mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=COMPONENT_ID)
        self._signer = Signer(signing) if signing is not None else None
        self._flags = SIGNED_FLAG if signing is not None else 0
        self._text_id = 0  # the last chunked STATUSTEXT's id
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
            mav.MAVLINK_MSG_ID_NAMED_VALUE_INT: self._counters,
        }

    def pack(self, msg: Any) -> bytes:
        """``msg`` (a pymavlink message object) as a frame: what ``msg.pack`` gives, cheaper."""
        return self.frame(type(msg), *_wire_values(msg))

    def frame(self, cls: Any, *values: Any) -> bytes:
        """One MAVLink 2 frame of message class ``cls`` whose payload fields, in wire order and
        arrays flattened, are ``values``: the bytes ``cls(...).pack`` gives (for :data:`FAST`
        the wire order is the field order)."""
        payload = cls.unpacker.pack(*values).rstrip(b"\0") or b"\0"  # MAVLink 2 trims trailing zeros
        mid = cls.id
        m = self._mav
        buf = _HEADER.pack(0xFD, len(payload), self._flags, 0, m.seq, self.sysid, COMPONENT_ID, mid & 0xFFFF,
                           mid >> 16) + payload
        m.seq = (m.seq + 1) % 256
        buf += _CRC.pack(_crc(buf[1:] + bytes((cls.crc_extra,))))
        return buf if self._signer is None else self._signer.sign(buf)

    def can_encode(self, msg_id: int) -> bool:
        return msg_id in self._streamers

    def encode(self, msg_id: int, s: Snapshot) -> bytes:
        """Encode one state message (``can_encode(msg_id)`` must hold); NAMED_VALUE_INT is one
        frame per counter, back to back."""
        msg = self._streamers[msg_id](s)
        return b"".join(self.pack(m) for m in msg) if isinstance(msg, list) else self.pack(msg)

    # State messages.
    def _heartbeat(self, s: Snapshot):
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if s.armed else 0)
        status = mav.MAV_STATE_STANDBY
        if s.armed:
            status = mav.MAV_STATE_CRITICAL if s.failsafe is not Failsafe.NONE else mav.MAV_STATE_ACTIVE
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                                             px4_custom_mode(s.mode), status, 3)

    def _attitude(self, s: Snapshot):
        assert s.view is not None
        roll, pitch, yaw = frames.euler_enu_to_ned(*s.view.euler_rad)
        w = frames.flu_to_frd(s.view.w_flu_rad_s)
        return mav.MAVLink_attitude_message(_ms(s.t_s), roll, pitch, yaw, w[0], w[1], w[2])

    def _attitude_quaternion(self, s: Snapshot):
        assert s.view is not None
        q = frames.quat_enu_flu_to_ned_frd(s.view.q_wxyz)
        w = frames.flu_to_frd(s.view.w_flu_rad_s)
        return mav.MAVLink_attitude_quaternion_message(_ms(s.t_s), q[0], q[1], q[2], q[3], w[0], w[1], w[2])

    def _local_position(self, s: Snapshot):
        assert s.view is not None
        p, v = frames.enu_to_ned(s.view.p_enu_m), frames.enu_to_ned(s.view.v_enu_m_s)
        return mav.MAVLink_local_position_ned_message(_ms(s.t_s), p[0], p[1], p[2], v[0], v[1], v[2])

    def _geodetic(self, p_enu_m) -> tuple[int, int, int]:
        o = self.origin
        lat, lon, alt = frames.local_ned_to_geodetic(frames.enu_to_ned(p_enu_m), o.lat_deg, o.lon_deg, o.alt_m)
        return round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0)

    def _global_position(self, s: Snapshot):
        assert s.view is not None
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
        e = [wire_count(s.errors[i], 16) for i in _SYS_STATUS_OF]
        auth = wire_count(sum(s.errors[4:7]), 16)
        return mav.MAVLink_sys_status_message(SENSORS, SENSORS, SENSORS, min(s.load_permille, 1000),
                                              16800, -1, 100, 0, e[0], e[1], e[2], e[3], auth)

    def _counters(self, s: Snapshot):
        """Every counter, 31 bits each (NAMED_VALUE_INT.value is an int32: it wraps to 0, never negative)."""
        ms = _ms(s.t_s)
        return [mav.MAVLink_named_value_int_message(ms, name.encode("ascii"), wire_count(v, 31))
                for name, v in zip(COUNTERS, s.errors)]

    def _extended_sys_state(self, s: Snapshot):
        return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, LANDED_OF[s.landed])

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

    def statustext(self, severity: int, text: str, text_id: int = 0, chunk_seq: int = 0) -> bytes:
        """One STATUSTEXT frame: ``text`` up to its 50 characters (one chunk of ``text_id``)."""
        return self.pack(mav.MAVLink_statustext_message(severity, text[:STATUSTEXT_CHARS].encode("ascii", "replace"),
                                                        text_id, chunk_seq))

    def statustexts(self, severity: int, text: str) -> list[bytes]:
        """``text`` as STATUSTEXT frames: one if it fits in 50 characters, else MAVLink 2's
        chunks (one ``id``, ``chunk_seq`` 0, 1, ...; a text that fills its last chunk gets an
        empty one, since a shorter chunk is what ends a text), as PX4 sends long texts."""
        if len(text) <= STATUSTEXT_CHARS:
            return [self.statustext(severity, text)]
        self._text_id = self._text_id % 0xFFFF + 1  # 1..65535: 0 is "not chunked"
        parts = [text[i:i + STATUSTEXT_CHARS] for i in range(0, len(text), STATUSTEXT_CHARS)]
        if len(parts[-1]) == STATUSTEXT_CHARS:
            parts.append("")
        return [self.statustext(severity, part, self._text_id, k) for k, part in enumerate(parts[:256])]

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
    mav.MAVLINK_MSG_ID_NAMED_VALUE_INT,
})


def _ms(t_s: float) -> int:
    return int(round(t_s * 1000.0)) & 0xFFFFFFFF


def _us(t_s: float) -> int:
    return int(round(t_s * 1e6))


def _cm(v_m_s: float) -> int:
    return max(-32768, min(32767, round(float(v_m_s) * 100.0)))
