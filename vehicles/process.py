"""One vehicle process (``mavswarm vehicle``): it owns simulated time and runs the loop.

Physics runs at a fixed 250 Hz (``DT_S`` = 4 ms). Why 250 Hz: 4 ms is 0.13 of the 30 ms
rotor lag of the rigid-body model (the fastest dynamics either model has), where RK4's
local error (~ (dt/tau)^5 / 120) is negligible; and 250 Hz divides into the 50 Hz telemetry
streams (every 5th step) and the attitude MPC's 20 ms sample (also 5 steps), so every
stream and every controller sample falls exactly on a physics step.

Time. Simulated time is ``t = (wall - epoch) * speedup``; a swarm passes one ``--epoch`` so
all its vehicles share one clock. The vehicle starts at the step the clock is at (a late
starter does not replay the past) and then steps physics one 4 ms step at a time to catch
up with the target time: it never skips a step, so if the machine cannot keep up, simulated
time lags and the real-time factor drops (measured and logged every ``STATS_PERIOD_S``,
reported as SYS_STATUS.load). Between steps it sleeps in ``select()`` on its socket; a
datagram wakes it at once, physics catches up, and the datagram is handled at the present
simulated time. To keep the CPU cost low it otherwise wakes once per batch of
``WAKE_STEPS`` = 5 steps (20 ms, the grid of the 50 Hz streams and of the P4 samples), or
earlier when a stream is due off that grid, rather than for every step: that saves ~20 % of
its CPU and delays no message, since streams sit on the absolute step grid.

Every stream is scheduled in simulated steps and stamped with simulated time
(``time_boot_ms``/``time_usec`` since the epoch), so at a speed-up of 4 a 50 Hz stream
arrives at 200 Hz of wall-clock time, and a ground station must send its heartbeats often
enough in *simulated* time (COM_DL_LOSS_T, default 3 s).

Peers. The socket is bound to 127.0.0.1:port; every address that has sent a datagram in the
last ``PEER_TIMEOUT_S`` (wall) gets all telemetry and replies, and so does every ``--out``
endpoint, always. Each message is encoded once and sent to every peer.

Bad input is rejected, counted and reported (STATUSTEXT, at most one per kind per second),
never applied. Counters ride on SYS_STATUS: errors_comm = malformed datagrams (bad CRC,
bad prefix, truncated), errors_count1 = rejected setpoints, errors_count2 = unknown message
ids, errors_count3 = denied commands and rejected parameter sets. NAMED_VALUE_FLOAT "P4_MS"
(10 Hz) carries the median solve time of the attitude MPC (P4) since the previous one, NaN when
P4 did not run, so a ground station can log the onboard controller's cost.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import select
import signal
import socket
import statistics
import sys
import time
from collections import deque
from typing import Iterable

import numpy as np

from vehicles import mavlink_io as mio
from vehicles.autopilot import Autopilot, AutopilotConfig
from vehicles.commands import Arm, CommandResult, FlightMode, Land, SetMode, Takeoff
from vehicles.dynamics import DynamicsModel
from vehicles.mavlink_io import mav
from vehicles.param_table import ParamTable
from vehicles.params import QuadParams
from vehicles.plant import Plant

__all__ = ["PHYSICS_HZ", "DT_S", "DEFAULT_INTERVALS_S", "VehicleProcess", "run"]

log = logging.getLogger(__name__)

PHYSICS_HZ = 250
DT_S = 1.0 / PHYSICS_HZ
PEER_TIMEOUT_S = 10.0  # wall seconds of silence after which a peer is no longer served
MAX_BURST_STEPS = 25  # steps between two looks at the socket while catching up
WAKE_STEPS = 5  # physics runs in batches of this many steps (20 ms: the 50 Hz stream and P4 grid)
REPORT_PERIOD_S = 1.0  # at most one STATUSTEXT per kind of bad input per this (wall)
STATS_PERIOD_S = 5.0  # real-time factor and CPU measured over this (wall)
LOCKSTEP_TIMEOUT_WALL_S = 0.25  # lockstep waits at most this long for one timed setpoint
LOG_STATS_EVERY = 12  # ... and logged every this many periods (or at once when lagging)
P4_WINDOW = 1024  # P4 solve times kept for the next P4_MS message (bounds memory when it is off)
DEFAULT_INTERVALS_S = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 0.02,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.02,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.02,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 0.1,
    mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 0.1,  # P4_MS: the attitude MPC's median solve time
}


@dataclasses.dataclass
class _Stream:
    msg_id: int
    default_ticks: int
    ticks: int  # 0: disabled
    next_tick: int


@dataclasses.dataclass
class _Counters:
    malformed: int = 0
    setpoints: int = 0
    unknown: int = 0
    commands: int = 0


def _ticks(interval_s: float) -> int:
    return max(1, round(interval_s / DT_S))


class VehicleProcess:
    """A bound socket, a plant, an autopilot and the loop that ties them to simulated time."""

    def __init__(self, *, sysid: int, port: int, plant: Plant, autopilot: Autopilot, params: ParamTable,
                 speedup: float = 1.0, epoch_unix_s: float | None = None,
                 outs: Iterable[tuple[str, int]] = (), origin: mio.GeoOrigin = mio.DEFAULT_ORIGIN,
                 host: str = "127.0.0.1") -> None:
        if not (math.isfinite(speedup) and speedup > 0.0):
            raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
        self.sysid, self.speedup = sysid, float(speedup)
        self.plant, self.autopilot, self.params = plant, autopilot, params
        params.speedup = self.speedup  # SIM_SPEEDUP reads the clock's factor
        self._decoder = mio.MavlinkDecoder(sysid, params.quad, origin)
        self._encoder = mio.TelemetryEncoder(sysid, origin)
        self._outs = [(socket.gethostbyname(h), int(p)) for h, p in outs]
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        wall, self._mono0 = time.time(), time.monotonic()
        self.epoch_unix_s = wall if epoch_unix_s is None else float(epoch_unix_s)
        self._sim0_s = (wall - self.epoch_unix_s) * self.speedup
        self._tick = max(0, int(self._sim0_s / DT_S))
        self._view = plant.view()
        self._peers: dict[tuple[str, int], float] = {}
        self._targets: list[tuple[str, int]] = list(self._outs)
        self._counters = _Counters()
        self._last_report: dict[str, float] = {}
        self._stop = False
        self._load_permille = 0
        self._lockstep_since: float | None = None  # wall time lockstep started holding, or None
        self.lockstep_waits = 0
        self._last_p4 = None  # the autopilot's latest P4 result, to see a new one
        self._p4_solve_s: deque[float] = deque(maxlen=P4_WINDOW)  # solve times since the last P4_MS
        # Streams sit on the absolute step grid (multiples of their interval), so every vehicle of
        # a swarm that shares the epoch samples its 50 Hz state at the same simulated instants.
        self._streams = [_Stream(mid, _ticks(s), _ticks(s), -(-(self._tick + 1) // _ticks(s)) * _ticks(s))
                         for mid, s in DEFAULT_INTERVALS_S.items()]
        self._next_due = min(s.next_tick for s in self._streams)

    # ------------------------------------------------------------------ time
    @property
    def t_s(self) -> float:
        """Current simulated time: the time of the last physics step."""
        return self._tick * DT_S

    def _target_s(self) -> float:
        return self._sim0_s + (time.monotonic() - self._mono0) * self.speedup

    def set_speedup(self, speedup: float) -> None:
        """Change the clock's factor so simulated time stays continuous: the target time now is
        kept and runs on at ``speedup`` from here (the ``epoch`` is rebased, conceptually
        ``epoch' = wall - t_now / speedup``). Timeouts are in simulated seconds and unaffected."""
        if not (math.isfinite(speedup) and speedup > 0.0):
            raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
        mono = time.monotonic()
        self._sim0_s = max(self._sim0_s + (mono - self._mono0) * self.speedup, self.t_s)
        self._mono0, self.speedup = mono, float(speedup)
        self.epoch_unix_s = time.time() - self._sim0_s / self.speedup
        self.params.speedup = self.speedup

    def request_stop(self) -> None:
        self._stop = True

    # ------------------------------------------------------------------ loop
    def serve(self) -> int:
        """Run until :meth:`request_stop`; returns the exit code (0)."""
        log.info("vehicle %d on 127.0.0.1:%d, speedup %g, t0 = %.3f s, outs %s", self.sysid, self.port,
                 self.speedup, self.t_s, self._outs)
        stats_wall, stats_sim, stats_cpu, periods = time.monotonic(), self.t_s, time.process_time(), 0
        housekeeping = time.monotonic()
        while not self._stop:
            caught_up = self._catch_up()
            wake_tick = min(((self._tick // WAKE_STEPS) + 1) * WAKE_STEPS, self._next_due)
            wait_s = max(0.0, (wake_tick * DT_S - self._target_s()) / self.speedup) if caught_up else 0.0
            if self._lockstep_since is not None:  # held: wake on the setpoint's datagram, or to give up
                wait_s = max(0.0, LOCKSTEP_TIMEOUT_WALL_S - (time.monotonic() - self._lockstep_since))
            try:
                readable, _, _ = select.select([self.sock], [], [], wait_s)
            except InterruptedError:  # pragma: no cover - PEP 475 retries, kept for safety
                readable = []
            if readable:
                self._catch_up()  # handle what came in at the present simulated time
                self._receive()
            now = time.monotonic()
            if now - housekeeping >= 1.0:
                housekeeping = now
                self._prune_peers(now)
            if now - stats_wall >= STATS_PERIOD_S:
                cpu = time.process_time()
                rtf = (self.t_s - stats_sim) / ((now - stats_wall) * self.speedup)
                load = (cpu - stats_cpu) / (now - stats_wall)
                self._load_permille = int(round(1000.0 * load))
                lag_s = self._target_s() - self.t_s
                periods += 1
                if periods % LOG_STATS_EVERY == 0 or lag_s > 0.25:
                    (log.warning if lag_s > 0.25 else log.info)(
                        "real-time factor %.3f, sim lag %.3f s, cpu %.1f %%, %d peers",
                        rtf, lag_s, 100.0 * load, len(self._targets))
                stats_wall, stats_sim, stats_cpu = now, self.t_s, cpu
        self.sock.close()
        log.info("vehicle %d stopped at t = %.3f s", self.sysid, self.t_s)
        return 0

    def _catch_up(self) -> bool:
        """Step physics up to the target time (at most MAX_BURST_STEPS); True when there, or
        when lockstep holds it at a timed setpoint's due step (see :meth:`_held_by_lockstep`)."""
        for _ in range(MAX_BURST_STEPS):
            if (self._tick + 1) * DT_S > self._target_s():
                return True
            if self._held_by_lockstep():
                return True
            self._step()
        return False

    def _held_by_lockstep(self) -> bool:
        """COM_OF_TIMED = 2: the next step is a timed setpoint's due step and it has not come:
        wait (sim time stops; the clock's target runs on, so physics catches up after), at
        most LOCKSTEP_TIMEOUT_WALL_S per setpoint, then step on without it."""
        due = self.autopilot.lockstep_due()
        if due is None or self._tick * DT_S < due - 1e-6:
            self._lockstep_since = None
            return False
        now = time.monotonic()
        if self._lockstep_since is None:
            self._lockstep_since = now
            self.lockstep_waits += 1
        if now - self._lockstep_since < LOCKSTEP_TIMEOUT_WALL_S:
            return True
        log.warning("lockstep: no setpoint for t = %.3f s within %g s (wall): stepping on", due,
                    LOCKSTEP_TIMEOUT_WALL_S)
        self.autopilot.skip_lockstep(due)
        self._lockstep_since = None
        return False

    def _step(self) -> None:
        ap, plant = self.autopilot, self.plant
        cmd = ap.update(self._tick * DT_S, self._view, plant.on_ground, plant.rotor_rad_s)
        plant.step(cmd, DT_S)
        self._tick += 1
        self._view = plant.view()
        res = ap.last_attitude_result
        if res is not self._last_p4:  # a new P4 sample (HOLD, TAKEOFF, LAND and OFFBOARD attitude run it)
            self._last_p4 = res
            if res is not None:
                self._p4_solve_s.append(res.solve_time_s)
        self._flush_events()
        if self._tick >= self._next_due:
            self._emit_streams()

    def _snapshot(self) -> mio.Snapshot:
        ap, c = self.autopilot, self._counters
        p4_ms = 1e3 * statistics.median(self._p4_solve_s) if self._p4_solve_s else math.nan
        return mio.Snapshot(self.t_s, self.epoch_unix_s + self.t_s, self._view, self.plant.rotor_rad_s,
                            ap.armed, ap.mode, ap.landed_state, ap.failsafe, ap.home_enu_m,
                            self._load_permille, (c.malformed, c.setpoints, c.unknown, c.commands), p4_ms)

    def _emit_streams(self) -> None:
        snap = self._snapshot() if self._targets else None  # nobody listening: encode nothing
        nxt = 1 << 62
        for s in self._streams:
            if s.ticks and s.next_tick <= self._tick:
                if snap is not None:
                    self._send(self._encoder.encode(s.msg_id, snap))
                if s.msg_id == mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
                    self._p4_solve_s.clear()  # the next P4_MS is the median since this one (sent or not)
                s.next_tick = max(s.next_tick + s.ticks, self._tick + 1)
            if s.ticks:
                nxt = min(nxt, s.next_tick)
        self._next_due = nxt

    def _send(self, buf: bytes) -> None:
        for addr in self._targets:
            try:
                self.sock.sendto(buf, addr)
            except OSError as exc:  # a full buffer or a vanished route: drop, like UDP does
                log.debug("send to %s failed: %s", addr, exc)

    def _flush_events(self) -> None:
        for severity, text in self.autopilot.drain_events():
            self._send(self._encoder.statustext(severity, text))

    def _report(self, kind: str, severity: int, text: str) -> None:
        """STATUSTEXT (and a log line) at most once per kind per REPORT_PERIOD_S."""
        now = time.monotonic()
        if now - self._last_report.get(kind, -math.inf) >= REPORT_PERIOD_S:
            self._last_report[kind] = now
            log.warning("%s", text)
            self._send(self._encoder.statustext(severity, text))

    # ------------------------------------------------------------------ inbound
    def _receive(self) -> None:
        for _ in range(256):  # bounded, so a flood cannot stall physics
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.debug("recvfrom: %s", exc)
                return
            now = time.monotonic()
            if addr not in self._peers and addr not in self._outs:
                log.info("new peer %s:%d", *addr)
                self._peers[addr] = now
                self._targets.append(addr)
            else:
                self._peers[addr] = now
            for item in self._decoder.decode(data):
                self._handle(item)
            self._flush_events()

    def _prune_peers(self, now: float) -> None:
        stale = [a for a, t in self._peers.items() if now - t > PEER_TIMEOUT_S]
        for a in stale:
            log.info("peer %s:%d silent for %g s: no longer served", *a, PEER_TIMEOUT_S)
            del self._peers[a]
        if stale:
            self._targets = list(self._outs) + [a for a in self._peers if a not in self._outs]

    def _handle(self, item) -> None:
        c, t = self._counters, self.t_s
        if isinstance(item, mio.Malformed):
            c.malformed += 1
            self._report("malformed", mav.MAV_SEVERITY_WARNING, f"malformed MAVLink: {item.reason} (#{c.malformed})")
        elif isinstance(item, mio.UnknownMessage):
            c.unknown += 1
            self._report("unknown", mav.MAV_SEVERITY_WARNING, f"unknown msg id {item.msg_id} (#{c.unknown})")
        elif isinstance(item, mio.GcsHeartbeat):
            self.autopilot.gcs_heartbeat(t)
        elif isinstance(item, mio.Setpoint):
            ap = self.autopilot
            pre_stream = ap.armed and ap.mode is FlightMode.HOLD  # PX4-style: stream before OFFBOARD
            reply = ap.handle(t, item.value)
            if reply.result is not CommandResult.ACCEPTED and not pre_stream:
                c.setpoints += 1
        elif isinstance(item, mio.BadSetpoint):
            c.setpoints += 1
            self._report(f"setpoint:{item.problem.name}", mav.MAV_SEVERITY_ERROR, f"setpoint rejected: {item.reason} (#{c.setpoints})")
        elif isinstance(item, mio.CommandRequest):
            self._command(item)
        elif isinstance(item, mio.ParamList):
            for i in range(len(self.params)):
                self._send_param(self.params.name_at(i))
        elif isinstance(item, mio.ParamRead):
            self._param_read(item)
        elif isinstance(item, mio.ParamSet):
            self._param_set(item)
        elif isinstance(item, mio.TimesyncRequest):
            self._send(self._encoder.timesync(int(round(t * 1e9)), item.ts1))
        elif isinstance(item, mio.MissionListRequest):
            self._send(self._encoder.mission_count_empty(item.src_sysid, item.src_compid, item.mission_type))
        elif isinstance(item, mio.LegacySetMode):
            if item.mode is None:
                c.commands += 1
                self._report("mode", mav.MAV_SEVERITY_WARNING, f"SET_MODE: no mode {item.custom_mode:#x}")
            elif self.autopilot.handle(t, SetMode(item.mode)).result is not CommandResult.ACCEPTED:
                c.commands += 1

    def _command(self, cmd: mio.CommandRequest) -> None:
        req, t = cmd.request, self.t_s
        follow_up: bytes | None = None
        if isinstance(req, (Arm, SetMode, Land)):
            result = mio.MAV_RESULT_OF[self.autopilot.handle(t, req).result]
        elif isinstance(req, mio.TakeoffRequest):
            result = mio.MAV_RESULT_OF[self.autopilot.handle(t, self._takeoff(req)).result]
        elif isinstance(req, mio.SetInterval):
            result = self._set_interval(req.msg_id, req.interval_us)
        elif isinstance(req, mio.GetInterval):
            result = mav.MAV_RESULT_ACCEPTED
            follow_up = self._encoder.message_interval(req.msg_id, self._interval_us(req.msg_id))
        elif isinstance(req, mio.RequestMessage):
            if self._encoder.can_encode(req.msg_id):
                result, follow_up = mav.MAV_RESULT_ACCEPTED, self._encoder.encode(req.msg_id, self._snapshot())
            else:
                result = mav.MAV_RESULT_UNSUPPORTED
        elif isinstance(req, mio.Invalid):
            result = mav.MAV_RESULT_DENIED
            self._report(f"cmd{cmd.command}", mav.MAV_SEVERITY_WARNING, f"command {cmd.command} denied: {req.reason}")
        else:  # Unsupported: clients probe for many optional commands; answer, do not shout
            log.debug("command %d from %d/%d: %s", cmd.command, cmd.src_sysid, cmd.src_compid, req.reason)
            result = mav.MAV_RESULT_UNSUPPORTED
        if result in (mav.MAV_RESULT_DENIED, mav.MAV_RESULT_FAILED):
            self._counters.commands += 1
        self._send(self._encoder.command_ack(cmd.command, result, cmd.src_sysid, cmd.src_compid))
        if follow_up is not None:
            self._send(follow_up)

    def _takeoff(self, req: mio.TakeoffRequest) -> Takeoff:
        """World-frame request -> the autopilot's altitude above where the vehicle is."""
        z_now = float(self._view.p_enu_m[2])
        if req.z_enu_m is not None:
            return Takeoff(req.z_enu_m - z_now)
        if req.above_home_m is not None:
            return Takeoff(float(self.autopilot.home_enu_m[2]) + req.above_home_m - z_now)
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
            return mav.MAV_RESULT_UNSUPPORTED if not self._encoder.can_encode(msg_id) else mav.MAV_RESULT_DENIED
        if interval_us == -1:
            s.ticks = 0
        else:
            s.ticks = s.default_ticks if interval_us == 0 else _ticks(interval_us * 1e-6)
            s.next_tick = -(-(self._tick + 1) // s.ticks) * s.ticks
        log.info("stream %d: interval %s", msg_id, "off" if not s.ticks else f"{s.ticks * DT_S * 1e3:g} ms")
        self._next_due = min((x.next_tick for x in self._streams if x.ticks), default=1 << 62)
        return mav.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ parameters
    def _send_param(self, name: str) -> None:
        p = self.params
        self._send(self._encoder.param_value(name, p.value(name), len(p), p.index(name)))

    def _param_read(self, req: mio.ParamRead) -> None:
        p = self.params
        if req.name is None:
            if 0 <= req.index < len(p):
                self._send_param(p.name_at(req.index))
            else:
                self._report("param", mav.MAV_SEVERITY_WARNING, f"no parameter at index {req.index}")
        elif p.index(req.name) >= 0:
            self._send_param(req.name)
        else:
            self._report("param", mav.MAV_SEVERITY_WARNING, f"unknown parameter {req.name}")

    def _param_set(self, req: mio.ParamSet) -> None:
        p = self.params
        if p.index(req.name) < 0:
            self._counters.commands += 1
            self._report("param", mav.MAV_SEVERITY_WARNING, f"unknown parameter {req.name}")
            return
        try:
            p.set(req.name, req.value, running=True)
        except ValueError as exc:  # answer with the unchanged value, then say why
            self._counters.commands += 1
            self._send_param(req.name)
            self._report(f"param:{req.name}", mav.MAV_SEVERITY_WARNING, str(exc))
            return
        self.autopilot.config = p.config  # the autopilot reads these fields at use
        if p.speedup != self.speedup:
            self.set_speedup(p.speedup)
        log.info("parameter %s = %g", req.name, p.value(req.name))
        self._send_param(req.name)


def run(args: argparse.Namespace) -> int:
    """``mavswarm vehicle``: build the vehicle from the flags, serve until SIGTERM/SIGINT."""
    table = ParamTable(QuadParams(), AutopilotConfig(), speedup=args.speedup)
    table.apply_assignments(list(args.param))  # ValueError -> one-line error, exit 2 (cli.py)
    if args.z < 0.0:
        raise ValueError(f"--z must be >= 0 (ENU height), got {args.z}")
    port = args.port or args.base_port + args.sysid
    if not 1024 <= port <= 65535:
        raise ValueError(f"port {port} (base {args.base_port} + sysid {args.sysid}) outside 1024..65535")
    plant = Plant.at_rest(table.quad, DynamicsModel(args.model), np.array([args.x, args.y, args.z]),
                          math.radians(args.yaw_deg))
    autopilot = Autopilot(table.quad, table.config)
    try:
        proc = VehicleProcess(sysid=args.sysid, port=port, plant=plant, autopilot=autopilot, params=table,
                              speedup=table.speedup, epoch_unix_s=args.epoch, outs=args.out)
    except OSError as exc:
        log.error("cannot bind 127.0.0.1:%d: %s", port, exc)
        return 1
    previous = {s: signal.signal(s, lambda *_: proc.request_stop()) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        sys.stdout.write(f"READY sysid={args.sysid} port={proc.port}\n")
        sys.stdout.flush()
        return proc.serve()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
