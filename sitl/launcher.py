"""Start, watch and stop a swarm of vehicle processes (``mavswarm sitl``).

``Swarm`` is the reusable part (``mavswarm demo`` and the tests use it): it spawns one
``mavswarm vehicle`` process per ``VehicleStart``, with ports from ``sitl.ports.vehicle_port``
and one shared epoch and speed-up, so all vehicles agree on simulated time. A vehicle is
ready when its HEARTBEAT has been seen on loopback, never after a sleep: one UDP socket
sends a ground-station heartbeat to every vehicle port (which makes the launcher a peer
the vehicle streams to) and watches for the vehicles' heartbeats, so N vehicles cost one
socket, not N connections.

Every child is tracked by PID (``subprocess.Popen``), runs in its own process group (so
a terminal's Ctrl-C reaches only the launcher, which then stops the children in order)
and, on Linux, gets SIGTERM from the kernel if the launcher dies without cleaning up.
``stop()`` sends SIGTERM to each child, waits up to a deadline, then SIGKILLs stragglers.

Crash policy of ``mavswarm sitl`` (chosen here, checked by the tests): if any vehicle
exits while the swarm should be running, the launcher reports it (sysid, PID, port, exit
code or signal), stops all the other vehicles and exits with ``ExitCode.VEHICLE_EXITED``.
A swarm with a member missing is not the experiment that was asked for, and a formation
service driving it would fail anyway; failing fast and leaving nothing behind is the
honest behaviour. A stop requested by SIGINT/SIGTERM exits with 0.
"""

from __future__ import annotations

import ctypes
import enum
import logging
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common  # noqa: E402

from sitl.ports import DEFAULT_BASE_PORT, vehicle_port  # noqa: E402
from sitl.scenarios import VehicleStart, resolve_starts  # noqa: E402
from vehicles.dynamics import DynamicsModel  # noqa: E402

__all__ = ["ExitCode", "SwarmConfig", "VehicleExit", "SwarmError", "PortInUseError",
           "VehicleExitedError", "NotReadyError", "SwarmInterrupted", "HeartbeatWatcher",
           "Swarm", "default_ready_timeout_s", "free_base_port", "run"]

log = logging.getLogger(__name__)

GCS_SYSID = 255
GCS_COMPID = common.MAV_COMP_ID_MISSIONPLANNER
_PING_PERIOD_S = 0.25  # how often an unready vehicle is re-sent our heartbeat


class ExitCode(enum.IntEnum):
    OK = 0
    VEHICLE_EXITED = 3
    NOT_READY = 4
    PORT_IN_USE = 5


@dataclass(frozen=True)
class SwarmConfig:
    """What to launch: one process per start, sharing base port, epoch and speed-up.

    ``epoch_unix_s`` None means "the wall-clock time when start() runs". ``log_dir``
    None sends the vehicles' stderr to ours and drops their stdout; otherwise each writes
    both to ``log_dir/vehicle-<sysid>.log``.
    """

    starts: tuple[VehicleStart, ...]
    base_port: int = DEFAULT_BASE_PORT
    speedup: float = 1.0
    epoch_unix_s: float | None = None
    model: DynamicsModel = DynamicsModel.PAPER
    outs: tuple[tuple[str, int], ...] = ()
    log_level: str = "WARNING"
    log_dir: Path | None = None
    python: str = sys.executable
    die_with_parent: bool = True

    def __post_init__(self) -> None:
        starts = tuple(self.starts)
        if not starts or not all(isinstance(s, VehicleStart) for s in starts):
            raise ValueError("a swarm needs at least one VehicleStart")
        sysids = [s.sysid for s in starts]
        if len(set(sysids)) != len(sysids):
            raise ValueError(f"system ids must be unique, got {sysids}")
        for s in sysids:
            vehicle_port(s, self.base_port)  # raises ValueError naming the bad port
        if not (self.speedup > 0.0 and self.speedup < float("inf")):
            raise ValueError(f"speed-up must be a finite number > 0, got {self.speedup!r}")
        if self.epoch_unix_s is not None and not abs(self.epoch_unix_s) < float("inf"):
            raise ValueError(f"epoch must be finite, got {self.epoch_unix_s!r}")
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "model", DynamicsModel(self.model))
        object.__setattr__(self, "outs", tuple((str(h), int(p)) for h, p in self.outs))


@dataclass(frozen=True)
class VehicleExit:
    """A vehicle process that has ended, and how."""

    sysid: int
    pid: int
    port: int
    returncode: int

    def describe(self) -> str:
        if self.returncode < 0:
            try:
                how = f"killed by {signal.Signals(-self.returncode).name}"
            except ValueError:
                how = f"killed by signal {-self.returncode}"
        else:
            how = f"exit code {self.returncode}"
        return f"vehicle sysid={self.sysid} (pid {self.pid}, port {self.port}) exited: {how}"


class SwarmError(RuntimeError):
    """A swarm could not be started or kept running."""


class PortInUseError(SwarmError):
    pass


class VehicleExitedError(SwarmError):
    def __init__(self, exits: Sequence[VehicleExit]):
        self.exits = tuple(exits)
        super().__init__("; ".join(e.describe() for e in self.exits))


class NotReadyError(SwarmError, TimeoutError):
    def __init__(self, missing: Sequence[int], timeout_s: float):
        self.missing = tuple(missing)
        super().__init__(f"no heartbeat within {timeout_s:.1f} s from sysid(s) {list(self.missing)}")


class SwarmInterrupted(SwarmError):
    """``request_stop()`` was called (e.g. from a signal handler) while waiting."""


def default_ready_timeout_s(n_vehicles: int) -> float:
    """Generous: each vehicle imports numpy/pymavlink, and cores may be shared."""
    return 30.0 + 1.5 * n_vehicles


class HeartbeatWatcher:
    """One UDP socket that pings vehicle ports with a GCS heartbeat and sees theirs.

    Only datagrams whose MAVLink header says HEARTBEAT are given to pymavlink's parser
    (which checks the CRC), so the 50 Hz telemetry streams cost almost nothing here.
    """

    def __init__(self, host: str = "127.0.0.1"):
        self._host = host
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, 0))
        self._sock.setblocking(False)
        self._mav = common.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self._parsers: dict[tuple[str, int], common.MAVLink] = {}

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def ping(self, ports: Sequence[int]) -> None:
        msg = self._mav.heartbeat_encode(common.MAV_TYPE_GCS, common.MAV_AUTOPILOT_INVALID, 0, 0,
                                         common.MAV_STATE_ACTIVE)
        data = msg.pack(self._mav)
        for port in ports:
            try:
                self._sock.sendto(data, (self._host, port))
            except OSError as exc:  # e.g. ECONNREFUSED echoed from an earlier ICMP error
                log.debug("ping to port %d: %s", port, exc)

    def receive(self, timeout_s: float) -> set[int]:
        """System ids (component 1) whose heartbeat arrived within ``timeout_s``."""
        seen: set[int] = set()
        readable, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
        while readable:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            if not _is_heartbeat(data):
                continue
            parser = self._parsers.get(addr)
            if parser is None:
                parser = self._parsers[addr] = common.MAVLink(None)
                parser.robust_parsing = True
            for m in parser.parse_buffer(data) or ():
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    seen.add(m.get_srcSystem())
        return seen

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "HeartbeatWatcher":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _is_heartbeat(data: bytes) -> bool:
    if len(data) >= 10 and data[0] == 0xFD:
        return data[7] == 0 and data[8] == 0 and data[9] == 0
    return len(data) >= 6 and data[0] == 0xFE and data[5] == 0


def free_base_port(n_vehicles: int, host: str = "127.0.0.1") -> int:
    """A base port whose base+1..base+n are all free UDP ports right now (for tests, benches)."""
    for _ in range(200):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind((host, 0))
            base = probe.getsockname()[1] - 1
        if base >= 1024 and base + n_vehicles <= 65535 and all(
                _port_is_free(base + k, host) for k in range(1, n_vehicles + 1)):
            return base
    raise SwarmError(f"found no run of {n_vehicles} free UDP ports on {host}")


def _port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _die_with_parent_hook(parent_pid: int) -> Callable[[], None]:
    """A preexec_fn that asks Linux to SIGTERM the child when the launcher dies.

    Note: "dies" means the thread that called start() ends, so start a swarm from a thread
    that lives as long as the swarm.
    """
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    pr_set_pdeathsig = 1

    def hook() -> None:
        prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent_pid:  # the launcher died before prctl took effect
            os.kill(os.getpid(), signal.SIGTERM)
    return hook


class Swarm:
    """N vehicle processes: ``start()``, ``wait_ready(timeout)``, ``poll()``, ``stop()``.

    Use as a context manager (``with Swarm(cfg) as swarm: swarm.wait_ready(30)``): the
    processes are stopped on leaving the block, also when it raises.
    """

    def __init__(self, config: SwarmConfig):
        self.config = config
        self.epoch_unix_s: float | None = None
        self._procs: dict[int, subprocess.Popen] = {}
        self._ports = {s.sysid: vehicle_port(s.sysid, config.base_port) for s in config.starts}
        self._ready: dict[int, float] = {}
        self._reported: set[int] = set()
        self._logs: list = []
        self._stop_requested = False

    @property
    def sysids(self) -> tuple[int, ...]:
        return tuple(s.sysid for s in self.config.starts)

    @property
    def ports(self) -> dict[int, int]:
        return dict(self._ports)

    @property
    def pids(self) -> dict[int, int]:
        return {s: p.pid for s, p in self._procs.items()}

    @property
    def ready(self) -> dict[int, float]:
        """sysid -> seconds from start() until its heartbeat was seen."""
        return dict(self._ready)

    def _command(self, start: VehicleStart) -> list[str]:
        c = self.config
        cmd = [c.python, "-m", "mavswarm", "vehicle", f"--sysid={start.sysid}",
               f"--port={self._ports[start.sysid]}", f"--base-port={c.base_port}",
               f"--speedup={c.speedup!r}", f"--epoch={self.epoch_unix_s:.6f}",
               f"--x={start.p_enu_m[0]!r}", f"--y={start.p_enu_m[1]!r}",
               f"--z={start.p_enu_m[2]!r}", f"--yaw-deg={math.degrees(start.yaw_rad)!r}",
               f"--model={c.model.value}", f"--log-level={c.log_level}"]
        cmd += [f"--out={host}:{port}" for host, port in c.outs]
        return cmd

    def start(self) -> None:
        """Spawn every vehicle. Raises PortInUseError (spawning nothing) if a port is taken."""
        if self._procs:
            raise SwarmError("swarm already started")
        busy = {s: p for s, p in self._ports.items() if not _port_is_free(p)}
        if busy:
            raise PortInUseError("UDP port(s) already in use on 127.0.0.1: " + ", ".join(
                f"{p} (sysid {s})" for s, p in busy.items()) + "; choose another --base-port")
        c = self.config
        self.epoch_unix_s = time.time() if c.epoch_unix_s is None else c.epoch_unix_s
        self._t0 = time.monotonic()
        hook = _die_with_parent_hook(os.getpid()) if c.die_with_parent and sys.platform == "linux" else None
        if c.log_dir is not None:
            Path(c.log_dir).mkdir(parents=True, exist_ok=True)
        try:
            for start in c.starts:
                if c.log_dir is not None:
                    out = open(Path(c.log_dir) / f"vehicle-{start.sysid}.log", "ab")
                    self._logs.append(out)
                    stdout, stderr = out, subprocess.STDOUT
                else:
                    stdout, stderr = subprocess.DEVNULL, None
                proc = subprocess.Popen(self._command(start), stdin=subprocess.DEVNULL,
                                        stdout=stdout, stderr=stderr, process_group=0,
                                        preexec_fn=hook, close_fds=True)
                self._procs[start.sysid] = proc
                log.debug("spawned vehicle sysid=%d pid=%d port=%d", start.sysid, proc.pid,
                          self._ports[start.sysid])
        except BaseException:
            self.stop()
            raise

    def request_stop(self) -> None:
        """Make a running wait_ready() raise SwarmInterrupted (safe from a signal handler)."""
        self._stop_requested = True

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested

    def poll(self) -> tuple[VehicleExit, ...]:
        """Vehicles that have exited since the last poll (each reported once)."""
        exits = []
        for sysid, proc in self._procs.items():
            if sysid not in self._reported and proc.poll() is not None:
                self._reported.add(sysid)
                exits.append(VehicleExit(sysid, proc.pid, self._ports[sysid], proc.returncode))
        return tuple(exits)

    def wait_ready(self, timeout_s: float,
                   on_ready: Callable[[int, int, float], None] | None = None) -> dict[int, float]:
        """Block until every vehicle's heartbeat is seen; returns sysid -> seconds to ready.

        Raises VehicleExitedError as soon as a vehicle exits, NotReadyError at the deadline,
        SwarmInterrupted after request_stop(). ``on_ready(sysid, port, seconds)`` is called
        for each vehicle as it becomes ready.
        """
        if not self._procs:
            raise SwarmError("wait_ready() before start()")
        deadline = time.monotonic() + timeout_s
        pending = set(self._procs) - set(self._ready)
        with HeartbeatWatcher() as watcher:
            next_ping = 0.0
            while pending:
                if self._stop_requested:
                    raise SwarmInterrupted("stop requested while waiting for heartbeats")
                exits = self.poll()
                if exits:
                    raise VehicleExitedError(exits)
                now = time.monotonic()
                if now >= deadline:
                    raise NotReadyError(sorted(pending), timeout_s)
                if now >= next_ping:
                    watcher.ping([self._ports[s] for s in sorted(pending)])
                    next_ping = now + _PING_PERIOD_S
                for sysid in watcher.receive(min(deadline, next_ping) - now) & pending:
                    pending.discard(sysid)
                    self._ready[sysid] = time.monotonic() - self._t0
                    log.info("vehicle sysid=%d ready on port %d after %.2f s", sysid,
                             self._ports[sysid], self._ready[sysid])
                    if on_ready is not None:
                        on_ready(sysid, self._ports[sysid], self._ready[sysid])
        return self.ready

    def stop(self, timeout_s: float | None = None) -> dict[int, int]:
        """SIGTERM every live child, wait up to ``timeout_s``, SIGKILL the rest; sysid -> code.

        The default deadline grows with N (5 s + 0.5 s per vehicle): each vehicle spends a
        few hundred ms of CPU tearing down its interpreter, and N of them on a busy 2-core
        machine need seconds before the last one is scheduled (seen at N = 25, load 16).
        """
        if timeout_s is None:
            timeout_s = 5.0 + 0.5 * len(self._procs)
        for proc in self._procs.values():
            if proc.poll() is None:
                try:
                    proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout_s
        for sysid, proc in self._procs.items():
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("vehicle sysid=%d (pid %d) ignored SIGTERM for %.1f s: SIGKILL",
                            sysid, proc.pid, timeout_s)
                proc.kill()
                proc.wait()
        for f in self._logs:
            f.close()
        self._logs.clear()
        return {s: p.returncode for s, p in self._procs.items()}

    def __enter__(self) -> "Swarm":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def run(args) -> int:
    """``mavswarm sitl``: launch, report readiness, run until a signal or a vehicle exits."""
    starts = resolve_starts(args.scenario, args.vehicles, args.spacing)
    config = SwarmConfig(starts=starts, base_port=args.base_port, speedup=args.speedup,
                         model=DynamicsModel(args.model), outs=tuple(args.out),
                         log_level=args.log_level)
    timeout_s = getattr(args, "ready_timeout", None) or default_ready_timeout_s(len(starts))
    swarm = Swarm(config)
    signals_seen: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        signals_seen.append(signum)
        swarm.request_stop()

    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    handled = (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD)
    old = {s: signal.signal(s, on_signal if s != signal.SIGCHLD else lambda *_: None) for s in handled}
    old_wakeup = signal.set_wakeup_fd(wake_w)
    try:
        return _run_swarm(swarm, timeout_s, signals_seen, wake_r)
    finally:
        codes = swarm.stop()
        if codes:
            _say("STOPPED " + " ".join(f"sysid={s}:{c}" for s, c in codes.items()))
        signal.set_wakeup_fd(old_wakeup)
        for s, h in old.items():
            signal.signal(s, h)
        os.close(wake_r)
        os.close(wake_w)


def _say(text: str) -> None:
    print(text, flush=True)


def _run_swarm(swarm: Swarm, timeout_s: float, signals_seen: list[int], wake_r: int) -> int:
    try:
        swarm.start()
    except PortInUseError as exc:
        print(f"mavswarm sitl: error: {exc}", file=sys.stderr, flush=True)
        return ExitCode.PORT_IN_USE
    _say(f"STARTED n={len(swarm.sysids)} base_port={swarm.config.base_port} "
         f"speedup={swarm.config.speedup} epoch={swarm.epoch_unix_s:.6f} "
         f"pids={','.join(str(p) for p in swarm.pids.values())}")
    try:
        swarm.wait_ready(timeout_s, on_ready=lambda s, p, t: _say(
            f"READY sysid={s} port={p} pid={swarm.pids[s]} after_s={t:.2f}"))
    except SwarmInterrupted:
        _say(f"STOPPING on {signal.Signals(signals_seen[0]).name} (before all were ready)")
        return ExitCode.OK
    except VehicleExitedError as exc:
        print(f"mavswarm sitl: error: {exc}; stopping the swarm", file=sys.stderr, flush=True)
        return ExitCode.VEHICLE_EXITED
    except NotReadyError as exc:
        print(f"mavswarm sitl: error: {exc}; stopping the swarm", file=sys.stderr, flush=True)
        return ExitCode.NOT_READY
    _say(f"ALL READY n={len(swarm.sysids)}")
    while not signals_seen:
        exits = swarm.poll()
        if exits:
            for e in exits:
                print(f"mavswarm sitl: error: {e.describe()} unexpectedly; stopping the swarm",
                      file=sys.stderr, flush=True)
            return ExitCode.VEHICLE_EXITED
        # Block until a signal (SIGCHLD included) writes to the wake-up pipe; the timeout
        # is only a safety net in case a signal was coalesced.
        select.select([wake_r], [], [], 5.0)
        try:
            while os.read(wake_r, 512):
                pass
        except BlockingIOError:
            pass
    _say(f"STOPPING on {signal.Signals(signals_seen[0]).name}")
    return ExitCode.OK
