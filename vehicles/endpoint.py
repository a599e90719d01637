"""One vehicle's MAVLink endpoint inside a vehicle host: its socket, peers, streams and replies.

Each vehicle of a host (:mod:`vehicles.host`) is a MAVLink system of its own, exactly as a
``mavswarm vehicle`` is: its own system id, its own UDP socket (bound to the host's address
and the vehicle's port), its own peers, streams, parameters, counters and reports. Its
simulation (plant + autopilot) lives in the host's :class:`~vehicles.fleet.Fleet`; the
host owns the clock and the one ``select`` loop, and calls :meth:`Endpoint.receive` when the
socket is readable and :meth:`Endpoint.emit_streams` when a stream is due.

Peers (:mod:`vehicles.peers`): every address that has sent a datagram in the last
``PEER_TIMEOUT_S`` (wall) gets all telemetry, up to ``MAX_PEERS`` of them, and so does every
``--out`` endpoint, always. Answers (ACKs, parameter reads, TIMESYNC, ...) go to the sender
only; events (STATUSTEXT) and parameter changes to everyone. The messages due at one
physics step go out as ONE datagram per peer (several MAVLink frames back to back, as PX4
sends them; at most ``MAX_DATAGRAM`` bytes), so a vehicle costs one ``sendto`` per peer per
20 ms rather than one per message.

Bounded work (docs/mavlink.md): per wake-up at most ``MAX_MESSAGES_PER_WAKE`` messages are
parsed (and ``MAX_DATAGRAMS_PER_WAKE`` datagrams read), per datagram at most
``MAX_MESSAGES_PER_DATAGRAM``, per sender its token bucket's worth; what is over is dropped
unparsed and counted. A parameter list goes out paced, one list in progress per sender.
With a signing key, messages that could change the vehicle must be validly signed
(:mod:`vehicles.mavlink_signing`); the others are rejected, counted and reported.

Streams are scheduled in physics steps on the absolute step grid (multiples of their
interval, so every vehicle of a swarm samples at the same simulated instants) and stamped
with simulated time; SET_MESSAGE_INTERVAL changes a stream's rate for every peer of the
vehicle (as PX4 does per MAVLink instance). Bad input is rejected, counted (SYS_STATUS
errors_* and the NAMED_VALUE_INT counters) and reported (STATUSTEXT, at most once per kind
per second), never applied.
"""

from __future__ import annotations

import logging
import math
import socket
import statistics
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from vehicles import mavlink_io as mio
from vehicles.commands import Arm, CommandResult, FlightMode, Land, SetMode, Takeoff
from vehicles.mavlink_io import mav
from vehicles.mavlink_out import COUNTERS, READS_VIEW, Snapshot, TelemetryEncoder
from vehicles.mavlink_signing import AuthProblem, SigningKey
from vehicles.param_table import TIMED_PARAM, ParamTable
from vehicles.peers import MAX_LISTS, PEER_RATE_MSGS_S, PEER_TIMEOUT_S, Addr, Peer, PeerTable
from vehicles.timebase import DT_S

if TYPE_CHECKING:
    from vehicles.host import VehicleHost

__all__ = ["DEFAULT_INTERVALS_S", "HOT_STREAMS", "Endpoint", "PEER_TIMEOUT_S", "MAX_MESSAGES_PER_DATAGRAM",
           "MAX_MESSAGES_PER_WAKE", "MAX_DATAGRAMS_PER_WAKE", "PARAM_BURST", "PARAM_PERIOD_S"]

log = logging.getLogger(__name__)

REPORT_PERIOD_S = 1.0  # at most one STATUSTEXT per kind of bad input per this (wall)
P4_WINDOW = 1024  # P4 solve times kept for the next P4_MS message (bounds memory when it is off)
MAX_DATAGRAM = 1400  # bytes: frames are packed into datagrams up to this size
MAX_DATAGRAMS_PER_WAKE = 256  # read at most this many per wake-up (a datagram over budget costs a header walk)
MAX_MESSAGES_PER_WAKE = 64  # parse and handle at most this many messages per wake-up, so physics runs on
MAX_MESSAGES_PER_DATAGRAM = 32  # the rest of a datagram is counted, not parsed
PARAM_BURST = 8  # a parameter list goes out this many values ...
PARAM_PERIOD_S = 0.01  # ... per this (wall): 52 values in ~70 ms, one list at a time per sender
_AUTH_COUNTER = {AuthProblem.UNSIGNED: "unsigned", AuthProblem.BAD_SIGNATURE: "bad_signature",
                 AuthProblem.REPLAYED: "replayed"}

# The default streams (docs/vehicles.md, "Streams"): what the formation service needs at 50 Hz
# (position and the attitude quaternion: it samples them on the 20 ms grid and predicts from
# there), the rest at the rates a ground station's displays need.
DEFAULT_INTERVALS_S = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.02,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.02,
    mav.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 0.1,
    mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 0.1,  # P4_MS: the attitude MPC's median solve time
    mav.MAVLINK_MSG_ID_NAMED_VALUE_INT: 1.0,  # the counters, 32 bits (SYS_STATUS has 16)
}
HOT_STREAMS = frozenset({mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                         mav.MAVLINK_MSG_ID_ATTITUDE})
"""Packed from the host's per-step arrays (:meth:`vehicles.host.VehicleHost.hot_values`)."""
_HOT_CLASS = {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: mav.MAVLink_local_position_ned_message,
              mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: mav.MAVLink_attitude_quaternion_message,
              mav.MAVLINK_MSG_ID_ATTITUDE: mav.MAVLink_attitude_message}


@dataclass(slots=True)
class _Stream:
    msg_id: int
    default_ticks: int
    ticks: int  # 0: disabled
    next_tick: int


@dataclass
class _Counters:
    """In :data:`vehicles.mavlink_out.COUNTERS` order; Python ints, so they never saturate."""

    malformed: int = 0
    setpoints: int = 0
    unknown: int = 0
    commands: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    dropped: int = 0
    peers_evicted: int = 0
    peers: int = 0  # not a counter: the peer table's size now

    def values(self) -> tuple[int, ...]:
        return (self.malformed, self.setpoints, self.unknown, self.commands, self.unsigned, self.bad_signature,
                self.replayed, self.dropped, self.peers_evicted, self.peers)


assert len(_Counters().values()) == len(COUNTERS)


def _ticks(interval_s: float) -> int:
    return max(1, round(interval_s / DT_S))


def _grid_after(tick: int, ticks: int) -> int:
    return -(-(tick + 1) // ticks) * ticks


class Endpoint:
    """Vehicle ``index`` of ``host``: system id ``sysid`` on the bound socket ``sock``."""

    def __init__(self, host: VehicleHost, index: int, sysid: int, sock: socket.socket, params: ParamTable,
                 outs: Sequence[Addr], origin: mio.GeoOrigin, signing: SigningKey | None = None) -> None:
        self.host, self.index, self.sysid, self.sock, self.params = host, index, sysid, sock, params
        self.port = int(sock.getsockname()[1])
        self._decoder = mio.MavlinkDecoder(sysid, params.quad, origin, signing)
        self.encoder = TelemetryEncoder(sysid, origin, signing)
        self.peers = PeerTable(outs)
        self._targets = self.peers.targets  # the same list, kept by the table
        self._controller: Peer | None = None  # who sent the last setpoint (lockstep waits for it)
        self._counters = _Counters()
        self._last_report: dict[str, float] = {}
        self._last_p4: object = None
        self._p4_solve_s: deque[float] = deque(maxlen=P4_WINDOW)
        tick = host.fleet.tick
        self._streams = [_Stream(mid, _ticks(s), _ticks(s), _grid_after(tick, _ticks(s)))
                         for mid, s in DEFAULT_INTERVALS_S.items()]
        self.next_due = min(s.next_tick for s in self._streams)  # the host reads this

    # ------------------------------------------------------------------ outbound
    def _send_frames(self, frames: list[bytes], to: Sequence[Addr] | None = None) -> None:
        """``frames`` to every peer (or to ``to``), packed into as few datagrams as fit."""
        targets = self._targets if to is None else to
        if not targets or not frames:
            return
        datagrams: list[bytes] = []
        cur: list[bytes] = []
        size = 0
        for f in frames:
            if cur and size + len(f) > MAX_DATAGRAM:
                datagrams.append(b"".join(cur))
                cur, size = [], 0
            cur.append(f)
            size += len(f)
        datagrams.append(b"".join(cur))
        for addr in targets:
            for d in datagrams:
                try:
                    self.sock.sendto(d, addr)
                except OSError as exc:  # a full buffer or a vanished route: drop, like UDP does
                    log.debug("vehicle %d: send to %s failed: %s", self.sysid, addr, exc)

    def snapshot(self, with_view: bool = True) -> Snapshot:
        """The vehicle now; ``with_view`` False leaves out the kinematic view (see READS_VIEW)."""
        h, i, c = self.host, self.index, self._counters
        ap = h.fleet.autopilots[i]
        p4_ms = 1e3 * statistics.median(self._p4_solve_s) if self._p4_solve_s else math.nan
        t = h.fleet.t_s
        return Snapshot(t, h.epoch_unix_s + t, h.fleet.view(i) if with_view else None, h.fleet.rotor_rad_s(i),
                        ap.armed, ap.mode,
                        ap.landed_state, ap.failsafe, ap.home_enu_m, h.load_permille, c.values(), p4_ms)

    def emit_streams(self, tick: int) -> None:
        """Send every stream due at ``tick`` (the host's present step), in one datagram."""
        frames: list[bytes] = []
        due = [s for s in self._streams if s.ticks and s.next_tick <= tick]
        if self._targets:  # nobody listening: encode nothing, keep the schedule
            enc, host, i = self.encoder, self.host, self.index
            snap: Snapshot | None = None
            for s in due:
                mid = s.msg_id
                if mid in HOT_STREAMS:
                    frames.append(enc.frame(_HOT_CLASS[mid], *host.hot_values(mid, i)))
                else:
                    if snap is None or (snap.view is None and mid in READS_VIEW):
                        snap = self.snapshot(any(d.msg_id in READS_VIEW for d in due))
                    frames.append(enc.encode(mid, snap))
        for s in due:
            if s.msg_id == mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
                self._p4_solve_s.clear()  # the next P4_MS is the median since this one (sent or not)
            s.next_tick = s.next_tick + s.ticks if s.next_tick + s.ticks > tick else tick + 1
        self.next_due = min([s.next_tick for s in self._streams if s.ticks] or [1 << 62])
        self._send_frames(frames)

    def after_update(self) -> None:
        """The host updated this vehicle's autopilot: record a new P4 solve, send its events."""
        ap = self.host.fleet.autopilots[self.index]
        res = ap.last_attitude_result
        if res is not self._last_p4:  # a new P4 sample (HOLD, TAKEOFF, LAND and OFFBOARD attitude run it)
            self._last_p4 = res
            if res is not None:
                self._p4_solve_s.append(res.solve_time_s)
        self.flush_events()

    def flush_events(self) -> None:
        ap = self.host.fleet.autopilots[self.index]
        events = ap.drain_events()
        if events:
            self._send_frames([f for sev, text in events for f in self.encoder.statustexts(sev, text)])
        if ap.config is not self.params.config:  # the autopilot changed its own settings (COM_OF_TIMED reset)
            changed = ap.config.timed_setpoints != self.params.config.timed_setpoints
            self.params.config = ap.config
            if changed:
                self._send_frames([self._param_frame(TIMED_PARAM)])

    def _reply(self, to: Addr, *frames: bytes) -> None:
        """An answer: to its requester only."""
        self._send_frames(list(frames), (to,))

    def _report(self, kind: str, severity: int, text: str) -> None:
        """STATUSTEXT (and a log line) at most once per kind per REPORT_PERIOD_S."""
        now = time.monotonic()
        if now - self._last_report.get(kind, -math.inf) >= REPORT_PERIOD_S:
            if len(self._last_report) > 256:  # kinds named by hostile input: keep the table small
                self._last_report.clear()
            self._last_report[kind] = now
            log.warning("vehicle %d: %s", self.sysid, text)
            self._send_frames(self.encoder.statustexts(severity, text))

    # ------------------------------------------------------------------ inbound
    def receive(self) -> None:
        """Handle what waits on the socket, within this wake-up's budget (module docstring)."""
        budget = MAX_MESSAGES_PER_WAKE
        for _ in range(MAX_DATAGRAMS_PER_WAKE):
            if budget <= 0:
                return  # the rest waits in the socket for the next wake-up
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.debug("vehicle %d: recvfrom: %s", self.sysid, exc)
                return
            now = time.monotonic()
            n_peers = len(self.peers)
            peer = self.peers.admit(addr, now)
            self._counters.peers_evicted, self._counters.peers = self.peers.evicted, len(self.peers)
            if peer is None:
                self._drop(mio.count_frames(data), "refused", f"peer table full of signed peers: {addr[0]}:{addr[1]}")
                continue
            if len(self.peers) > n_peers:
                log.info("vehicle %d: new peer %s:%d", self.sysid, *addr)
            allowance = self.peers.allowance(peer, now)
            decoded = self._decoder.decode(data, min(MAX_MESSAGES_PER_DATAGRAM, allowance))
            self.peers.spend(peer, decoded.parsed)
            budget -= decoded.parsed
            if decoded.signed:
                self.peers.signed(peer, now)
            if decoded.dropped:
                why = "datagram" if allowance > MAX_MESSAGES_PER_DATAGRAM else "rate"
                self._drop(decoded.dropped, why, f"dropped {decoded.dropped} msgs from {addr[0]}:{addr[1]}: " + (
                    f"over {MAX_MESSAGES_PER_DATAGRAM} per datagram" if why == "datagram"
                    else f"over {PEER_RATE_MSGS_S:g} msgs/s"))
            for item in decoded.items:
                self._handle(item, peer)
            self.flush_events()

    def _drop(self, n: int, kind: str, text: str) -> None:
        self._counters.dropped += n
        self._report(f"drop:{kind}", mav.MAV_SEVERITY_WARNING, f"{text} (#{self._counters.dropped})")

    def controller_alive(self, now: float, within_s: float) -> bool:
        """The peer that last sent a setpoint sent anything in the last ``within_s`` (wall)."""
        return self._controller is not None and now - self._controller.last_wall_s < within_s

    def prune_peers(self, now: float) -> None:
        stale = self.peers.prune(now)
        self._counters.peers = len(self.peers)
        for a in stale:
            log.info("vehicle %d: peer %s:%d silent for %g s: no longer served", self.sysid, *a, PEER_TIMEOUT_S)

    @property
    def n_targets(self) -> int:
        return len(self._targets)

    def _handle(self, item: Any, peer: Peer) -> None:
        c, h, i = self._counters, self.host, self.index
        fleet = h.fleet
        if isinstance(item, mio.Malformed):
            c.malformed += 1
            self._report("malformed", mav.MAV_SEVERITY_WARNING, f"malformed MAVLink: {item.reason} (#{c.malformed})")
        elif isinstance(item, mio.UnknownMessage):
            c.unknown += 1
            self._report("unknown", mav.MAV_SEVERITY_WARNING, f"unknown msg id {item.msg_id} (#{c.unknown})")
        elif isinstance(item, mio.Unauthenticated):
            name = _AUTH_COUNTER[item.problem]
            n = getattr(c, name) + 1
            setattr(c, name, n)
            self._report(f"auth:{name}", mav.MAV_SEVERITY_WARNING,
                         f"{item.problem.value} {item.what} from {item.src_sysid} rejected (#{n})")
        elif isinstance(item, mio.GcsHeartbeat):
            if item.authenticated:  # a stranger's heartbeat must not mask the real ground station's loss
                fleet.gcs_heartbeat(i)
        elif isinstance(item, mio.Setpoint):
            self._controller = peer
            ap = fleet.autopilots[i]
            pre_stream = ap.armed and ap.mode is FlightMode.HOLD  # PX4-style: stream before OFFBOARD
            reply = fleet.handle(i, item.value)
            h.changed(i)
            if reply.result is not CommandResult.ACCEPTED and not pre_stream:
                c.setpoints += 1
        elif isinstance(item, mio.BadSetpoint):
            c.setpoints += 1
            self._report(f"setpoint:{item.problem.name}", mav.MAV_SEVERITY_ERROR,
                         f"setpoint rejected: {item.reason} (#{c.setpoints})")
        elif isinstance(item, mio.CommandRequest):
            self._command(item, peer.addr)
        elif isinstance(item, mio.ParamList):
            now = time.monotonic()
            if self.peers.start_list(peer, now):
                self.pump(now)  # the first values at once, the rest paced
            else:
                self._drop(1, "param_list", f"PARAM_REQUEST_LIST from {peer.addr[0]}:{peer.addr[1]} ignored: one "
                                            f"list a second per sender, {MAX_LISTS} at once")
        elif isinstance(item, mio.ParamRead):
            self._param_read(item, peer.addr)
        elif isinstance(item, mio.ParamSet):
            self._param_set(item, peer.addr)
        elif isinstance(item, mio.TimesyncRequest):
            self._reply(peer.addr, self.encoder.timesync(int(round(fleet.t_s * 1e9)), item.ts1))
        elif isinstance(item, mio.MissionListRequest):
            self._reply(peer.addr, self.encoder.mission_count_empty(item.src_sysid, item.src_compid,
                                                                    item.mission_type))
        elif isinstance(item, mio.SetupSigning):
            c.commands += 1
            self._report("setup_signing", mav.MAV_SEVERITY_WARNING,
                         "SETUP_SIGNING refused: the key is set at start (--signing-key)")
        elif isinstance(item, mio.LegacySetMode):
            if item.mode is None:
                c.commands += 1
                self._report("mode", mav.MAV_SEVERITY_WARNING, f"SET_MODE: no mode {item.custom_mode:#x}")
            else:
                result = fleet.handle(i, SetMode(item.mode)).result
                h.changed(i)
                if result is not CommandResult.ACCEPTED:
                    c.commands += 1

    def _command(self, cmd: mio.CommandRequest, to: Addr) -> None:
        req, fleet, i = cmd.request, self.host.fleet, self.index
        follow_up: bytes | None = None
        if isinstance(req, (Arm, SetMode, Land)):
            result = mio.MAV_RESULT_OF[fleet.handle(i, req).result]
            self.host.changed(i)
        elif isinstance(req, mio.TakeoffRequest):
            result = mio.MAV_RESULT_OF[fleet.handle(i, self._takeoff(req)).result]
            self.host.changed(i)
        elif isinstance(req, mio.SetInterval):
            result = self._set_interval(req.msg_id, req.interval_us)
        elif isinstance(req, mio.GetInterval):
            result = mav.MAV_RESULT_ACCEPTED
            follow_up = self.encoder.message_interval(req.msg_id, self._interval_us(req.msg_id))
        elif isinstance(req, mio.RequestMessage):
            if self.encoder.can_encode(req.msg_id):
                result, follow_up = mav.MAV_RESULT_ACCEPTED, self.encoder.encode(req.msg_id, self.snapshot())
            else:
                result = mav.MAV_RESULT_UNSUPPORTED
        elif isinstance(req, mio.Invalid):
            result = mav.MAV_RESULT_DENIED
            self._report(f"cmd{cmd.command}", mav.MAV_SEVERITY_WARNING, f"command {cmd.command} denied: {req.reason}")
        else:  # Unsupported: clients probe for many optional commands; answer, do not shout
            log.debug("vehicle %d: command %d from %d/%d: %s", self.sysid, cmd.command, cmd.src_sysid,
                      cmd.src_compid, req.reason)
            result = mav.MAV_RESULT_UNSUPPORTED
        if result in (mav.MAV_RESULT_DENIED, mav.MAV_RESULT_FAILED):
            self._counters.commands += 1
        ack = self.encoder.command_ack(cmd.command, result, cmd.src_sysid, cmd.src_compid)
        self._reply(to, ack) if follow_up is None else self._reply(to, ack, follow_up)

    def _takeoff(self, req: mio.TakeoffRequest) -> Takeoff:
        """World-frame request -> the autopilot's altitude above where the vehicle is."""
        fleet = self.host.fleet
        z_now = float(fleet.view(self.index).p_enu_m[2])
        if req.z_enu_m is not None:
            return Takeoff(req.z_enu_m - z_now)
        if req.above_home_m is not None:
            return Takeoff(float(fleet.autopilots[self.index].home_enu_m[2]) + req.above_home_m - z_now)
        return Takeoff(None)

    # ------------------------------------------------------------------ streams
    def _stream(self, msg_id: int) -> _Stream | None:
        return next((s for s in self._streams if s.msg_id == msg_id), None)

    def _interval_us(self, msg_id: int) -> int:
        s = self._stream(msg_id)
        if s is None:
            return 0  # not available as a stream
        return -1 if s.ticks == 0 else round(s.ticks * DT_S * 1e6)

    def _set_interval(self, msg_id: int, interval_us: int) -> int:
        s = self._stream(msg_id)
        if s is None:
            return mav.MAV_RESULT_UNSUPPORTED if not self.encoder.can_encode(msg_id) else mav.MAV_RESULT_DENIED
        if interval_us == -1:
            s.ticks = 0
        else:
            s.ticks = s.default_ticks if interval_us == 0 else _ticks(interval_us * 1e-6)
            s.next_tick = _grid_after(self.host.fleet.tick, s.ticks)
        log.info("vehicle %d: stream %d: interval %s", self.sysid, msg_id,
                 "off" if not s.ticks else f"{s.ticks * DT_S * 1e3:g} ms")
        self.next_due = min((x.next_tick for x in self._streams if x.ticks), default=1 << 62)
        self.host.streams_changed()
        return mav.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ parameters
    def _param_frame(self, name: str) -> bytes:
        p = self.params
        return self.encoder.param_value(name, p.value(name), len(p), p.index(name))

    def pump(self, now: float) -> None:
        """Send the next values of every parameter list in progress that is due (host loop)."""
        if not self.peers.lists:
            return
        n = len(self.params)
        for peer in self.peers:
            k = peer.param_next
            if k is None or now < peer.param_due_wall_s:
                continue
            end = min(n, k + PARAM_BURST)
            self._send_frames([self._param_frame(self.params.name_at(j)) for j in range(k, end)], (peer.addr,))
            if end >= n:
                self.peers.end_list(peer)
            else:
                peer.param_next, peer.param_due_wall_s = end, now + PARAM_PERIOD_S

    def _param_read(self, req: mio.ParamRead, to: Addr) -> None:
        p = self.params
        if req.name is None:
            if 0 <= req.index < len(p):
                self._reply(to, self._param_frame(p.name_at(req.index)))
            else:
                self._report("param", mav.MAV_SEVERITY_WARNING, f"no parameter at index {req.index}")
        elif p.index(req.name) >= 0:
            self._reply(to, self._param_frame(req.name))
        else:
            self._report("param", mav.MAV_SEVERITY_WARNING, f"unknown parameter {req.name[:16]}")

    def _param_set(self, req: mio.ParamSet, to: Addr) -> None:
        p = self.params
        if p.index(req.name) < 0:
            self._counters.commands += 1
            self._report("param", mav.MAV_SEVERITY_WARNING, f"unknown parameter {req.name[:16]}")
            return
        try:
            p.set(req.name, req.value, running=True)
        except ValueError as exc:  # answer with the unchanged value, then say why
            self._counters.commands += 1
            self._reply(to, self._param_frame(req.name))
            self._report(f"param:{req.name}", mav.MAV_SEVERITY_WARNING, str(exc))
            return
        self.host.fleet.set_config(self.index, p.config)  # the autopilot reads these fields at use
        self.host.changed(self.index)
        if p.speedup != self.host.speedup:
            self.host.set_speedup(p.speedup)  # one clock per host: every vehicle of it follows
        log.info("vehicle %d: parameter %s = %g", self.sysid, req.name, p.value(req.name))
        self._send_frames([self._param_frame(req.name)])  # a change: everyone sees it
