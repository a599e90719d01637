"""Start, watch and stop a swarm of vehicles in a few host processes (``mavswarm sitl``).

``Swarm`` is the reusable part (``mavswarm demo`` and the tests use it): it spreads the
``VehicleStart`` s over host processes (``mavswarm vehicle-host``, many vehicles each, or
``mavswarm vehicle`` for a host of one; by default one host per CPU core, see
:meth:`SwarmConfig.hosts`), with ports from ``sitl.ports.vehicle_port`` and one shared epoch
and speed-up, so all vehicles agree on simulated time. A vehicle is
ready when its HEARTBEAT has been seen on loopback, never after a sleep: one UDP socket
sends a ground-station heartbeat to every vehicle port (which makes the launcher a peer
the vehicle streams to) and watches for the vehicles' heartbeats, so N vehicles cost one
socket, not N connections.

Every child is tracked by PID (``subprocess.Popen``), runs in its own process group (so
a terminal's Ctrl-C reaches only the launcher, which then stops the children in order)
and, on Linux, gets SIGTERM from the kernel if the launcher dies without cleaning up.
``stop()`` sends SIGTERM to each child, waits up to a deadline, then SIGKILLs stragglers.

Crash policy of ``mavswarm sitl`` (checked by the tests; docs/faults.md): if a host exits
while the swarm should be running, the launcher reports it (its vehicles' system ids and
ports, PID, exit code or signal) and keeps the others running, since the vehicles of a
formation in the air must not be stopped under it: the formation service withdraws the lost
vehicles and flies on. ``mavswarm sitl`` exits when every host has exited, or on
SIGINT/SIGTERM, with ``ExitCode.VEHICLE_EXITED`` if any host exited on its own, else 0.

With simulated MAVLink links (``links``: loss, delay, jitter; :mod:`sitl.linkproxy`) the
vehicles bind private loopback ports and a ``mavswarm link-proxy`` child serves their public
ones. Vehicles in ``solo`` get a host process of their own (a fault may kill or stop them).
"""

from __future__ import annotations

import ctypes
import enum
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from gcs.links.impair import FaultSchedule
from sitl.linkproxy import ProxyLink, ProxyProcess, private_ports
from sitl.ports import DEFAULT_BASE_PORT, MAX_SYSID, vehicle_port
from sitl.readiness import HeartbeatWatcher, free_base_port, port_is_free
from sitl.scenarios import VehicleStart
from vehicles.dynamics import DynamicsModel
from vehicles.host import HostedVehicle
from vehicles.param_table import MAX_SPEEDUP, MIN_SPEEDUP

__all__ = ["ExitCode", "SwarmConfig", "VehicleExit", "SwarmError", "PortInUseError",
           "VehicleExitedError", "NotReadyError", "SwarmInterrupted", "HeartbeatWatcher",
           "Swarm", "default_ready_timeout_s", "free_base_port"]

log = logging.getLogger(__name__)

_PING_PERIOD_S = 0.25  # how often an unready vehicle is re-sent our heartbeat


class ExitCode(enum.IntEnum):
    OK = 0
    VEHICLE_EXITED = 3
    NOT_READY = 4
    PORT_IN_USE = 5


@dataclass(frozen=True)
class SwarmConfig:
    """What to launch: the starts spread over host processes, sharing base port, epoch and
    speed-up, bound to ``bind``.

    ``vehicles_per_host`` None spreads the vehicles evenly over one host per CPU core (at
    most one host per vehicle); 1 runs every vehicle in its own ``mavswarm vehicle``.
    ``epoch_unix_s`` None means "the wall-clock time when start() runs". ``log_dir``
    None sends the hosts' stderr to ours and drops their stdout; otherwise each writes both
    to ``log_dir/vehicle-<sysid>.log`` (a host of one) or ``log_dir/host-<first>-<last>.log``.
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
    bind: str = "127.0.0.1"
    vehicles_per_host: int | None = None
    links: FaultSchedule | None = None  # simulated MAVLink links (a proxy in front of the vehicles)
    solo: frozenset[int] = frozenset()  # vehicles that get a host of their own
    signing_key_file: Path | None = None  # each host gets --signing-key (None: the vehicles run open)

    def __post_init__(self) -> None:
        starts = tuple(self.starts)
        if not starts or not all(isinstance(s, VehicleStart) for s in starts):
            raise ValueError("a swarm needs at least one VehicleStart")
        if len(starts) > MAX_SYSID:
            raise ValueError(f"{len(starts)} vehicles: only system ids 1..{MAX_SYSID} are free for vehicles "
                             f"(251..255 are kept for ground stations)")
        if self.vehicles_per_host is not None and not (isinstance(self.vehicles_per_host, int)
                                                       and self.vehicles_per_host >= 1):
            raise ValueError(f"vehicles per host must be an integer >= 1, got {self.vehicles_per_host!r}")
        sysids = [s.sysid for s in starts]
        if len(set(sysids)) != len(sysids):
            raise ValueError(f"system ids must be unique, got {sysids}")
        for s in sysids:
            vehicle_port(s, self.base_port)  # raises ValueError naming the bad port
        if not MIN_SPEEDUP <= self.speedup <= MAX_SPEEDUP:
            raise ValueError(f"speed-up must be in [{MIN_SPEEDUP:g}, {MAX_SPEEDUP:g}], got {self.speedup!r}")
        if self.epoch_unix_s is not None and not abs(self.epoch_unix_s) < float("inf"):
            raise ValueError(f"epoch must be finite, got {self.epoch_unix_s!r}")
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "model", DynamicsModel(self.model))
        object.__setattr__(self, "outs", tuple((str(h), int(p)) for h, p in self.outs))
        try:
            socket.inet_aton(self.bind)
            if self.bind.count(".") != 3:
                raise OSError
        except OSError:
            raise ValueError(f"bind address must be an IPv4 address, got {self.bind!r}") from None

    @property
    def proxied(self) -> bool:
        return self.links is not None and self.links.mavlink_active

    def hosts(self) -> list[tuple[VehicleStart, ...]]:
        """The starts of each host process, in sysid order: ``vehicles_per_host`` each, or by
        default N spread evenly over min(N, CPU cores) hosts; each ``solo`` vehicle alone."""
        ordered = sorted((s for s in self.starts if s.sysid not in self.solo), key=lambda s: s.sysid)
        out: list[tuple[VehicleStart, ...]] = [(s,) for s in self.starts if s.sysid in self.solo]
        n = len(ordered)
        if n:
            k = self.vehicles_per_host or -(-n // max(1, min(n, os.cpu_count() or 1)))
            n_hosts = -(-n // k)
            size, extra = divmod(n, n_hosts)  # as even as possible: sizes differ by at most one
            i = 0
            for h in range(n_hosts):
                m = size + (1 if h < extra else 0)
                out.append(tuple(ordered[i:i + m]))
                i += m
        return sorted(out, key=lambda h: h[0].sysid)

@dataclass(frozen=True)
class VehicleExit:
    """A host process that has ended (with every vehicle it simulated), and how."""

    sysids: tuple[int, ...]
    pid: int
    ports: tuple[int, ...]
    returncode: int

    @property
    def sysid(self) -> int:
        """The first of its vehicles (the only one of a host of one)."""
        return self.sysids[0]

    def describe(self) -> str:
        if self.returncode < 0:
            try:
                how = f"killed by {signal.Signals(-self.returncode).name}"
            except ValueError:
                how = f"killed by signal {-self.returncode}"
        else:
            how = f"exit code {self.returncode}"
        if len(self.sysids) == 1:
            return f"vehicle sysid={self.sysid} (pid {self.pid}, port {self.ports[0]}) exited: {how}"
        return (f"vehicle host (pid {self.pid}) of sysids {_ranges(self.sysids)} (ports {_ranges(self.ports)}) "
                f"exited: {how}")


def _ranges(values: Sequence[int]) -> str:
    """1,2,3,5 -> "1-3,5"."""
    out: list[str] = []
    vs = sorted(values)
    start = prev = vs[0]
    for v in vs[1:] + [None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        out.append(str(start) if start == prev else f"{start}-{prev}")
        if v is not None:
            start = prev = v
    return ",".join(out)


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
        self._hosts = config.hosts()
        self._procs: dict[int, subprocess.Popen] = {}  # host index -> its process
        self._ports = {s.sysid: vehicle_port(s.sysid, config.base_port) for s in config.starts}
        self._ready: dict[int, float] = {}
        self._reported: set[int] = set()
        self._logs: list = []
        self._stop_requested = False
        self._vehicle_ports = dict(self._ports)  # where the vehicles bind (private ones behind a proxy)
        self.proxy: ProxyProcess | None = None

    @property
    def sysids(self) -> tuple[int, ...]:
        return tuple(s.sysid for s in self.config.starts)

    @property
    def ports(self) -> dict[int, int]:
        return dict(self._ports)

    @property
    def pids(self) -> dict[int, int]:
        """sysid -> the PID of the process that simulates it."""
        return {s.sysid: self._procs[h].pid for h, starts in enumerate(self._hosts) if h in self._procs
                for s in starts}

    @property
    def host_pids(self) -> dict[int, tuple[int, ...]]:
        """PID of each host process -> the system ids it simulates."""
        return {self._procs[h].pid: tuple(s.sysid for s in starts) for h, starts in enumerate(self._hosts)
                if h in self._procs}

    def set_scenario_t0(self, t0_sim_s: float) -> None:
        """The scenario's t = 0 on the vehicles' clock, for the link proxy's loss windows."""
        if self.proxy is not None:
            self.proxy.set_t0(t0_sim_s)

    @property
    def ready(self) -> dict[int, float]:
        """sysid -> seconds from start() until its heartbeat was seen."""
        return dict(self._ready)

    def _command(self, starts: tuple[VehicleStart, ...]) -> list[str]:
        c = self.config
        shared = [f"--speedup={c.speedup!r}", f"--epoch={self.epoch_unix_s:.6f}", f"--model={c.model.value}",
                  f"--log-level={c.log_level}", f"--bind={c.bind}"] + [f"--out={h}:{p}" for h, p in c.outs]
        if c.signing_key_file is not None:
            shared.append(f"--signing-key={c.signing_key_file}")
        if len(starts) == 1:  # a host of one: the plain vehicle command
            start = starts[0]
            return [c.python, "-m", "mavswarm", "vehicle", f"--sysid={start.sysid}",
                    f"--port={self._vehicle_ports[start.sysid]}", f"--base-port={c.base_port}",
                    f"--x={start.p_enu_m[0]!r}", f"--y={start.p_enu_m[1]!r}",
                    f"--z={start.p_enu_m[2]!r}", f"--yaw-deg={math.degrees(start.yaw_rad)!r}", *shared]
        specs = [HostedVehicle(s.sysid, self._vehicle_ports[s.sysid], s.p_enu_m, s.yaw_rad).spec() for s in starts]
        return [c.python, "-m", "mavswarm", "vehicle-host", *[f"--vehicle={v}" for v in specs], *shared]

    def start(self) -> None:
        """Spawn every host. Raises PortInUseError (spawning nothing) if a port is taken."""
        if self._procs:
            raise SwarmError("swarm already started")
        bind = self.config.bind
        busy = {s: p for s, p in self._ports.items() if not port_is_free(p, bind)}
        if busy:
            raise PortInUseError(f"UDP port(s) already in use on {bind}: " + ", ".join(
                f"{p} (sysid {s})" for s, p in busy.items()) + "; choose another --base-port")
        c = self.config
        self.epoch_unix_s = time.time() if c.epoch_unix_s is None else c.epoch_unix_s
        self._t0 = time.monotonic()
        hook = _die_with_parent_hook(os.getpid()) if c.die_with_parent and sys.platform == "linux" else None
        if c.log_dir is not None:
            Path(c.log_dir).mkdir(parents=True, exist_ok=True)
        try:
            if c.proxied:
                self._start_proxy(hook)
            for h, starts in enumerate(self._hosts):
                first, last = starts[0].sysid, starts[-1].sysid
                stdout: IO[bytes] | int
                stderr: int | None
                if c.log_dir is not None:
                    name = f"vehicle-{first}.log" if len(starts) == 1 else f"host-{first}-{last}.log"
                    out = open(Path(c.log_dir) / name, "ab")
                    self._logs.append(out)
                    stdout, stderr = out, subprocess.STDOUT
                else:
                    stdout, stderr = subprocess.DEVNULL, None
                proc = subprocess.Popen(self._command(starts), stdin=subprocess.DEVNULL,
                                        stdout=stdout, stderr=stderr, process_group=0,
                                        preexec_fn=hook, close_fds=True)
                self._procs[h] = proc
                log.debug("spawned host of sysids %d..%d (%d vehicles), pid %d", first, last, len(starts), proc.pid)
        except BaseException:
            self.stop()
            raise

    def _start_proxy(self, hook: Callable[[], None] | None) -> None:
        """Private ports for the vehicles, and the link proxy on their public ones."""
        c = self.config
        assert c.links is not None and self.epoch_unix_s is not None
        private = private_ports(len(self._ports))
        self._vehicle_ports = dict(zip(sorted(self._ports), private))
        links = [ProxyLink(s, self._ports[s], self._vehicle_ports[s]) for s in sorted(self._ports)]
        out = open(Path(c.log_dir) / "link-proxy.log", "ab") if c.log_dir is not None else None
        if out is not None:
            self._logs.append(out)
        self.proxy = ProxyProcess(links, c.links, bind=c.bind, epoch_unix_s=self.epoch_unix_s, speedup=c.speedup,
                                  python=c.python, log_level=c.log_level, stdout=out, preexec_fn=hook)
        log.info("simulated MAVLink links (%s; %d loss windows): link proxy pid %d", c.links.mavlink.describe(),
                 sum(1 for w in c.links.windows if w.mavlink), self.proxy.pid)

    def request_stop(self) -> None:
        """Make a running wait_ready() raise SwarmInterrupted (safe from a signal handler)."""
        self._stop_requested = True

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested

    def poll(self) -> tuple[VehicleExit, ...]:
        """Hosts that have exited since the last poll (each reported once, with its vehicles)."""
        exits = []
        for h, proc in self._procs.items():
            if h not in self._reported and proc.poll() is not None:
                self._reported.add(h)
                sysids = tuple(s.sysid for s in self._hosts[h])
                exits.append(VehicleExit(sysids, proc.pid, tuple(self._ports[s] for s in sysids), proc.returncode))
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
        pending = set(self._ports) - set(self._ready)
        with HeartbeatWatcher(self.config.bind if self.config.bind != "0.0.0.0" else "127.0.0.1") as watcher:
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

        The default deadline grows with the number of processes (5 s + 0.5 s each): each
        spends a few hundred ms of CPU tearing down its interpreter, and many of them on a busy
        2-core machine need seconds before the last one is scheduled (seen at 25, load 16).
        Returns sysid -> the exit code of its host.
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
        for h, proc in self._procs.items():
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("host of sysids %s (pid %d) ignored SIGTERM for %.1f s: SIGKILL",
                            _ranges([s.sysid for s in self._hosts[h]]), proc.pid, timeout_s)
                proc.kill()
                proc.wait()
        if self.proxy is not None:
            self.proxy.stop()
        for f in self._logs:
            f.close()
        self._logs.clear()
        return {s.sysid: self._procs[h].returncode for h, starts in enumerate(self._hosts) if h in self._procs
                for s in starts}

    def __enter__(self) -> Swarm:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
