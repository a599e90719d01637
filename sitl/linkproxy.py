"""``mavswarm link-proxy``: simulated MAVLink links (loss, delay, jitter), a UDP proxy in front
of each vehicle, both directions. There is no tc netem or iptables here, so the launcher
(``mavswarm sitl`` / ``demo`` with ``--link-loss`` and friends, or a scenario's loss windows)
binds the vehicles to private loopback ports and this process to their public ports.

Every client address a public port hears gets its own upstream socket to the vehicle, so the
vehicle still sees each ground station as a peer of its own. Each datagram's fate (lost, or
its delay) is drawn per vehicle and direction from the schedule's seed
(:class:`gcs.links.impair.Impairer`); delays are simulated seconds (``--speedup``). Loss
windows are in scenario time: the swarm's epoch, shifted by ``t0 SECONDS`` datagrams on the
control port (the demo sends the sim time of its scenario's t = 0). docs/faults.md.
"""

from __future__ import annotations

import json
import logging
import selectors
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

from gcs.links.impair import DelayLine, FaultSchedule, Impairer, Impairment, LossWindow

__all__ = ["ProxyLink", "LinkProxy", "ProxyProcess", "schedule_to_json", "schedule_from_json", "private_ports"]

log = logging.getLogger(__name__)

_MAX_DATAGRAM = 65535
_CLIENT_IDLE_S = 60.0  # an upstream socket of a client silent this long (wall) is closed


@dataclass(frozen=True)
class ProxyLink:
    """Vehicle ``sysid``: clients reach ``public_port``; the vehicle listens on ``vehicle_port``."""

    sysid: int
    public_port: int
    vehicle_port: int

    def spec(self) -> str:
        return f"{self.sysid},{self.public_port},{self.vehicle_port}"

    @classmethod
    def from_spec(cls, text: str) -> ProxyLink:
        try:
            a, b, c = (int(v) for v in text.split(","))
        except ValueError:
            raise ValueError(f"a link is SYSID,PUBLIC_PORT,VEHICLE_PORT, got {text!r}") from None
        return cls(a, b, c)


def _imp_json(i: Impairment) -> list[float]:
    return [i.loss, i.delay_s, i.jitter_s]


def schedule_to_json(s: FaultSchedule) -> str:
    """The MAVLink part of a schedule (base impairment, loss windows, seed) for the proxy's flag."""
    return json.dumps({"base": _imp_json(s.mavlink), "seed": s.seed,
                       "windows": [[w.t0_s, w.t1_s, _imp_json(w.impairment), sorted(w.agents)]
                                   for w in s.windows if w.mavlink]})


def schedule_from_json(text: str) -> FaultSchedule:
    try:
        d = json.loads(text)
        windows = tuple(LossWindow(float(t0), float(t1), Impairment(*imp), frozenset(int(a) for a in ids),
                                   True, False) for t0, t1, imp, ids in d.get("windows", []))
        return FaultSchedule(mavlink=Impairment(*d["base"]), windows=windows, seed=int(d.get("seed", 0)))
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"bad --schedule: {exc}") from None


class LinkProxy:
    """The proxy's sockets and loop (``serve`` until ``stop``)."""

    def __init__(self, links: Sequence[ProxyLink], schedule: FaultSchedule, *, bind: str = "127.0.0.1",
                 vehicle_host: str = "127.0.0.1", epoch_unix_s: float | None = None, speedup: float = 1.0,
                 control_port: int = 0) -> None:
        if not speedup > 0:
            raise ValueError(f"speed-up must be > 0, got {speedup!r}")
        self.schedule, self.speedup = schedule, float(speedup)
        self.epoch_unix_s = time.time() if epoch_unix_s is None else float(epoch_unix_s)
        self.t0_sim_s = 0.0  # scenario t = 0 on the vehicles' clock (control datagram)
        self._sel = selectors.DefaultSelector()
        self._line = DelayLine()
        self._stop = threading.Event()
        self._socks: list[socket.socket] = []
        self._clients: dict[tuple[int, tuple[str, int]], tuple[socket.socket, list[float]]] = {}
        self._imp: dict[tuple[int, str], Impairer] = {}
        self.forwarded = self.dropped = 0
        for ln in links:
            pub = self._socket(bind, ln.public_port)
            self._sel.register(pub, selectors.EVENT_READ, ("public", ln, (vehicle_host, ln.vehicle_port)))
        self._control = self._socket("127.0.0.1", control_port)
        self._sel.register(self._control, selectors.EVENT_READ, ("control", None, None))

    @property
    def control_port(self) -> int:
        return int(self._control.getsockname()[1])

    def _socket(self, host: str, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((host, port))
        except OSError:
            s.close()
            self.close()
            raise
        s.setblocking(False)
        self._socks.append(s)
        return s

    def scenario_time(self) -> float:
        return (time.time() - self.epoch_unix_s) * self.speedup - self.t0_sim_s

    def _fate(self, sysid: int, direction: str) -> float | None:
        key = (sysid, direction)
        if key not in self._imp:
            self._imp[key] = Impairer(f"{self.schedule.seed}:mavlink:{sysid}:{direction}")
        return self._imp[key].fate(self.schedule.mavlink_at(self.scenario_time(), sysid))

    def _forward(self, sysid: int, direction: str, sock: socket.socket, data: bytes, to: tuple[str, int]) -> None:
        delay = self._fate(sysid, direction)
        if delay is None:
            self.dropped += 1
            return
        if delay <= 0.0:
            self._send(sock, data, to)
        else:
            self._line.put(time.monotonic() + delay / self.speedup, (sock, data, to))

    def _send(self, sock: socket.socket, data: bytes, to: tuple[str, int]) -> None:
        try:
            sock.sendto(data, to)
            self.forwarded += 1
        except OSError as e:  # the far end is not up (yet), or gone
            log.debug("send to %s: %s", to, e)

    def _upstream(self, ln: ProxyLink, client: tuple[str, int], pub: socket.socket) -> socket.socket:
        key = (ln.sysid, client)
        entry = self._clients.get(key)
        if entry is None:
            up = self._socket("127.0.0.1", 0)
            self._sel.register(up, selectors.EVENT_READ, ("upstream", ln, (pub, client)))
            entry = self._clients[key] = (up, [time.monotonic()])
            log.info("vehicle %d: new client %s:%d", ln.sysid, *client)
        entry[1][0] = time.monotonic()
        return entry[0]

    def _drop_idle(self) -> None:
        now = time.monotonic()
        for key, (up, seen) in list(self._clients.items()):
            if now - seen[0] > _CLIENT_IDLE_S:
                self._sel.unregister(up)
                up.close()
                self._socks.remove(up)
                del self._clients[key]

    def _readable(self, sock: socket.socket, what: str, ln: Any, where: Any) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from an earlier send
                continue
            if what == "control":
                self._on_control(data)
            elif what == "public":
                self._forward(ln.sysid, "up", self._upstream(ln, addr, sock), data, where)
            else:
                pub, client = where
                self._forward(ln.sysid, "down", pub, data, client)

    def _on_control(self, data: bytes) -> None:
        words = data.decode("ascii", "replace").split()
        if len(words) == 2 and words[0] == "t0":
            try:
                self.t0_sim_s = float(words[1])
                log.info("scenario t = 0 at sim %.3f s", self.t0_sim_s)
            except ValueError:
                pass

    def serve(self) -> None:
        last_idle = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            for item in self._line.pop_due(now):
                sock, data, to = cast(tuple[socket.socket, bytes, tuple[str, int]], item)
                self._send(sock, data, to)
            timeout = min(0.5, max(0.0, self._line.next_due - time.monotonic()))
            for key, _ in self._sel.select(timeout):
                what, ln, where = key.data
                self._readable(key.fileobj, what, ln, where)  # type: ignore[arg-type]
            if now - last_idle > 5.0:
                self._drop_idle()
                last_idle = now

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        for s in self._socks:
            s.close()
        self._socks.clear()


class ProxyProcess:
    """A ``mavswarm link-proxy`` child of the launcher: started, told the scenario's t = 0,
    stopped by PID (SIGTERM, then SIGKILL)."""

    def __init__(self, links: Sequence[ProxyLink], schedule: FaultSchedule, *, bind: str, epoch_unix_s: float,
                 speedup: float, python: str = sys.executable, log_level: str = "WARNING",
                 stdout: Any = None, preexec_fn: Any = None) -> None:
        self.control_port = _free_udp_port()
        cmd = [python, "-m", "mavswarm", "link-proxy", *[f"--link={ln.spec()}" for ln in links],
               f"--schedule={schedule_to_json(schedule)}", f"--bind={bind}", f"--epoch={epoch_unix_s:.6f}",
               f"--speedup={speedup!r}", f"--control-port={self.control_port}", f"--log-level={log_level}"]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=stdout or subprocess.DEVNULL,
                                     stderr=subprocess.STDOUT if stdout else None, process_group=0,
                                     preexec_fn=preexec_fn, close_fds=True)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def set_t0(self, t0_sim_s: float) -> None:
        """The scenario's t = 0 on the vehicles' clock (loss windows are in scenario time)."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(f"t0 {t0_sim_s!r}".encode(), ("127.0.0.1", self.control_port))

    def stop(self, timeout_s: float = 5.0) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return int(self.proc.returncode)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def private_ports(n: int) -> list[int]:
    """``n`` loopback UDP ports free right now (the vehicles' private ports behind the proxy)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()
