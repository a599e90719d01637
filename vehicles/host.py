"""A vehicle host: many simulated vehicles in one process, each its own MAVLink 2 endpoint.

``mavswarm vehicle`` is a host of one; ``mavswarm sitl`` starts a few hosts of many. Each
vehicle keeps everything a vehicle process has (system id, UDP port, peers, streams,
parameters, failsafes, timed setpoints, lockstep: :mod:`vehicles.endpoint`); what they
share is the cost of simulating them:

- **one clock per host.** Simulated time is ``t = (wall - epoch) * speedup``, as for every
  vehicle of a swarm (they share the epoch). The host steps all its vehicles together, one
  4 ms physics step at a time, to catch up with that target; it never skips a step, so if
  the machine cannot keep up, simulated time lags and the real-time factor drops (measured
  every ``STATS_PERIOD_S``, logged, reported as SYS_STATUS.load). SIM_SPEEDUP written to
  any vehicle of a host changes the host's clock (sim time stays continuous).
- **one physics call per step** for all vehicles of a kind (:class:`~vehicles.fleet.Fleet`),
  autopilots updated only when something is due, and the fast streams (position,
  attitude) computed for all vehicles at once and packed from precompiled layouts;
- **one ``select`` loop** (epoll) over all the sockets: a datagram wakes the host at once,
  physics catches up, and the datagram is handled at the present simulated time.
  Otherwise the host wakes once per ``WAKE_STEPS`` (20 ms, the grid of the 50 Hz streams
  and the P4 samples) or when a stream is due earlier.

Time the vehicles could not listen (docs/mavlink.md, "Failsafes"): physics never skips a
step, so after a stall of the process (SIGSTOP, a starved CPU, a long datagram) the host
replays the lost time as fast as it can, and no datagram can arrive at the simulated instants
it replays. Each look at the sockets credits the simulated time that passed in wall time since
the previous look (at most ``LISTEN_CREDIT_MAX_S``); a step beyond the credit is *deaf*
(:attr:`vehicles.fleet.Fleet.deaf_s`), and the failsafe timers do not count deaf time. So a
replay never fires a failsafe, and a ground station that really fell silent is still caught
once the vehicles listen again. The failsafe timers thus count what PX4 SITL's do in lockstep:
time in which the vehicle was running and could have heard.

Lockstep (COM_OF_TIMED = 2) in a host: the host does not step past a vehicle's lockstep due
time (:meth:`vehicles.autopilot.Autopilot.lockstep_due`) until that setpoint is in, and all
vehicles of the host wait with it (one clock). A wait lasts ``LOCKSTEP_TIMEOUT_WALL_S`` of
wall time per due time, and longer (up to ``LOCKSTEP_MAX_WALL_S``) while the controller that
streams the setpoints is alive (it sent anything in the last ``LOCKSTEP_ALIVE_WALL_S``: a
slow or starved controller, or one waiting for another vehicle); then every vehicle still
waiting steps on without its setpoint (and waits no more for that stamp): so a vehicle whose
controller died stalls its host once, briefly, never for good. While the controller keeps
it waiting, the swarm runs slower than real time (its real-time factor drops); the host
keeps the swarm's shared clock (one epoch for every host and process of a swarm) and
catches up when the controller does. A formation service steps all its agents at the same
t_k, so a host's vehicles wait for the same instant anyway.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import selectors
import socket
import time
from dataclasses import dataclass, field

import numpy as np

from vehicles import frames
from vehicles import mavlink_io as mio
from vehicles.autopilot_config import AutopilotConfig
from vehicles.dynamics import DynamicsModel
from vehicles.endpoint import PARAM_PERIOD_S, Endpoint
from vehicles.fleet import Fleet, FleetVehicle
from vehicles.mavlink_io import mav
from vehicles.mavlink_signing import SigningKey
from vehicles.param_table import ParamTable
from vehicles.params import QuadParams
from vehicles.timebase import DT_S

__all__ = ["HostedVehicle", "HostConfig", "VehicleHost", "LOCKSTEP_TIMEOUT_WALL_S", "LOCKSTEP_ALIVE_WALL_S",
           "LOCKSTEP_MAX_WALL_S", "LISTEN_CREDIT_MAX_S", "MAX_START_XY_M", "MAX_START_Z_M"]

log = logging.getLogger(__name__)

MAX_BURST_STEPS = 25  # steps between two looks at the sockets while catching up
WAKE_STEPS = 5  # physics runs in batches of this many steps (20 ms: the 50 Hz stream and P4 grid)
STATS_PERIOD_S = 5.0  # real-time factor and CPU measured over this (wall)
LOG_STATS_EVERY = 12  # ... and logged every this many periods (or at once when lagging)
LOCKSTEP_TIMEOUT_WALL_S = 0.25  # lockstep waits this long for one timed setpoint, ...
LOCKSTEP_ALIVE_WALL_S = 1.0  # ... longer while its controller sent anything within this, ...
LOCKSTEP_MAX_WALL_S = 30.0  # ... but never longer than this
STALE_READ_WALL_S = 0.1  # a controller is judged silent only on sockets read at most this long ago
LISTEN_CREDIT_MAX_S = 0.2  # simulated s one look at the sockets may credit (2x the longest burst, 0.1 s)
MAX_START_XY_M = MAX_START_Z_M = frames.MAP_RANGE_M  # a start beyond the map is refused
MAX_EPOCH_AGE_S = 30 * 86400.0  # --epoch: at most this long ago (time_boot_ms wraps after 49.7 days) ...
MAX_EPOCH_AHEAD_S = 3600.0  # ... or this far ahead
RCVBUF_BYTES = 1 << 20  # each vehicle's receive buffer: absorbs a burst while the host is not scheduled
_NEVER = 1 << 62


@dataclass(frozen=True)
class HostedVehicle:
    """One vehicle of a host: its MAVLink system id, UDP port and start (ENU, at rest)."""

    sysid: int
    port: int
    p_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    model: DynamicsModel = DynamicsModel.PAPER

    def __post_init__(self) -> None:
        if isinstance(self.sysid, bool) or not isinstance(self.sysid, int) or not 1 <= self.sysid <= 255:
            raise ValueError(f"system id must be an integer in 1..255, got {self.sysid!r}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 1024 <= self.port <= 65535:
            raise ValueError(f"port must be an integer in 1024..65535, got {self.port!r}")
        p = tuple(float(v) for v in self.p_enu_m)
        if len(p) != 3 or not all(math.isfinite(v) for v in p) or not math.isfinite(self.yaw_rad):
            raise ValueError(f"vehicle {self.sysid}: position and yaw must be finite, got {self.p_enu_m!r}")
        if p[2] < 0.0:
            raise ValueError(f"vehicle {self.sysid}: z must be >= 0 (ENU height), got {p[2]}")
        if max(abs(p[0]), abs(p[1])) > MAX_START_XY_M or p[2] > MAX_START_Z_M:
            raise ValueError(f"vehicle {self.sysid}: a start must lie within {MAX_START_XY_M:g} m of the origin "
                             f"(|x|, |y|) and {MAX_START_Z_M:g} m up, got {p}")
        if abs(self.yaw_rad) > 2.0 * math.pi + 1e-9:
            raise ValueError(f"vehicle {self.sysid}: yaw must be within +-360 deg, got {math.degrees(self.yaw_rad):g}")
        object.__setattr__(self, "p_enu_m", p)
        object.__setattr__(self, "model", DynamicsModel(self.model))

    def spec(self) -> str:
        """``SYSID,PORT,X,Y,Z,YAW_DEG``: this vehicle as one ``--vehicle`` of ``mavswarm vehicle-host``."""
        x, y, z = self.p_enu_m
        return f"{self.sysid},{self.port},{x!r},{y!r},{z!r},{math.degrees(self.yaw_rad)!r}"

    @classmethod
    def from_spec(cls, text: str, model: DynamicsModel = DynamicsModel.PAPER) -> HostedVehicle:
        """The inverse of :meth:`spec` (ENU metres, degrees); ValueError naming the bad text."""
        parts = text.split(",")
        try:
            if len(parts) != 6:
                raise ValueError
            sysid, port = int(parts[0]), int(parts[1])
            x, y, z, yaw_deg = (float(v) for v in parts[2:])
        except ValueError:
            raise ValueError(f"a vehicle is SYSID,PORT,X,Y,Z,YAW_DEG (numbers), got {text!r}") from None
        return cls(sysid, port, (x, y, z), math.radians(yaw_deg), model)


@dataclass(frozen=True)
class HostConfig:
    """What a host runs: its vehicles, the address they bind, the shared clock, the
    ``NAME=VALUE`` parameter assignments applied to every vehicle at start, and the MAVLink
    signing key (None: the vehicles run open)."""

    vehicles: tuple[HostedVehicle, ...]
    bind: str = "127.0.0.1"
    speedup: float = 1.0
    epoch_unix_s: float | None = None
    outs: tuple[tuple[str, int], ...] = ()
    params: tuple[str, ...] = ()
    origin: mio.GeoOrigin = field(default_factory=lambda: mio.DEFAULT_ORIGIN)
    signing: SigningKey | None = None

    def __post_init__(self) -> None:
        vs = tuple(self.vehicles)
        if not vs or not all(isinstance(v, HostedVehicle) for v in vs):
            raise ValueError("a vehicle host needs at least one HostedVehicle")
        for what, values in (("system ids", [v.sysid for v in vs]), ("ports", [v.port for v in vs])):
            if len(set(values)) != len(values):
                raise ValueError(f"{what} of a host must be unique, got {sorted(values)}")
        try:
            ipaddress.IPv4Address(self.bind)
        except ValueError:
            raise ValueError(f"bind address must be an IPv4 address, got {self.bind!r}") from None
        if not (math.isfinite(self.speedup) and self.speedup > 0.0):
            raise ValueError(f"speedup must be a finite number > 0, got {self.speedup!r}")
        age_s = math.nan if self.epoch_unix_s is None else time.time() - self.epoch_unix_s
        if self.epoch_unix_s is not None and not -MAX_EPOCH_AHEAD_S <= age_s <= MAX_EPOCH_AGE_S:
            raise ValueError(f"epoch must be a UNIX time at most {MAX_EPOCH_AGE_S / 86400:g} days before now (or "
                             f"{MAX_EPOCH_AHEAD_S:g} s ahead), got {self.epoch_unix_s!r}")
        if self.signing is not None and not isinstance(self.signing, SigningKey):
            raise ValueError("a host's signing key must be a SigningKey")
        object.__setattr__(self, "vehicles", vs)
        object.__setattr__(self, "outs", tuple((str(h), int(p)) for h, p in self.outs))
        object.__setattr__(self, "params", tuple(self.params))
        self.tables()  # every assignment is checked now: ValueError names the bad one

    def tables(self) -> list[ParamTable]:
        """A fresh parameter table per vehicle, the assignments applied."""
        out = []
        for _ in self.vehicles:
            t = ParamTable(QuadParams(), AutopilotConfig(), speedup=self.speedup)
            t.apply_assignments(list(self.params))
            out.append(t)
        return out


class VehicleHost:
    """The host's sockets (bound in the constructor), its fleet and its loop (:meth:`serve`)."""

    def __init__(self, config: HostConfig) -> None:
        self.config = config
        tables = config.tables()
        self.speedup = float(tables[0].speedup)
        wall, self._mono0 = time.time(), time.monotonic()
        self.epoch_unix_s = wall if config.epoch_unix_s is None else float(config.epoch_unix_s)
        self._sim0_s = (wall - self.epoch_unix_s) * self.speedup
        start_tick = max(0, int(self._sim0_s / DT_S))  # a late starter does not replay the past
        self.fleet = Fleet([FleetVehicle(v.p_enu_m, v.yaw_rad, v.model, t.quad, t.config)
                            for v, t in zip(config.vehicles, tables)], start_tick)
        self._tables = tables
        outs = [(socket.gethostbyname(h), int(p)) for h, p in config.outs]
        socks: list[socket.socket] = []
        try:
            for v in config.vehicles:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                try:  # capped by net.core.rmem_max; the default (~200 KB) holds three 64 KB datagrams
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
                except OSError as exc:
                    log.debug("SO_RCVBUF %d: %s", RCVBUF_BYTES, exc)
                try:
                    s.bind((config.bind, v.port))
                except OSError as exc:
                    raise OSError(exc.errno, f"cannot bind {config.bind}:{v.port} (sysid {v.sysid}): "
                                             f"{exc.strerror}") from None
                s.setblocking(False)
        except OSError:
            for s in socks:
                s.close()
            raise
        self.endpoints = [Endpoint(self, i, v.sysid, s, t, outs, config.origin, config.signing)
                          for i, (v, s, t) in enumerate(zip(config.vehicles, socks, tables))]
        self._stop = False
        self.load_permille = 0
        n = len(self.endpoints)
        self._lock_due = np.full(n, math.inf)
        self._lock_min = math.inf
        self._lockstep_since: float | None = None  # wall time lockstep started holding, or None
        self.lockstep_waits = 0
        self.held_wall_s = 0.0  # wall time lockstep held the clock, all told (not caught up)
        self._read_wall_s = time.monotonic()  # when the sockets were last looked at
        self._next_stream = min(e.next_due for e in self.endpoints)
        self._hot_tick = -1
        self._hot: dict[int, list[list[float]]] = {}
        self._credit_s = LISTEN_CREDIT_MAX_S  # simulated seconds the steps may still count as listened
        self._look_wall = time.monotonic()

    @property
    def ports(self) -> dict[int, int]:
        """sysid -> the UDP port it is bound to."""
        return {e.sysid: e.port for e in self.endpoints}

    # ------------------------------------------------------------------ time
    @property
    def t_s(self) -> float:
        return self.fleet.t_s

    def _target_s(self) -> float:
        return self._sim0_s + (time.monotonic() - self._mono0) * self.speedup

    def set_speedup(self, speedup: float) -> None:
        """Change the clock's factor so simulated time stays continuous (the epoch is rebased:
        ``epoch' = wall - t_now / speedup``); timeouts are in simulated seconds, unaffected."""
        if not (math.isfinite(speedup) and speedup > 0.0):
            raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
        mono = time.monotonic()
        self._sim0_s = max(self._sim0_s + (mono - self._mono0) * self.speedup, self.t_s)
        self._mono0, self.speedup = mono, float(speedup)
        self.epoch_unix_s = time.time() - self._sim0_s / self.speedup
        for t in self._tables:
            t.speedup = self.speedup

    def request_stop(self) -> None:
        self._stop = True

    # ------------------------------------------------------------------ endpoints' hooks
    def changed(self, i: int) -> None:
        """Vehicle ``i``'s autopilot took an input or an update: refresh its lockstep due time."""
        due = self.fleet.autopilots[i].lockstep_due()
        self._lock_due[i] = math.inf if due is None else due
        self._lock_min = float(self._lock_due.min())

    def streams_changed(self) -> None:
        self._next_stream = min(e.next_due for e in self.endpoints)

    def hot_values(self, msg_id: int, i: int) -> list[float]:
        """The wire values of one of the fast streams of vehicle ``i`` at the present step,
        computed for every vehicle of the host at once (frames' row conversions)."""
        tick = self.fleet.tick
        if tick != self._hot_tick:
            self._hot_tick, self._hot = tick, {}
        rows = self._hot.get(msg_id)
        if rows is None:
            rows = self._hot[msg_id] = self._hot_rows(msg_id)
        return rows[i]

    def _hot_rows(self, msg_id: int) -> list[list[float]]:
        n = len(self.endpoints)
        out = np.zeros((n, 12 if msg_id == mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION else 7))
        for model, x, idx in self.fleet.groups():
            q: np.ndarray | None = None
            eul: np.ndarray | None = None
            if model is DynamicsModel.PAPER:
                p, eul, v, w = x[:, 0:3], x[:, 3:6], x[:, 6:9], x[:, 9:12]  # rates: the Euler rates
                if msg_id == mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
                    q = frames.rows_euler_to_quat(eul)
            else:
                p, v, w = x[:, 0:3], x[:, 7:10], x[:, 10:13]
                qn = x[:, 3:7] / np.linalg.norm(x[:, 3:7], axis=1)[:, None]
                q = np.where(qn[:, :1] < 0.0, -qn, qn)
                if msg_id == mav.MAVLINK_MSG_ID_ATTITUDE:
                    eul = frames.rows_quat_to_euler(q)
            if msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                out[idx, 1:4] = frames.rows_enu_to_ned(p)
                out[idx, 4:7] = frames.rows_enu_to_ned(v)
            elif msg_id == mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
                assert q is not None
                out[idx, 1:5] = frames.rows_quat_enu_flu_to_ned_frd(q)
                out[idx, 5:8] = frames.rows_flu_to_frd(w)
            else:
                assert eul is not None
                out[idx, 1:4] = frames.rows_euler_enu_to_ned(eul)
                out[idx, 4:7] = frames.rows_flu_to_frd(w)
        rows = out.tolist()
        ms = int(round(self.fleet.t_s * 1000.0)) & 0xFFFFFFFF
        for r in rows:
            r[0] = ms
        return rows

    # ------------------------------------------------------------------ loop
    def serve(self) -> int:
        """Run until :meth:`request_stop`; closes the sockets; returns the exit code (0)."""
        log.info("host of %d vehicle(s) on %s, ports %s, speedup %g, t0 = %.3f s, physics %s",
                 len(self.endpoints), self.config.bind, [e.port for e in self.endpoints], self.speedup, self.t_s,
                 "compiled" if self.fleet.compiled else "in the casadi VM")
        sel = selectors.DefaultSelector()
        for e in self.endpoints:
            sel.register(e.sock, selectors.EVENT_READ, e)
        stats_wall, stats_sim, stats_cpu, periods = time.monotonic(), self.t_s, time.process_time(), 0
        housekeeping = time.monotonic()
        try:
            while not self._stop:
                caught_up = self._catch_up()
                if self._lockstep_since is not None:  # held: wake on the setpoint's datagram, or to give up
                    elapsed = time.monotonic() - self._lockstep_since  # (past the timeout: look again now and then)
                    wait_s = LOCKSTEP_TIMEOUT_WALL_S - elapsed if elapsed < LOCKSTEP_TIMEOUT_WALL_S else 0.05
                elif caught_up:
                    tick = self.fleet.tick
                    wake_tick = min(((tick // WAKE_STEPS) + 1) * WAKE_STEPS, self._next_stream)
                    wait_s = max(0.0, (wake_tick * DT_S - self._target_s()) / self.speedup)
                else:
                    wait_s = 0.0
                if any(e.peers.lists for e in self.endpoints):
                    wait_s = min(wait_s, PARAM_PERIOD_S)  # a parameter list goes out paced
                ready = sel.select(wait_s)
                self._listened()
                if ready:
                    self._catch_up()  # handle what came in at the present simulated time
                    for key, _ in ready:
                        key.data.receive()
                now = self._read_wall_s = time.monotonic()
                for e in self.endpoints:
                    e.pump(now)
                if now - housekeeping >= 1.0:
                    housekeeping = now
                    for e in self.endpoints:
                        e.prune_peers(now)
                if now - stats_wall >= STATS_PERIOD_S:
                    cpu = time.process_time()
                    rtf = (self.t_s - stats_sim) / ((now - stats_wall) * self.speedup)
                    load = (cpu - stats_cpu) / (now - stats_wall)
                    self.load_permille = int(round(1000.0 * load))
                    lag_s = self._target_s() - self.t_s
                    periods += 1
                    if periods % LOG_STATS_EVERY == 0 or lag_s > 0.25:
                        (log.warning if lag_s > 0.25 else log.info)(
                            "host of %d: real-time factor %.3f, sim lag %.3f s, cpu %.1f %%, autopilot updates %d",
                            len(self.endpoints), rtf, lag_s, 100.0 * load, self.fleet.updates)
                    stats_wall, stats_sim, stats_cpu = now, self.t_s, cpu
        finally:
            sel.close()
            for e in self.endpoints:
                e.sock.close()
        log.info("host of %d vehicle(s) stopped at t = %.3f s", len(self.endpoints), self.t_s)
        return 0

    def _catch_up(self) -> bool:
        """Step physics up to the target time (at most MAX_BURST_STEPS); True when there, or
        when lockstep holds it (see :meth:`_held_by_lockstep`)."""
        for _ in range(MAX_BURST_STEPS):
            if (self.fleet.tick + 1) * DT_S > self._target_s():
                return True
            if self._lock_min <= self.t_s + 1e-6:
                if self._held_by_lockstep():
                    return True
            else:
                self._end_hold()  # nothing to wait for (any more)
            self._step()
        return False

    def _end_hold(self) -> None:
        """A lockstep hold is over (the host catches up with the swarm's shared clock after it)."""
        if self._lockstep_since is None:
            return
        self.held_wall_s += max(0.0, time.monotonic() - self._lockstep_since)
        self._lockstep_since = None

    def _held_by_lockstep(self) -> bool:
        """A vehicle's lockstep setpoint is due at this step and has not come: hold the host's
        clock, LOCKSTEP_TIMEOUT_WALL_S per due time, longer while its controller is alive (up
        to LOCKSTEP_MAX_WALL_S); then let every vehicle still waiting step on without it."""
        waiting = np.flatnonzero(self._lock_due <= self.t_s + 1e-6)
        if not len(waiting):
            self._end_hold()
            return False
        now = time.monotonic()
        if self._lockstep_since is None:
            self._lockstep_since = now
            self.lockstep_waits += 1
        held = now - self._lockstep_since
        if held < LOCKSTEP_TIMEOUT_WALL_S:
            return True
        if now - self._read_wall_s > STALE_READ_WALL_S and held < LOCKSTEP_MAX_WALL_S:
            return True  # stopped or starved since the sockets were read: read what came first, then judge
        alive = [i for i in waiting.tolist() if self.endpoints[i].controller_alive(now, LOCKSTEP_ALIVE_WALL_S)]
        if alive and held < LOCKSTEP_MAX_WALL_S:  # a slow controller, not a dead one: wait for it
            self._skip([i for i in waiting.tolist() if i not in alive], held)
            return True
        self._skip(waiting.tolist(), held)
        self._end_hold()
        return False

    def _skip(self, idx: list[int], held_s: float) -> None:
        """These vehicles step on without their lockstep setpoint (and wait no more for it)."""
        if not idx:
            return
        log.warning("lockstep: no setpoint for t = %.3f s from vehicle(s) %s within %.2f s (wall): stepping on",
                    self.t_s, [self.endpoints[i].sysid for i in idx], held_s)
        for i in idx:
            self.fleet.autopilots[i].skip_lockstep(float(self._lock_due[i]))
            self.changed(i)

    def _listened(self) -> None:
        """A look at the sockets: credit the simulated time that passed in wall time since the last."""
        now = time.monotonic()
        self._credit_s = min(LISTEN_CREDIT_MAX_S, self._credit_s + (now - self._look_wall) * self.speedup)
        self._look_wall = now

    def _step(self) -> None:
        if self._credit_s >= DT_S - 1e-9:
            self._credit_s -= DT_S
        else:  # replaying time in which nothing could have been heard
            self.fleet.deaf_s += DT_S
        updated = self.fleet.step()
        for i in updated.tolist():
            self.endpoints[i].after_update()
            self.changed(i)
        tick = self.fleet.tick
        if tick >= self._next_stream:
            for e in self.endpoints:
                if e.next_due <= tick:
                    e.emit_streams(tick)
            self._next_stream = min(e.next_due for e in self.endpoints)
