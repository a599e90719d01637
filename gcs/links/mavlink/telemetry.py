"""What the service knows about one vehicle from its MAVLink streams, in ENU/FLU and SI.

This is the decoding half of ``gcs.links.mavlink.link``, kept apart so the link module
stays about sockets, threads and the command protocol. Nothing here opens a socket or
reads a clock: messages arrive with the receive time the link measured, and the
estimators take times as arguments. Every NED/FRD -> ENU/FLU conversion goes through
``vehicles.frames`` (the one place for frames).

PX4 custom-mode numbering (docs/mavlink.md) and the mode/landed enums are the vehicle's
own (``vehicles.mavlink_io``, ``vehicles.autopilot``), so both ends of the link decode the
same numbers into the same names: HOLD = AUTO.LOITER (4, 3), TAKEOFF = AUTO.TAKEOFF (4, 2),
LAND = AUTO.LAND (4, 6), OFFBOARD = (6, 0); custom_mode = main << 16 | sub << 24.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs.links.mavlink.fastdecode import LazyMessage
from gcs.links.mavlink.types import text_of
from vehicles import frames
from vehicles.autopilot import FlightMode, LandedState
from vehicles.mavlink_io import P4_SOLVE_NAME, flight_mode_from_px4, mav, px4_custom_mode

__all__ = ["FlightMode", "LandedState", "VehicleTelemetry", "TelemetryStore", "SimClockEstimator",
           "parse_flight_mode", "px4_main_sub", "mode_from_custom_mode"]

_LANDED_OF_MAV = {
    mav.MAV_LANDED_STATE_ON_GROUND: LandedState.ON_GROUND, mav.MAV_LANDED_STATE_TAKEOFF: LandedState.TAKING_OFF,
    mav.MAV_LANDED_STATE_IN_AIR: LandedState.IN_AIR, mav.MAV_LANDED_STATE_LANDING: LandedState.LANDING,
}


def mode_from_custom_mode(custom_mode: int) -> FlightMode | None:
    """HEARTBEAT.custom_mode -> FlightMode; a mode mavswarm does not fly is None."""
    return flight_mode_from_px4((int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF)


def px4_main_sub(mode: FlightMode) -> tuple[int, int]:
    """PX4 (main mode, sub mode) of a flight mode: DO_SET_MODE's param2 and param3."""
    cm = px4_custom_mode(mode)
    return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF


def parse_flight_mode(mode: FlightMode | str) -> FlightMode:
    """A FlightMode from itself or its name (any case, e.g. "offboard"); else ValueError."""
    if isinstance(mode, FlightMode):
        return mode
    if isinstance(mode, str) and mode.strip().upper() in FlightMode.__members__:
        return FlightMode[mode.strip().upper()]
    raise ValueError(f"unknown flight mode {mode!r}; expected one of {', '.join(FlightMode.__members__)}")


def _frozen_array(values: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    a = np.array(values, dtype=float)
    if a.shape != shape:
        raise ValueError(f"VehicleTelemetry.{name} must have shape {shape}, got {a.shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)  # arrays inside: compare fields, not snapshots
class VehicleTelemetry:
    """The latest of each stream of one vehicle, in ENU/FLU and SI units.

    ``armed`` and ``mode`` come from HEARTBEAT (1 Hz of sim time), so they can lag a
    command's ACK by up to a heartbeat period.
    ``t_sim_s`` is the VEHICLE's simulated time of the older of the latest position and
    attitude samples, so everything kinematic in the snapshot is at least that new; the
    service steps its controllers on this clock. ``received_wall_s`` is the link's
    ``time.monotonic()`` when the newest of those two samples arrived (for staleness).
    ``rotor_rad_s`` is None until ACTUATOR_OUTPUT_STATUS is seen; ``mode`` is None for
    a mode mavswarm does not know; ``landed_state`` None until EXTENDED_SYS_STATE (or when
    it says UNDEFINED); ``home_amsl_m`` None until HOME_POSITION or GLOBAL_POSITION_INT.
    ``p4_solve_ms`` is the latest NAMED_VALUE_FLOAT "P4_MS": the onboard attitude MPC's
    median solve time (ms) over the vehicle's last 0.1 s; NaN when P4 did not run there,
    None until the message is seen.
    """

    sysid: int
    t_sim_s: float
    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    euler_rad: np.ndarray  # ZYX (roll, pitch, yaw), ENU/FLU
    q_wxyz: np.ndarray  # body FLU to world ENU
    w_flu_rad_s: np.ndarray
    rotor_rad_s: np.ndarray | None
    armed: bool
    mode: FlightMode | None
    landed_state: LandedState | None
    system_status: int  # MAV_STATE of the last HEARTBEAT
    battery_remaining_pct: int | None
    home_amsl_m: float | None
    received_wall_s: float
    p4_solve_ms: float | None = None

    def __post_init__(self) -> None:
        if not 1 <= int(self.sysid) <= 255:
            raise ValueError(f"VehicleTelemetry.sysid must be in 1..255, got {self.sysid!r}")
        if not math.isfinite(self.t_sim_s):
            raise ValueError(f"VehicleTelemetry.t_sim_s must be finite, got {self.t_sim_s!r}")
        if self.p4_solve_ms is not None and not (float(self.p4_solve_ms) >= 0.0 or math.isnan(self.p4_solve_ms)):
            raise ValueError(f"VehicleTelemetry.p4_solve_ms must be >= 0, NaN or None, got {self.p4_solve_ms!r}")
        for name in ("p_enu_m", "v_enu_m_s", "euler_rad", "w_flu_rad_s"):
            object.__setattr__(self, name, _frozen_array(getattr(self, name), (3,), name))
        object.__setattr__(self, "q_wxyz", _frozen_array(self.q_wxyz, (4,), "q_wxyz"))
        if self.rotor_rad_s is not None:
            object.__setattr__(self, "rotor_rad_s", _frozen_array(self.rotor_rad_s, (4,), "rotor_rad_s"))


def _decoded(msg: Any) -> Any:
    """A lazily decoded frame (``fastdecode.LazyMessage``) as its pymavlink message; others as they are."""
    return msg.decoded() if isinstance(msg, LazyMessage) else msg


class TelemetryStore:
    """Latest message of each stream plus their simulated-time stamps (not thread-safe:
    the link guards it with its own lock). Decoding into ENU happens in ``snapshot``,
    i.e. only when someone asks, so a link receiving 200 messages/s costs little."""

    HISTORY = 64  # position/attitude messages kept per stream (1.3 s at 50 Hz): see ``snapshot(at_s=)``

    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self._msgs: dict[str, Any] = {}
        self._pos_hist: deque[tuple[float, Any]] = deque(maxlen=self.HISTORY)
        self._att_hist: deque[tuple[float, Any]] = deque(maxlen=self.HISTORY)
        self._t_pos_s = -math.inf
        self._t_att_s = -math.inf
        self._wall_pos_s = -math.inf
        self._wall_att_s = -math.inf

    def update(self, msg: Any, wall_s: float) -> bool:
        """Keep ``msg`` if it is a stream we track; True when position/attitude advanced."""
        name = msg.get_type()
        if name == "NAMED_VALUE_FLOAT":
            if text_of(msg.name) == P4_SOLVE_NAME:
                self._msgs["_p4"] = msg
            return False
        if name not in ("HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                        "EXTENDED_SYS_STATE", "ACTUATOR_OUTPUT_STATUS", "SYS_STATUS",
                        "HOME_POSITION", "GLOBAL_POSITION_INT"):
            return False
        self._msgs[name] = msg
        if name == "LOCAL_POSITION_NED":
            self._t_pos_s, self._wall_pos_s = msg.time_boot_ms / 1000.0, wall_s
            self._pos_hist.append((self._t_pos_s, msg))
            return True
        if name in ("ATTITUDE", "ATTITUDE_QUATERNION"):
            if name == "ATTITUDE_QUATERNION":
                n = math.sqrt(msg.q1**2 + msg.q2**2 + msg.q3**2 + msg.q4**2)
                if not 0.5 < n < 1.5:  # not a rotation: keep the last good attitude
                    return False
            t = msg.time_boot_ms / 1000.0
            # Both carry the same attitude; at equal stamps prefer the quaternion (no gimbal lock).
            if t > self._t_att_s or (t == self._t_att_s and name == "ATTITUDE_QUATERNION"):
                if t == self._t_att_s and self._att_hist:
                    self._att_hist.pop()
                self._t_att_s, self._wall_att_s = t, wall_s
                self._msgs["_attitude"] = msg
                self._att_hist.append((t, msg))
            return True
        return False

    @property
    def t_sim_s(self) -> float:
        """Simulated time of the snapshot (-inf until position, attitude and heartbeat are in)."""
        if "HEARTBEAT" not in self._msgs:
            return -math.inf
        return min(self._t_pos_s, self._t_att_s)

    @property
    def armed(self) -> bool | None:
        """Armed, as the last HEARTBEAT says (None before one); no snapshot needed."""
        hb = self._msgs.get("HEARTBEAT")
        return None if hb is None else bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def home_amsl_m(self) -> float | None:
        """Home altitude above mean sea level, which NAV_TAKEOFF's param7 is relative to."""
        if "HOME_POSITION" in self._msgs:
            return self._msgs["HOME_POSITION"].altitude / 1000.0
        if "GLOBAL_POSITION_INT" in self._msgs:
            g = self._msgs["GLOBAL_POSITION_INT"]
            return (g.alt - g.relative_alt) / 1000.0
        return None

    def snapshot(self, at_s: float | None = None) -> VehicleTelemetry | None:
        """The current ENU/FLU snapshot, or None until every core stream has been seen.

        ``at_s``: the sample stamped at that simulated time instead (position and attitude
        of that stamp, the other streams as they are now; the vehicle streams on one absolute
        grid, so a stamp on it exists), or None if it is not in the last ``HISTORY`` messages."""
        if not math.isfinite(self.t_sim_s):
            return None
        m = self._msgs
        pos, att, hb = _decoded(m["LOCAL_POSITION_NED"]), _decoded(m["_attitude"]), m["HEARTBEAT"]
        t_snap = self.t_sim_s
        if at_s is not None:
            pos = next((msg for t, msg in reversed(self._pos_hist) if abs(t - at_s) < 5e-4), None)
            att = next((msg for t, msg in reversed(self._att_hist) if abs(t - at_s) < 5e-4), None)
            if pos is None or att is None:
                return None
            pos, att = _decoded(pos), _decoded(att)
            t_snap = pos.time_boot_ms / 1000.0
        if att.get_type() == "ATTITUDE_QUATERNION":
            q_enu = frames.quat_ned_frd_to_enu_flu([att.q1, att.q2, att.q3, att.q4])
            euler = frames.quat_to_euler(q_enu)
        else:
            euler = frames.euler_ned_to_enu(att.roll, att.pitch, att.yaw)
            q_enu = frames.euler_to_quat(*euler)
        w_flu = frames.frd_to_flu([att.rollspeed, att.pitchspeed, att.yawspeed])
        rotors = None
        if "ACTUATOR_OUTPUT_STATUS" in m:
            rotors = np.array(m["ACTUATOR_OUTPUT_STATUS"].actuator[:4], dtype=float)
        ext = m.get("EXTENDED_SYS_STATE")
        landed = None
        if ext is not None:
            landed = _LANDED_OF_MAV.get(ext.landed_state)
        sys_status = m.get("SYS_STATUS")
        battery = None
        if sys_status is not None and sys_status.battery_remaining >= 0:
            battery = int(sys_status.battery_remaining)
        return VehicleTelemetry(
            sysid=self.sysid,
            t_sim_s=t_snap,
            p_enu_m=frames.ned_to_enu([pos.x, pos.y, pos.z]),
            v_enu_m_s=frames.ned_to_enu([pos.vx, pos.vy, pos.vz]),
            euler_rad=np.array(euler, dtype=float),
            q_wxyz=q_enu,
            w_flu_rad_s=w_flu,
            rotor_rad_s=rotors,
            armed=bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED),
            mode=mode_from_custom_mode(hb.custom_mode),
            landed_state=landed,
            system_status=int(hb.system_status),
            battery_remaining_pct=battery,
            home_amsl_m=self.home_amsl_m,
            received_wall_s=max(self._wall_pos_s, self._wall_att_s),
            p4_solve_ms=float(m["_p4"].value) if "_p4" in m else None,
        )


class SimClockEstimator:
    """Round-trip time and the map from our clock to the vehicle's simulated clock.

    Each TIMESYNC exchange gives (our send time t1, the vehicle's sim time tc, our receive
    time t4). Assuming a symmetric path, the vehicle stamped tc at our time (t1 + t4) / 2;
    the offset is the median over the last few exchanges, so one delayed answer does not
    move it. The sim clock runs ``rate`` times faster than ours (the speed-up). TIMESYNC
    alone (1 Hz) would need seconds to fit that, so the rate comes from the telemetry
    stamps (50 Hz of sim-time stamps against their receive times, slope over up to
    ``rate_window_s``) once they span ``min_rate_span_s``; before that, from TIMESYNC
    exchanges spanning as much, and before that the configured hint.
    """

    def __init__(self, window: int = 8, rate_hint: float = 1.0, min_rate_span_s: float = 0.5,
                 rate_window_s: float = 5.0) -> None:
        if window < 1 or not (math.isfinite(rate_hint) and rate_hint > 0.0):
            raise ValueError(f"SimClockEstimator needs window >= 1 and rate_hint > 0, got {window}, {rate_hint}")
        self._samples: deque[tuple[float, float, float]] = deque(maxlen=window)  # (mid_s, sim_s, rtt_s)
        self._stamps: deque[tuple[float, float]] = deque()  # (local_s, sim_s), thinned to 10 Hz
        self._rate_hint = rate_hint
        self._min_span_s = min_rate_span_s
        self._rate_window_s = rate_window_s

    def restart(self, rate_hint: float) -> None:
        """The clock's rate changed to ``rate_hint``: forget the rate fit and keep only the
        newest TIMESYNC exchange (sim time is continuous, so it still anchors the offset)."""
        if not (math.isfinite(rate_hint) and rate_hint > 0.0):
            raise ValueError(f"rate_hint must be a finite number > 0, got {rate_hint!r}")
        newest = self._samples[-1] if self._samples else None
        self._samples.clear()
        if newest is not None:
            self._samples.append(newest)
        self._stamps.clear()
        self._rate_hint = rate_hint

    def add(self, t_send_s: float, sim_s: float, t_recv_s: float) -> float:
        """Add one TIMESYNC exchange; returns its round-trip time (s)."""
        rtt = t_recv_s - t_send_s
        if rtt < 0.0 or not math.isfinite(sim_s):
            raise ValueError(f"bad TIMESYNC sample: rtt {rtt!r} s, sim {sim_s!r} s")
        self._samples.append(((t_send_s + t_recv_s) / 2.0, sim_s, rtt))
        return rtt

    def add_stamp(self, t_local_s: float, sim_s: float) -> None:
        """A telemetry sample's sim-time stamp and our receive time (for the rate)."""
        st = self._stamps
        if st and (sim_s <= st[-1][1] or t_local_s - st[-1][0] < 0.1):
            return
        st.append((t_local_s, sim_s))
        while len(st) > 2 and t_local_s - st[1][0] >= self._rate_window_s:
            st.popleft()

    @property
    def count(self) -> int:
        return len(self._samples)

    @property
    def rtt_s(self) -> float | None:
        """Median round-trip time over the window (None before the first answer)."""
        return statistics.median(s[2] for s in self._samples) if self._samples else None

    @property
    def rate(self) -> float:
        """Sim seconds per second of our clock (the speed-up): measured, else the hint."""
        st = self._stamps
        if len(st) >= 2 and st[-1][0] - st[0][0] >= self._min_span_s:
            return (st[-1][1] - st[0][1]) / (st[-1][0] - st[0][0])
        ts = self._samples
        if len(ts) >= 2 and ts[-1][0] - ts[0][0] >= self._min_span_s:
            return (ts[-1][1] - ts[0][1]) / (ts[-1][0] - ts[0][0])
        return self._rate_hint

    def sim_time_at(self, t_local_s: float) -> float | None:
        """The vehicle's simulated time (s) at our time ``t_local_s`` (None without TIMESYNC)."""
        if not self._samples:
            return None
        rate = self.rate
        offset = statistics.median(sim - rate * mid for mid, sim, _ in self._samples)
        return offset + rate * t_local_s
