"""The service side of one vehicle's MAVLink link (DESIGN.md section 3).

One ``MavlinkLink`` per vehicle: its own UDP socket bound to 127.0.0.1:0, MAVLink 2 over
pymavlink's common dialect, and ONE receive thread that blocks in ``select`` (no busy
loop). The same thread sends our HEARTBEAT once per second of the vehicle's SIMULATED time
(so the vehicle learns our address and its GCS-lost failsafe, which counts sim time, stays
quiet at any speed-up), a 1 Hz TIMESYNC, and notices when the vehicle's heartbeat stops. A thread per link rather than one selector for all links: 20+ threads
that sleep in ``select`` cost nothing measurable, a slow callback or a burst on one link
cannot delay another, and a link can be created and closed on its own (the service adds
and drops vehicles at run time) without a shared loop to register with.

Callers (the service's control thread, the web panel) send commands and setpoints from
their own threads; one lock serialises packing (pymavlink's sequence number is not
thread-safe), and a condition variable wakes whoever waits for an ACK or a telemetry sample.

Commands follow MAVLink's command protocol: COMMAND_LONG, wait for the COMMAND_ACK of the
same command id, resend with ``confirmation`` + 1 on timeout; MAV_RESULT_IN_PROGRESS stops
the resending and extends the wait. Every wait gives up with ``LinkLost`` as soon as a
connected vehicle falls silent, rather than waiting forever.

Receiving is the link's main cost (pymavlink decodes in pure Python, ~85 us a message, and a
vehicle streams ~180 a second), so the receive thread reads each frame's system and message
id from its header (``gcs.links.mavlink_peek``) and decodes only what the link uses: never
``SKIPPED_MSG_IDS``, ATTITUDE once a valid ATTITUDE_QUATERNION has arrived (the same attitude
and stamp, and the snapshot prefers the quaternion), GLOBAL_POSITION_INT once the home
altitude is known (its only use), nor frames of another system id (dropped anyway). The
vehicle's streams are left as they are: SET_MESSAGE_INTERVAL would change them for every
ground station on the vehicle. ``packet_hook`` still sees every packet raw (the .tlog).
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
from typing import Callable, Sequence

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from gcs.links.mavlink_types import (  # noqa: E402
    CommandAck, CommandRejected, CommandTimeout, LinkClosed, LinkConfig, LinkError, LinkLost, LinkTimeout,
    enum_name, is_real, text_of,
)
from gcs.links.mavlink_peek import split_frames  # noqa: E402
from gcs.links.mavlink_telemetry import (  # noqa: E402
    FlightMode, LandedState, SimClockEstimator, TelemetryStore, VehicleTelemetry, parse_flight_mode, px4_main_sub,
)
from vehicles import frames  # noqa: E402
from vehicles.params import PAPER_QUAD, QuadParams  # noqa: E402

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


class ParamRejected(LinkError):
    """The vehicle answered a PARAM_SET with a value other than the one asked for (it refused)."""


class MavlinkLink:
    """The service's end of one vehicle's MAVLink link. Use as a context manager."""

    def __init__(self, sysid: int, port: int, *, host: str = "127.0.0.1", bind_host: str = "127.0.0.1",
                 config: LinkConfig = LinkConfig(),
                 params: QuadParams = PAPER_QUAD,
                 on_connection_change: Callable[[int, bool], None] | None = None,
                 packet_hook: Callable[[bytes, bool], None] | None = None) -> None:
        """``packet_hook(packet, received)`` gets every raw packet the link sends (False) and every
        one from the vehicle's address (True), decoded or skipped, on the sending/receiving
        thread; it must be quick and must not raise (a .tlog writer, say)."""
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
        self._rx = mav.MAVLink(None)
        self._rx.robust_parsing = True
        self._tx_lock = threading.Lock()
        self._cond = threading.Condition()
        self._telemetry = TelemetryStore(sysid)
        self._clock = SimClockEstimator(config.timesync_window, config.sim_rate_hint)
        self._acks: dict[int, mav.MAVLink_command_ack_message] = {}
        self._param_values: dict[str, mav.MAVLink_param_value_message] = {}
        self._param_lock = threading.Lock()
        self._cmd_locks: dict[int, threading.Lock] = {}
        self._pending_ts1: dict[int, float] = {}
        self._connected = False
        self._ever_connected = False
        self._last_hb_wall_s = -math.inf
        self._closed = False
        self.tx_counts: dict[str, int] = {}
        self.rx_counts: dict[str, int] = {}  # decoded messages of our vehicle, by name
        self.skipped_counts: dict[str, int] = {}  # our vehicle's frames left undecoded, by name
        self.command_retries = 0
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=50)  # (wall s, MAV_SEVERITY, text)
        self._latest: dict[str, mav.MAVLink_message] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"mavlink-link-{sysid}", daemon=True)
        self._thread.start()

    # ----- life cycle -----

    @property
    def local_address(self) -> tuple[str, int]:
        """Where the vehicle sees us (our socket's address)."""
        return self._sock.getsockname()

    @property
    def connected(self) -> bool:
        """True while the vehicle's HEARTBEAT keeps arriving."""
        with self._cond:
            return self._connected

    def close(self) -> None:
        """Stop the thread, close the socket; waiting calls raise LinkClosed. Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self._stop.set()
        try:  # wake select() now rather than at its next timeout
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as waker:
                host, port = self.local_address
                waker.sendto(b"", ("127.0.0.1" if host == "0.0.0.0" else host, port))
        except OSError:
            pass
        self._thread.join(timeout=5.0)
        self._sock.close()

    def __enter__(self) -> "MavlinkLink":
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

    def command_long(self, command: int, params: Sequence[float] = (), *,
                     timeout_s: float | None = None, tries: int | None = None) -> CommandAck:
        """Send COMMAND_LONG and wait for its final ACK, resending on timeout.

        Raises CommandRejected on a final result other than ACCEPTED, CommandTimeout after
        ``tries`` unanswered sends, LinkLost if the vehicle falls silent meanwhile.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        timeout_s, tries = self._retry_policy(timeout_s, tries)
        with self._cond:
            lock = self._cmd_locks.setdefault(command, threading.Lock())
        with lock:  # MAVLink allows one outstanding command per id and target
            with self._cond:
                self._check_usable(lost_raises=True)
                self._acks.pop(command, None)
            t0 = time.monotonic()
            attempts = 0
            while attempts < tries:
                if attempts:
                    self.command_retries += 1
                    log.info("vehicle %d: %s unanswered, retry %d", self.sysid,
                             enum_name("MAV_CMD", command), attempts)
                self._send(self._tx.command_long_encode(self.sysid, self.config.vehicle_compid, command,
                                                        min(attempts, 255), *p))
                attempts += 1
                ack = self._await_ack(command, timeout_s)
                if ack is None:
                    continue
                if ack.result == mav.MAV_RESULT_ACCEPTED:
                    return CommandAck(command, ack.result, attempts, time.monotonic() - t0)
                raise CommandRejected(command, ack.result)
            raise CommandTimeout(command, attempts)

    def _await_ack(self, command: int, timeout_s: float) -> mav.MAVLink_command_ack_message | None:
        """The final ACK of ``command`` within timeout_s (IN_PROGRESS extends it), or None."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                ack = self._acks.pop(command, None)
                if ack is not None:
                    if ack.result != mav.MAV_RESULT_IN_PROGRESS:
                        return ack
                    deadline = time.monotonic() + self.config.in_progress_timeout_s
                self._check_usable(lost_raises=True)
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    return None
                self._cond.wait(remaining)

    def set_param(self, name: str, value: float, timeout_s: float | None = None,
                  tries: int | None = None) -> float:
        """PARAM_SET ``name`` = ``value`` and wait for the vehicle's PARAM_VALUE of it, resending
        on timeout like commands. Returns the value the vehicle reports; raises ParamRejected if
        it reports another one (it refused and says why in a STATUSTEXT), LinkTimeout after
        ``tries`` unanswered sends, LinkLost if the vehicle falls silent meanwhile."""
        if not isinstance(name, str) or not 1 <= len(name) <= 16 or not name.isascii():
            raise ValueError(f"parameter name must be 1..16 ASCII characters, got {name!r}")
        if not is_real(value) or not math.isfinite(value):
            raise ValueError(f"parameter {name} needs a finite number, got {value!r}")
        timeout_s, tries = self._retry_policy(timeout_s, tries)
        wanted = float(np.float32(value))  # REAL32 on the wire
        with self._param_lock:
            for attempt in range(tries):
                with self._cond:
                    self._check_usable(lost_raises=True)
                    self._param_values.pop(name, None)
                if attempt:
                    self.command_retries += 1
                    log.info("vehicle %d: PARAM_SET %s unanswered, retry %d", self.sysid, name, attempt)
                self._send(self._tx.param_set_encode(self.sysid, self.config.vehicle_compid, name.encode(),
                                                     wanted, mav.MAV_PARAM_TYPE_REAL32))
                deadline = time.monotonic() + timeout_s
                with self._cond:
                    while name not in self._param_values:
                        self._check_usable(lost_raises=True)
                        remaining = deadline - time.monotonic()
                        if remaining <= 0.0:
                            break
                        self._cond.wait(remaining)
                    got = self._param_values.get(name)
                if got is None:
                    continue
                if float(np.float32(got.param_value)) != wanted:
                    raise ParamRejected(f"vehicle {self.sysid} kept {name} = {got.param_value:g} "
                                        f"(asked for {value:g})")
                return float(got.param_value)
            raise LinkTimeout(f"vehicle {self.sysid}: no PARAM_VALUE for {name} after {tries} PARAM_SETs")

    def arm(self) -> CommandAck:
        return self.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1.0])

    def disarm(self, force: bool = False) -> CommandAck:
        return self.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0.0, _FORCE_DISARM_MAGIC if force else 0.0])

    def set_mode(self, mode: FlightMode | str) -> CommandAck:
        """MAV_CMD_DO_SET_MODE with PX4's (main, sub) custom mode; a name like "offboard" works."""
        main, sub = px4_main_sub(parse_flight_mode(mode))
        return self.command_long(mav.MAV_CMD_DO_SET_MODE, [float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                                                           float(main), float(sub)])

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
        return self.command_long(mav.MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, math.nan, math.nan, math.nan,
                                                           home_amsl_m + float(altitude_m)])

    def land(self) -> CommandAck:
        return self.command_long(mav.MAV_CMD_NAV_LAND, [0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan])

    def set_message_interval(self, msg_id: int, hz: float) -> CommandAck:
        """Stream ``msg_id`` at ``hz`` (0 stops it; negative is a ValueError)."""
        if not is_real(hz) or hz < 0.0:
            raise ValueError(f"message rate must be a finite number >= 0 Hz, got {hz!r}")
        interval_us = -1.0 if hz == 0.0 else 1e6 / hz
        return self.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, [float(msg_id), interval_us])

    # ----- setpoints -----

    def send_rotor_speeds(self, omega_rad_s: Sequence[float], apply_at_s: float | None = None) -> None:
        """SET_ACTUATOR_CONTROL_TARGET group 0, controls[i] = Omega_i / Omega_max (rotors 1..4).

        ``apply_at_s``: the vehicle's simulated time to apply it at, sent as ``time_usec``
        (a vehicle with COM_OF_TIMED = 1 waits for it); None sends 0, "no timestamp"."""
        w = np.asarray(omega_rad_s, dtype=float)
        lo, hi = self.params.omega_min_rad_s, self.params.omega_max_rad_s
        if w.shape != (4,):
            raise ValueError(f"rotor speeds must be 4 values (rotors 1 front, 2 right, 3 back, 4 left), got shape {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < lo) or np.any(w > hi):
            raise ValueError(f"rotor speeds must be finite and in [{lo}, {hi}] rad/s, got {w.tolist()}")
        controls = [float(v) / hi for v in w] + [0.0] * 4
        self._check_open()
        self._send(self._tx.set_actuator_control_target_encode(
            _stamp(apply_at_s, 1_000_000), 0, self.sysid, self.config.vehicle_compid, controls))

    def send_attitude(self, q_wxyz_enu_flu: Sequence[float], thrust_n: float,
                      apply_at_s: float | None = None) -> None:
        """SET_ATTITUDE_TARGET: attitude (FLU->ENU, unit wxyz) as NED->FRD, thrust F / F_max;
        ``apply_at_s`` as for :meth:`send_rotor_speeds` (sent as ``time_boot_ms``)."""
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
        self._check_open()
        self._send(self._tx.set_attitude_target_encode(
            _stamp(apply_at_s, 1000) & 0xFFFFFFFF, self.sysid, self.config.vehicle_compid, ignore_rates,
            [float(c) for c in q_ned], 0.0, 0.0, 0.0, float(thrust_n) / f_max))

    # ----- internals -----

    def _retry_policy(self, timeout_s: float | None, tries: int | None) -> tuple[float, int]:
        """A request's (timeout per try, tries): the given ones, else the link's config."""
        timeout_s = self.config.command_timeout_s if timeout_s is None else timeout_s
        tries = self.config.command_tries if tries is None else tries
        if not is_real(timeout_s) or timeout_s <= 0.0 or isinstance(tries, bool) or not isinstance(tries, int) \
                or tries < 1:
            raise ValueError(f"need timeout_s > 0 and tries >= 1, got {timeout_s!r}, {tries!r}")
        return float(timeout_s), tries

    def _check_open(self) -> None:
        """Setpoints are fire-and-forget (a lost vehicle may come back), but not after close()."""
        if self._closed:
            raise LinkClosed(f"link to vehicle {self.sysid} is closed")

    def _send(self, msg: mav.MAVLink_message) -> None:
        with self._tx_lock:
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
            raise LinkLost(f"vehicle {self.sysid}: no HEARTBEAT for more than {self._lost_after_s():.1f} s")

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
        """The receive thread: read, send heartbeat/timesync when due, watch liveness."""
        last_hb = -math.inf
        next_ts = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            # Re-planned every pass: once the sim rate is measured the period shrinks at once.
            next_hb = last_hb + max(0.02, self.config.heartbeat_period_sim_s / self._clock.rate)
            if now >= next_hb:
                self._send(self._tx.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                                     mav.MAV_STATE_ACTIVE))
                last_hb = now
                next_hb = now + max(0.02, self.config.heartbeat_period_sim_s / self._clock.rate)
            if now >= next_ts:
                self._send_timesync(now)
                next_ts = now + self.config.timesync_period_s
            self._check_liveness(now)
            wake = min(next_hb, next_ts)
            if self._connected:  # also wake when the vehicle would count as lost
                wake = min(wake, self._last_hb_wall_s + self._lost_after_s())
            timeout = max(0.0, wake - now)
            try:
                readable, _, _ = select.select([self._sock], [], [], min(timeout, 0.5) + 1e-3)
            except (OSError, ValueError):
                break
            if readable:
                self._drain()

    def _drain(self) -> None:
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
            now = time.monotonic()
            frames = split_frames(data)
            if frames is None:  # not whole MAVLink frames: pymavlink sorts it out, as always
                for msg in self._rx.parse_buffer(data) or []:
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
                for msg in self._rx.parse_buffer(packet) or []:
                    self._handle(msg, now)

    def _handle(self, msg: mav.MAVLink_message, now: float) -> None:
        name = msg.get_type()
        if name == "BAD_DATA" or msg.get_srcSystem() != self.sysid:
            return
        self.rx_counts[name] = self.rx_counts.get(name, 0) + 1
        became_connected = False
        with self._cond:
            if name == "HEARTBEAT":
                if msg.type == mav.MAV_TYPE_GCS:
                    return
                self._last_hb_wall_s = now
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
            elif name == "STATUSTEXT":
                self.statustexts.append((now, int(msg.severity), text_of(msg.text)))
            self._latest[name] = msg
            advanced = self._telemetry.update(msg, now)
            if advanced and name == "LOCAL_POSITION_NED":
                self._clock.add_stamp(now, msg.time_boot_ms / 1000.0)
            elif advanced and name == "ATTITUDE_QUATERNION":  # a valid one: ATTITUDE is redundant
                self._skip_ids.add(mav.MAVLINK_MSG_ID_ATTITUDE)
            elif name in ("HOME_POSITION", "GLOBAL_POSITION_INT") and self._telemetry.home_amsl_m is not None:
                self._skip_ids.add(mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
            self._cond.notify_all()
        if name == "STATUSTEXT":
            level = logging.WARNING if msg.severity <= mav.MAV_SEVERITY_WARNING else logging.INFO
            log.log(level, "vehicle %d says: %s", self.sysid, text_of(msg.text))
        if became_connected:
            log.info("vehicle %d connected (from %s:%d)", self.sysid, *self._vehicle_addr)
            self._notify(True)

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
        """Wall seconds of heartbeat silence that make the vehicle lost (call with _cond held)."""
        return max(self.config.lost_after_s, 2.5 / self._clock.rate)

    def _check_liveness(self, now: float) -> None:
        with self._cond:
            lost = self._connected and now - self._last_hb_wall_s > self._lost_after_s()
            if lost:
                self._connected = False
                self._cond.notify_all()
        if lost:
            log.warning("vehicle %d lost: no HEARTBEAT for %.1f s", self.sysid, now - self._last_hb_wall_s)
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
