"""The service side of one vehicle's MAVLink link: one UDP socket, a receive thread of its
own or a share of a :class:`~gcs.links.mavlink.hub.LinkHub`'s (heartbeat, TIMESYNC,
liveness), commands and parameters with retries (``protocol``), and setpoints. What the
receive side decodes, and when a hub: docs/mavlink.md, "The ground side".
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav

from gcs.links.mavlink.fastdecode import LAZY_MSG_IDS, Verify, decode_frame, lazy_frame
from gcs.links.mavlink.liveness import is_lost
from gcs.links.mavlink.peek import split_frames
from gcs.links.mavlink.protocol import ParamRejected, RequestProtocol
from gcs.links.mavlink.telemetry import (
    FlightMode,
    LandedState,
    SimClockEstimator,
    TelemetryStore,
    VehicleTelemetry,
    parse_flight_mode,
    px4_main_sub,
)
from gcs.links.mavlink.types import (
    CommandAck,
    CommandRejected,
    CommandTimeout,
    LinkClosed,
    LinkConfig,
    LinkError,
    LinkLost,
    LinkTimeout,
    TextChunks,
    is_real,
    text_of,
)
from vehicles import frames
from vehicles.mavlink_signing import SIGNED_FLAG, VerifyingParser, sign_outgoing, signing_timestamp
from vehicles.params import PAPER_QUAD, QuadParams

if TYPE_CHECKING:
    from gcs.links.mavlink.hub import LinkHub

__all__ = [
    "LinkConfig", "MavlinkLink", "ParamRejected", "CommandAck", "LinkError", "LinkTimeout", "LinkLost", "LinkClosed",
    "CommandRejected", "CommandTimeout", "FlightMode", "LandedState", "VehicleTelemetry",
]

log = logging.getLogger(__name__)

_FORCE_DISARM_MAGIC = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2 that overrides checks
_MAX_PACKET = 2048

#: Message ids the link never decodes: nothing in the link or its telemetry reads them
#: (``last_message`` of these stays None; ``skipped_counts`` counts them).
SKIPPED_MSG_IDS: frozenset[int] = frozenset({mav.MAVLINK_MSG_ID_SYSTEM_TIME})
_REPLY_NAMES = frozenset({"COMMAND_ACK", "PARAM_VALUE"})  # what wakes the request waiters (_replies)
# ... and what, besides a sample that advanced, wakes the telemetry waiters (_cond): connected, home, clock
_WAKING_NAMES = frozenset({"HEARTBEAT", "HOME_POSITION", "GLOBAL_POSITION_INT", "TIMESYNC"})


class MavlinkLink(RequestProtocol):
    """The service's end of one vehicle's MAVLink link. Use as a context manager."""

    def __init__(self, sysid: int, port: int, *, host: str = "127.0.0.1", bind_host: str = "127.0.0.1",
                 config: LinkConfig = LinkConfig(),
                 params: QuadParams = PAPER_QUAD,
                 on_connection_change: Callable[[int, bool], None] | None = None,
                 packet_hook: Callable[[bytes, bool], None] | None = None,
                 hub: LinkHub | None = None) -> None:
        """``packet_hook(packet, received)`` gets every raw packet the link sends (False) and every
        one from the vehicle's address (True), decoded or skipped, on the sending/receiving
        thread; it must be quick and must not raise (a .tlog writer, say). ``hub``: receive on
        the hub's thread instead of a thread of this link's own (and judge loss by its swarm clock)."""
        if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255:
            raise ValueError(f"vehicle system id must be an integer in 1..255, got {sysid!r}")
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise ValueError(f"vehicle port must be an integer in 1..65535, got {port!r}")
        if sysid == config.own_sysid:
            raise ValueError(f"the link's own system id {config.own_sysid} equals the vehicle's")
        self.sysid, self.config, self.params = sysid, config, params
        self._vehicle_addr = (socket.gethostbyname(host), port)
        self._on_change = on_connection_change
        self._packet_hook = packet_hook
        self._skip_ids: set[int] = set(SKIPPED_MSG_IDS)  # grows by ATTITUDE / GLOBAL_POSITION_INT
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((bind_host, 0))  # port 0: the OS picks a free one; the vehicle learns it
        self._sock.setblocking(False)
        self._tx = mav.MAVLink(None, srcSystem=config.own_sysid, srcComponent=config.own_compid)
        if config.signing is not None:
            sign_outgoing(self._tx, config.signing)  # pymavlink signs every frame _send packs
        self._rx = VerifyingParser(config.signing)
        self._verify: Verify | None = self._check_signed if config.signing is not None else None
        self._tx_lock = threading.Lock()
        # One lock, two wake-ups: telemetry waiters (the control thread) on _cond, command and
        # parameter waiters (a thread per vehicle during a swarm request) on _replies; so 144
        # messages a second do not wake a request thread each, a GIL hand-over each.
        lock = threading.RLock()
        self._cond = threading.Condition(lock)
        self._replies = threading.Condition(lock)
        self._telemetry = TelemetryStore(sysid)
        self._clock = SimClockEstimator(config.timesync_window, config.sim_rate_hint)
        self._acks: dict[int, mav.MAVLink_command_ack_message] = {}
        self._param_values: dict[str, mav.MAVLink_param_value_message] = {}
        self._param_lock = threading.Lock()
        self._cmd_locks: dict[int, threading.Lock] = {}
        self._pending_ts1: dict[int, float] = {}
        self._connected = False
        self._ever_connected = False
        self._closed = False
        self.tx_counts: dict[str, int] = {}
        self.rx_counts: dict[str, int] = {}  # decoded messages of our vehicle, by name
        self.skipped_counts: dict[str, int] = {}  # our vehicle's frames left undecoded, by name
        self.slow_decodes = 0  # frames the fast decoder left to pymavlink (odd, unsigned with a key, forged)
        self.command_retries = 0
        self._hb_seen = 0  # the vehicle's HEARTBEATs received
        self._hb_at_mode_cmd = 0  # ... when our last arm / mode / land command was accepted
        self.rx_unauthenticated = 0  # the vehicle's frames dropped: unsigned or badly signed (with a key)
        self._warned_signing = False
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=50)  # (wall s, MAV_SEVERITY, text)
        self._texts = TextChunks()  # chunked STATUSTEXTs being put together
        self._latest: dict[str, mav.MAVLink_message] = {}
        self._stop = threading.Event()
        self._hub = hub
        self._last_hb_sim_s = -math.inf  # the vehicle's own latest sample stamp when its last HEARTBEAT came
        self._last_rx_wall_s = -math.inf  # any datagram from the vehicle's address
        self._hb_sent_wall_s = -math.inf
        self._hb_sent_sim_s = -math.inf  # the vehicle's clock (its latest sample) when we last sent one
        self._next_hb_wall_s = -math.inf
        self._next_ts_wall_s = time.monotonic()
        self._thread: threading.Thread | None = None
        if hub is not None:
            hub.add(self)
        else:
            self._thread = threading.Thread(target=self._run, name=f"mavlink-link-{sysid}", daemon=True)
            self._thread.start()

    # ----- life cycle -----

    @property
    def local_address(self) -> tuple[str, int]:
        """Where the vehicle sees us (our socket's address)."""
        return self._sock.getsockname()

    @property
    def connected(self) -> bool:
        """True from the vehicle's first HEARTBEAT while anything of it keeps arriving (lost
        after ``LinkConfig.lost_after_s`` of silence: a time window, so lost datagrams do not
        count against it)."""
        with self._cond:
            return self._connected

    def close(self) -> None:
        """Stop the thread, close the socket; waiting calls raise LinkClosed. Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
            self._replies.notify_all()
        self._stop.set()
        if self._hub is not None:
            self._hub.remove(self)
        try:  # wake select() now rather than at its next timeout
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as waker:
                host, port = self.local_address
                waker.sendto(b"", ("127.0.0.1" if host == "0.0.0.0" else host, port))
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._sock.close()

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_connected(self, timeout_s: float) -> None:
        """Block until the vehicle's HEARTBEAT is seen; LinkTimeout if not within timeout_s."""
        self._wait(lambda: self._connected, timeout_s, f"no HEARTBEAT from vehicle {self.sysid}",
                   lost_raises=False)

    # ----- telemetry -----

    def telemetry(self) -> VehicleTelemetry | None:
        """The latest snapshot (None until heartbeat, position and attitude have arrived)."""
        with self._cond:
            return self._telemetry.snapshot()

    @property
    def telemetry_stamp_s(self) -> float:
        """The vehicle's sim time of the latest snapshot (-inf before one); no snapshot built."""
        with self._cond:
            return self._telemetry.t_sim_s

    @property
    def armed(self) -> bool | None:
        """Armed, as the vehicle's last HEARTBEAT says (None before one); cheaper than a snapshot."""
        with self._cond:
            return self._telemetry.armed

    @property
    def heartbeat_sim_s(self) -> float:
        """The vehicle's sim time (its latest sample's) when its last HEARTBEAT came (-inf before)."""
        with self._cond:
            return self._last_hb_sim_s

    @property
    def last_rx_wall_s(self) -> float:
        """When the last datagram from the vehicle's address arrived (time.monotonic())."""
        return self._last_rx_wall_s

    def wait_telemetry_after(self, t_sim_s: float, timeout_s: float) -> VehicleTelemetry:
        """Block until a snapshot newer than the vehicle's sim time t_sim_s exists; return it."""
        if not (is_real(t_sim_s) or t_sim_s == -math.inf):
            raise ValueError(f"t_sim_s must be a number, got {t_sim_s!r}")
        self._wait(lambda: self._telemetry.t_sim_s > t_sim_s, timeout_s,
                   f"no telemetry of vehicle {self.sysid} newer than t_sim = {t_sim_s} s")
        snap = self.telemetry()
        assert snap is not None
        return snap

    def telemetry_at(self, t_sim_s: float) -> VehicleTelemetry | None:
        """The sample stamped ``t_sim_s`` (on the vehicle's 50 Hz grid) if it came in the last
        ~1.3 s of messages, else None (a lost datagram, or too old)."""
        with self._cond:
            return self._telemetry.snapshot(at_s=t_sim_s)

    def last_message(self, name: str) -> mav.MAVLink_message | None:
        """The latest raw message of a type from the vehicle (e.g. "SYS_STATUS"), for diagnostics."""
        with self._cond:
            return self._latest.get(name)

    @property
    def rtt_s(self) -> float | None:
        """Median TIMESYNC round-trip time over the last few exchanges (None before one)."""
        with self._cond:
            return self._clock.rtt_s

    @property
    def timesync_count(self) -> int:
        """TIMESYNC exchanges in the estimator's window (0 until the vehicle has answered)."""
        with self._cond:
            return self._clock.count

    @property
    def sim_rate(self) -> float:
        """Measured sim seconds per wall second (the vehicles' speed-up; the hint until measured)."""
        with self._cond:
            return self._clock.rate

    def rate_changed(self, sim_rate: float) -> None:
        """The vehicle's speed-up is now ``sim_rate``: re-fit the clock from here on.

        The stamps measured at the old rate would bend the slope for the whole rate window
        (seconds of wrong heartbeat pacing and loss timeouts), so the estimator starts over
        with ``sim_rate`` as its hint, keeping only the newest TIMESYNC exchange: sim time is
        continuous across the change, so that one sample still anchors the offset."""
        if not (is_real(sim_rate) and math.isfinite(sim_rate) and sim_rate > 0.0):
            raise ValueError(f"sim rate must be a finite number > 0, got {sim_rate!r}")
        with self._cond:
            self._clock.restart(float(sim_rate))
            self._cond.notify_all()

    def sim_time_now_estimate(self) -> float | None:
        """The vehicle's simulated time now (s), from TIMESYNC (None before the first answer)."""
        with self._cond:
            return self._clock.sim_time_at(time.monotonic())

    # ----- commands -----

    @property
    def mode_settled(self) -> bool:
        """Whether the HEARTBEAT's mode and armed state can be read as the vehicle's answer to our
        last arm, mode or land command: two heartbeats have arrived since it was accepted (one
        may have left before the change, and the 1 Hz heartbeat lags an ACK)."""
        with self._cond:
            return self._hb_seen >= self._hb_at_mode_cmd + 2

    def _mode_command(self, command: int, params: Sequence[float], tries: int | None = None) -> CommandAck:
        ack = self.command_long(command, params, tries=tries)
        with self._cond:
            self._hb_at_mode_cmd = self._hb_seen
        return ack

    def arm(self, tries: int | None = None) -> CommandAck:
        return self._mode_command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], tries=tries)

    def disarm(self, force: bool = False) -> CommandAck:
        return self._mode_command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0.0, _FORCE_DISARM_MAGIC if force else 0.0])

    def set_mode(self, mode: FlightMode | str, tries: int | None = None) -> CommandAck:
        """MAV_CMD_DO_SET_MODE with PX4's (main, sub) custom mode; a name like "offboard" works."""
        main, sub = px4_main_sub(parse_flight_mode(mode))
        return self._mode_command(mav.MAV_CMD_DO_SET_MODE, [float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                                                            float(main), float(sub)], tries=tries)

    def takeoff(self, altitude_m: float) -> CommandAck:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home, yaw unchanged (param4 NaN).

        param7 is an AMSL altitude (as in PX4), so the link adds the home altitude seen in
        HOME_POSITION / GLOBAL_POSITION_INT, waiting for one as long as a command would
        (LinkTimeout if none comes).
        """
        if not is_real(altitude_m) or altitude_m <= 0.0:
            raise ValueError(f"takeoff altitude must be a finite number > 0 m, got {altitude_m!r}")
        self._wait(lambda: self._telemetry.home_amsl_m is not None,
                   self.config.command_timeout_s * self.config.command_tries,
                   f"no home altitude (HOME_POSITION / GLOBAL_POSITION_INT) from vehicle {self.sysid}")
        with self._cond:
            home_amsl_m = self._telemetry.home_amsl_m
        assert home_amsl_m is not None  # checked above
        return self._mode_command(mav.MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, math.nan, math.nan, math.nan,
                                                            home_amsl_m + float(altitude_m)])

    def land(self, tries: int | None = None) -> CommandAck:
        return self._mode_command(mav.MAV_CMD_NAV_LAND, [0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan],
                                  tries=tries)

    def set_message_interval(self, msg_id: int, hz: float, tries: int | None = None) -> CommandAck:
        """Stream ``msg_id`` at ``hz`` (0 stops it; negative is a ValueError)."""
        if not is_real(hz) or hz < 0.0:
            raise ValueError(f"message rate must be a finite number >= 0 Hz, got {hz!r}")
        interval_us = -1.0 if hz == 0.0 else 1e6 / hz
        return self.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, [float(msg_id), interval_us], tries=tries)

    # ----- setpoints -----

    def send_rotor_speeds(self, omega_rad_s: Sequence[float] | np.ndarray,
                          apply_at_s: float | None = None) -> mav.MAVLink_message:
        """SET_ACTUATOR_CONTROL_TARGET group 0, controls[i] = Omega_i / Omega_max (rotors 1..4).

        ``apply_at_s``: the vehicle's simulated time to apply it at, sent as ``time_usec``
        (a vehicle with COM_OF_TIMED = 1 waits for it); None sends 0, "no timestamp".
        Returns the message (:meth:`resend` sends it again, signed anew)."""
        w = np.asarray(omega_rad_s, dtype=float)
        lo, hi = self.params.omega_min_rad_s, self.params.omega_max_rad_s
        if w.shape != (4,):
            raise ValueError("rotor speeds must be 4 values (rotors 1 front, 2 right, 3 back, 4 left), "
                             f"got shape {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < lo) or np.any(w > hi):
            raise ValueError(f"rotor speeds must be finite and in [{lo}, {hi}] rad/s, got {w.tolist()}")
        controls = [float(v) / hi for v in w] + [0.0] * 4
        return self.resend(self._tx.set_actuator_control_target_encode(
            _stamp(apply_at_s, 1_000_000), 0, self.sysid, self.config.vehicle_compid, controls))

    def send_attitude(self, q_wxyz_enu_flu: Sequence[float] | np.ndarray, thrust_n: float,
                      apply_at_s: float | None = None) -> mav.MAVLink_message:
        """SET_ATTITUDE_TARGET: attitude (FLU->ENU, unit wxyz) as NED->FRD, thrust F / F_max;
        ``apply_at_s`` as for :meth:`send_rotor_speeds` (sent as ``time_boot_ms``). Returns
        the message, as :meth:`send_rotor_speeds` does."""
        q = np.asarray(q_wxyz_enu_flu, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise ValueError(f"attitude must be a finite unit quaternion (w, x, y, z), got {q.tolist()}")
        f_max = self.params.thrust_max_n
        if not is_real(thrust_n) or not 0.0 <= thrust_n <= f_max:
            raise ValueError(f"thrust must be a finite number in [0, {f_max:.3f}] N, got {thrust_n!r}")
        q_ned = frames.quat_enu_flu_to_ned_frd(q / np.linalg.norm(q))
        ignore_rates = (mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                        | mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                        | mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
        return self.resend(self._tx.set_attitude_target_encode(
            _stamp(apply_at_s, 1000) & 0xFFFFFFFF, self.sysid, self.config.vehicle_compid, ignore_rates,
            [float(c) for c in q_ned], 0.0, 0.0, 0.0, float(thrust_n) / f_max))

    def resend(self, msg: mav.MAVLink_message) -> mav.MAVLink_message:
        """Send a setpoint message once more (packed with a new sequence number and signature):
        a keep-alive or a copy costs no conversion of its values again."""
        self._check_open()
        self._send(msg)
        return msg

    # ----- internals -----

    def _check_open(self) -> None:
        """Setpoints are fire-and-forget (a lost vehicle may come back), but not after close()."""
        if self._closed:
            raise LinkClosed(f"link to vehicle {self.sysid} is closed")

    def _send(self, msg: mav.MAVLink_message) -> None:
        with self._tx_lock:
            if self._tx.signing.sign_outgoing:  # a timestamp never behind the clock (docs/mavlink.md)
                self._tx.signing.timestamp = max(self._tx.signing.timestamp, signing_timestamp())
            buf = msg.pack(self._tx)
            name = msg.get_type()
            self.tx_counts[name] = self.tx_counts.get(name, 0) + 1
        try:
            self._sock.sendto(buf, self._vehicle_addr)
        except OSError as e:  # e.g. closed socket; the vehicle is simply not reached
            log.debug("vehicle %d: send %s failed: %s", self.sysid, name, e)
        if self._packet_hook is not None:
            self._packet_hook(bytes(buf), False)

    def _check_usable(self, lost_raises: bool) -> None:
        """Raise if a waiter should give up (call with self._cond held)."""
        if self._closed:
            raise LinkClosed(f"link to vehicle {self.sysid} is closed")
        if lost_raises and self._ever_connected and not self._connected:
            raise LinkLost(f"vehicle {self.sysid}: nothing received for more than {self._lost_after_s():.1f} s")

    def _wait(self, ready: Callable[[], bool], timeout_s: float, what: str, lost_raises: bool = True) -> None:
        if not is_real(timeout_s) or timeout_s < 0.0:
            raise ValueError(f"timeout_s must be a number >= 0, got {timeout_s!r}")
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not ready():
                self._check_usable(lost_raises)
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    raise LinkTimeout(f"{what} within {timeout_s} s")
                self._cond.wait(remaining)

    def _run(self) -> None:
        """The link's own receive thread (no hub): read, and run the timers when due."""
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = max(0.0, self._service_timers(now) - now)
            try:
                readable, _, _ = select.select([self._sock], [], [], min(timeout, 0.5) + 1e-3)
            except (OSError, ValueError):
                break
            if readable:
                self._drain()

    def _service_timers(self, now: float) -> float:
        """Send HEARTBEAT / TIMESYNC when due and watch liveness; returns when next to look."""
        # Re-planned every pass: once the sim rate is measured the period shrinks at once. Never
        # slower than the hint says: a vehicle that stalls (lockstep) makes the measured rate dip,
        # and heartbeats paced by that dip would starve its ground-station-loss failsafe.
        period = max(0.02, self.config.heartbeat_period_sim_s / max(self._clock.rate, self.config.sim_rate_hint))
        if now >= self._hb_sent_wall_s + period:
            self._send_heartbeat(now)
        self._next_hb_wall_s = self._hb_sent_wall_s + period
        if now >= self._next_ts_wall_s:
            self._send_timesync(now)
            self._next_ts_wall_s = now + self.config.timesync_period_s
        self._check_liveness(now)
        wake = min(self._next_hb_wall_s, self._next_ts_wall_s)
        if self._connected:  # also wake when the vehicle would count as lost
            wake = min(wake, max(now + 0.05, self._last_rx_wall_s + self._lost_after_s()))
        return wake

    def _send_heartbeat(self, now: float) -> None:
        self._send(self._tx.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mav.MAV_STATE_ACTIVE))
        self._hb_sent_wall_s, self._hb_sent_sim_s = now, self._telemetry.t_sim_s

    def _drain(self) -> None:
        """Read what came; and a HEARTBEAT whenever the vehicle's own clock ran a heartbeat period
        past our last one (its GCS-loss failsafe counts its sim time: a host catching up after a
        stall runs many sim seconds in one wall second)."""
        try:
            self._drain_socket()
        finally:
            if self._telemetry.t_sim_s - self._hb_sent_sim_s >= self.config.heartbeat_period_sim_s \
                    and not self._closed:
                self._send_heartbeat(time.monotonic())

    def _drain_socket(self) -> None:
        while True:
            try:
                data, addr = self._sock.recvfrom(_MAX_PACKET)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # ICMP port unreachable and the like: the vehicle is not up (yet)
                log.debug("vehicle %d: receive error %s", self.sysid, e)
                return
            if addr != self._vehicle_addr or not data:
                continue
            now = self._last_rx_wall_s = time.monotonic()
            frames = split_frames(data)
            if frames is None:  # not whole MAVLink frames: pymavlink sorts it out, as always
                for msg in self._rx.parse_datagram(data):
                    if self._packet_hook is not None and msg.get_type() != "BAD_DATA":
                        self._packet_hook(bytes(msg.get_msgbuf()), True)
                    self._handle(msg, now)
                continue
            for f in frames:
                packet = data if len(frames) == 1 else data[f.start:f.end]
                if self._packet_hook is not None:
                    self._packet_hook(packet, True)
                if f.sysid != self.sysid:  # _handle would drop it
                    continue
                if f.msgid in self._skip_ids:
                    name = mav.mavlink_map[f.msgid].msgname
                    self.skipped_counts[name] = self.skipped_counts.get(name, 0) + 1
                    continue
                # pymavlink only for what the fast decoder leaves (v1, bad CRC; with signing configured,
                # a frame unsigned or not passing the verifier's check, which pymavlink then repeats)
                # (the hot streams: decoded only when read)
                fast = lazy_frame(data, f.start, f.end, self._verify) if f.msgid in LAZY_MSG_IDS else \
                    decode_frame(data, f.start, f.end, self._verify)
                if fast is None:
                    self.slow_decodes += 1
                for msg in [fast] if fast is not None else self._rx.parse_datagram(packet):
                    self._handle(msg, now)

    def _handle(self, msg: mav.MAVLink_message, now: float) -> None:
        name = msg.get_type()
        if name == "BAD_DATA" or msg.get_srcSystem() != self.sysid:
            return
        if not self._authentic(msg):
            return
        self.rx_counts[name] = self.rx_counts.get(name, 0) + 1
        became_connected = False
        text = self._texts.add(msg) if name == "STATUSTEXT" else None
        with self._cond:
            if name == "HEARTBEAT":
                if msg.type == mav.MAV_TYPE_GCS:
                    return
                self._last_hb_sim_s = self._telemetry.t_sim_s
                self._hb_seen += 1
                became_connected = not self._connected
                if became_connected:  # (again): decode everything until redundancy is seen anew
                    self._skip_ids = set(SKIPPED_MSG_IDS)
                self._connected = self._ever_connected = True
            if name == "COMMAND_ACK":
                if msg.target_system in (0, self.config.own_sysid):
                    self._acks[msg.command] = msg
            elif name == "PARAM_VALUE":
                self._param_values[text_of(msg.param_id)] = msg
            elif name == "TIMESYNC":
                self._on_timesync(msg, now)
            elif text is not None:
                self.statustexts.append((now, int(msg.severity), text))
            self._latest[name] = msg
            advanced = self._telemetry.update(msg, now)
            if advanced and name == "LOCAL_POSITION_NED":
                self._clock.add_stamp(now, msg.time_boot_ms / 1000.0)
                if self._hub is not None:
                    self._hub.note_sim_time(msg.time_boot_ms / 1000.0)
            elif advanced and name == "ATTITUDE_QUATERNION":  # a valid one: ATTITUDE is redundant
                self._skip_ids.add(mav.MAVLINK_MSG_ID_ATTITUDE)
            elif name in ("HOME_POSITION", "GLOBAL_POSITION_INT") and self._telemetry.home_amsl_m is not None:
                self._skip_ids.add(mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
            if name in _REPLY_NAMES:
                self._replies.notify_all()
            elif advanced or name in _WAKING_NAMES:
                self._cond.notify_all()
        if text is not None:
            level = logging.WARNING if msg.severity <= mav.MAV_SEVERITY_WARNING else logging.INFO
            log.log(level, "vehicle %d says: %s", self.sysid, text)
        if became_connected:
            log.info("vehicle %d connected (from %s:%d)", self.sysid, *self._vehicle_addr)
            self._notify(True)

    def _check_signed(self, frame: bytes) -> bool:
        """A signed frame's signature and timestamp, by the verifier's own check (fast path)."""
        return self._rx.check_signature(frame, frame[5], frame[6])

    def _authentic(self, msg: mav.MAVLink_message) -> bool:
        """With a key only the vehicle's validly signed frames count (one warning says why not)."""
        problem, keyed = self._rx.problem(msg), self._rx.keyed
        if problem is not None:
            self.rx_unauthenticated += 1
        if not self._ever_connected and not self._warned_signing and (  # (once connected: hostile input)
                problem is not None or (not keyed and msg.get_header().incompat_flags & SIGNED_FLAG)):
            self._warned_signing = True
            log.warning("vehicle %d: its MAVLink is %s but this link %s: give both the same --signing-key, or "
                        "run both open", self.sysid, problem.value if problem else "signed",
                        "signs" if keyed else "does not")
        return problem is None

    def _send_timesync(self, now: float) -> None:
        ts1 = time.monotonic_ns()
        with self._cond:
            self._pending_ts1[ts1] = now
            for old in [k for k, t in self._pending_ts1.items() if now - t > 10.0]:
                del self._pending_ts1[old]
        self._send(self._tx.timesync_encode(0, ts1))

    def _on_timesync(self, msg: mav.MAVLink_timesync_message, now: float) -> None:
        """An answer to ours (ts1 echoed, tc1 = vehicle sim ns), or a request to answer."""
        if msg.tc1 == 0:  # the vehicle asks for our clock
            self._send(self._tx.timesync_encode(time.monotonic_ns(), msg.ts1))
            return
        if self._pending_ts1.pop(msg.ts1, None) is None:
            return
        self._clock.add(msg.ts1 / 1e9, msg.tc1 / 1e9, time.monotonic_ns() / 1e9)

    def _lost_after_s(self) -> float:
        """Wall seconds of silence (no frame at all) that make the vehicle lost (call with _cond held)."""
        return max(self.config.lost_after_s, 2.5 / self._clock.rate)

    def _check_liveness(self, now: float) -> None:
        swarm_sim_s = self._hub.swarm_sim_s if self._hub is not None else None
        if self._connected and now - self._last_rx_wall_s > self._lost_after_s():
            self._drain()  # (on the receiving thread) after a starved spell, read what came meanwhile first
            swarm_sim_s = self._hub.swarm_sim_s if self._hub is not None else None
        with self._cond:
            own_sim_s = max(self._last_hb_sim_s, self._telemetry.t_sim_s)
            quiet_s = now - self._last_rx_wall_s
            lost = self._connected and is_lost(quiet_s, self._lost_after_s(), own_sim_s, swarm_sim_s,
                                               self.config, quiet_s)
            if lost:
                self._connected = False
                self._cond.notify_all()
                self._replies.notify_all()
        if lost:
            log.warning("vehicle %d lost: nothing received for %.1f s", self.sysid, now - self._last_rx_wall_s)
            self._notify(False)

    def _notify(self, connected: bool) -> None:
        if self._on_change is None:
            return
        try:
            self._on_change(self.sysid, connected)
        except Exception:  # a faulty callback must not kill the receive thread
            log.exception("vehicle %d: connection callback failed", self.sysid)


def _stamp(t_s: float | None, per_s: int) -> int:
    """A setpoint's time field: ``t_s`` in units of 1/per_s s, or 0 (none)."""
    if t_s is None:
        return 0
    if not is_real(t_s) or t_s <= 0.0:
        raise ValueError(f"apply_at_s must be a finite time > 0 s, got {t_s!r}")
    return int(round(t_s * per_s))
