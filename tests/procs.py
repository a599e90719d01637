"""Shared helpers for tests that run real ``mavswarm vehicle`` processes on loopback.

- :func:`free_udp_port`: a UDP port that is free right now (bind port 0, read it back).
- :class:`VehicleProc`: start ``python -m mavswarm vehicle ...`` and stop it by PID
  (SIGTERM, then SIGKILL after a grace period), as a context manager, so a failing test
  still stops it. stdout/stderr go to files (shown by :meth:`VehicleProc.logs`).
- :func:`connect`: a pymavlink client (``udpout``) that the vehicle learns as a peer from
  its first datagram, with a GCS identity (sysid 255); ``signing=`` a key signs everything it
  sends and accepts only validly signed frames (pymavlink's own verifier).
- :func:`key_file`: a signing passphrase file (mode 0600) and its key, for ``--signing-key``.
- :func:`drain`: drop what a client left unread (a full socket buffer drops new datagrams,
  such as the COMMAND_ACK a test is about to wait for).
- :func:`formation_windows`: when a live run's followers may form, given the offline run
  that flies the same (threshold-robust: see its docstring).
- :func:`wait_msg`: poll for a message with a deadline (never a sleep as readiness), sending
  GCS heartbeats meanwhile (every 0.2 s wall) so the vehicle's GCS-lost failsafe, which
  counts simulated seconds, stays quiet at any test speed-up.

Usage::

    with VehicleProc(sysid=1, speedup=4) as v:
        gcs = connect(v.port)
        hb = wait_msg(gcs, "HEARTBEAT")
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

__all__ = ["REPO", "free_udp_port", "VehicleProc", "connect", "drain", "wait_msg", "send_heartbeat", "mav",
           "key_file", "PASSPHRASE", "udp_drops"]

REPO = Path(__file__).resolve().parents[1]
READY_TIMEOUT_S = 60.0  # generous: the machine is shared
GCS_SYSID, GCS_COMPID = 255, 190
PASSPHRASE = "test-swarm-passphrase-0123456789"


def key_file(directory: Path, passphrase: str = PASSPHRASE) -> tuple[Path, bytes]:
    """A ``--signing-key`` file (mode 0600) in ``directory``, and the 32-byte key it stands for."""
    from vehicles.mavlink_signing import key_from_passphrase

    path = Path(directory) / "signing.key"
    path.write_text(passphrase + "\n")
    path.chmod(0o600)
    return path, key_from_passphrase(passphrase)


def udp_drops(port: int) -> int:
    """Datagrams the kernel dropped (receive buffer full) on the IPv4 UDP sockets bound to
    ``port``, from /proc/net/udp: what a flood test sent but the vehicle never saw."""
    total = 0
    with open("/proc/net/udp") as f:
        next(f)
        for line in f:
            fields = line.split()
            if int(fields[1].rsplit(":", 1)[1], 16) == port:
                total += int(fields[-1])
    return total


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free at the time of the call."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def send_heartbeat(conn) -> None:
    conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)


def connect(port: int, host: str = "127.0.0.1", signing: bytes | None = None, compid: int = GCS_COMPID):
    """A pymavlink connection that sends to the vehicle (it answers to our source address)."""
    conn = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=GCS_SYSID,
                                      source_component=compid, dialect="common")
    if signing is not None:
        conn.setup_signing(signing, sign_outgoing=True, allow_unsigned_callback=None)
    send_heartbeat(conn)
    return conn


def drain(conn) -> int:
    """Discard every datagram waiting on the client's socket; returns how many."""
    n = 0
    while True:
        try:
            conn.port.recv(65535)
        except OSError:  # BlockingIOError: nothing left
            return n
        n += 1


def wait_msg(conn, types: str | Sequence[str], timeout_s: float = 20.0,
             cond: Callable[[Any], bool] | None = None, keepalive: bool = True):
    """The first message of ``types`` for which ``cond`` holds; AssertionError after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    next_hb = 0.0
    wanted = [types] if isinstance(types, str) else list(types)
    while True:
        now = time.monotonic()
        if now >= deadline:
            raise AssertionError(f"no {wanted} (matching) within {timeout_s} s")
        if keepalive and now >= next_hb:
            send_heartbeat(conn)
            next_hb = now + 0.2
        m = conn.recv_match(type=wanted, blocking=True, timeout=min(0.1, deadline - now))
        if m is not None and (cond is None or cond(m)):
            return m


class VehicleProc:
    """One ``mavswarm vehicle`` subprocess; ``with`` starts it and always stops it.

    ``neighbours`` > 0: the vehicle runs inside a ``mavswarm vehicle-host`` together with that
    many other vehicles (system ids after ``sysid``, ports of their own), so a test can check
    that a vehicle of a host behaves as a vehicle alone (``--x/--y/--z/--yaw-deg`` in ``extra``
    become its start; the other flags go to the host)."""

    def __init__(self, sysid: int = 1, *, port: int | None = None, speedup: float = 4.0,
                 extra: Sequence[str] = (), log_level: str = "INFO", neighbours: int = 0) -> None:
        self.sysid = sysid
        self.port = port or free_udp_port()
        if neighbours:
            start = {"--x": "0", "--y": "0", "--z": "0", "--yaw-deg": "0"}
            rest, it = [], iter(extra)
            for flag in it:
                if flag in start:
                    start[flag] = next(it)
                else:
                    rest.append(flag)
            specs = [f"{sysid},{self.port},{start['--x']},{start['--y']},{start['--z']},{start['--yaw-deg']}"]
            specs += [f"{sysid + k},{free_udp_port()},{2.0 * k},-5,0,0" for k in range(1, neighbours + 1)]
            self.args = [sys.executable, "-m", "mavswarm", "vehicle-host", *[f"--vehicle={v}" for v in specs],
                         "--speedup", str(speedup), "--log-level", log_level, *rest]
        else:
            self.args = [sys.executable, "-m", "mavswarm", "vehicle", "--sysid", str(sysid), "--port",
                         str(self.port), "--speedup", str(speedup), "--log-level", log_level, *extra]
        self.proc: subprocess.Popen | None = None
        self._dir = tempfile.TemporaryDirectory(prefix=f"vehicle{sysid}-")
        self.stdout_path = Path(self._dir.name) / "stdout"
        self.stderr_path = Path(self._dir.name) / "stderr"

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def start(self) -> VehicleProc:
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.proc = subprocess.Popen(self.args, cwd=REPO, stdout=out, stderr=err, stdin=subprocess.DEVNULL)
        return self

    def wait_ready(self, conn, timeout_s: float = READY_TIMEOUT_S):
        """Ready = a HEARTBEAT from our sysid seen (not a READY line, not a sleep)."""
        deadline = time.monotonic() + timeout_s
        while self.proc.poll() is None and time.monotonic() < deadline:
            try:
                return wait_msg(conn, "HEARTBEAT", 0.5, lambda m: m.get_srcSystem() == self.sysid)
            except AssertionError:
                continue
        raise AssertionError(f"vehicle {self.sysid} not ready (rc={self.proc.poll()}):\n{self.logs()}")

    def stop(self, grace_s: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL after ``grace_s``; returns the exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(grace_s)
        return self.proc.returncode

    def logs(self) -> str:
        return "".join(p.read_text(errors="replace") for p in (self.stdout_path, self.stderr_path) if p.exists())

    def __enter__(self) -> VehicleProc:
        return self.start()

    def __exit__(self, *exc) -> None:
        try:
            self.stop()
        finally:
            self._dir.cleanup()


def formation_windows(offline_dir: Path, slack_s: float = 1.0) -> dict[int, tuple[float, float]]:
    """Per follower of the offline run in ``offline_dir`` (its run.csv): the times within
    which a live run that flies the same may report its ``time_to_formation_s``. That is
    ``slack_s`` around when the offline error settles below the threshold +- 1 cm. An error
    that lingers near the threshold (Example One's follower 3 at 0.0956-0.0993 m for 0.6 s)
    crosses it a sample earlier or later for a millimetre of difference. Only followers
    that form offline are listed; the upper end is infinite if the error never settles
    below the threshold - 1 cm."""
    from gcs.control.convergence import CONVERGED_BELOW_M, time_to_converge
    from gcs.runlog import read_run_log

    log = read_run_log(offline_dir / "run.csv")
    out: dict[int, tuple[float, float]] = {}
    for s in log.follower_sysids:
        t, e = log.vehicles[s]["t_s"], log.vehicles[s]["error_m"]
        early, late = (time_to_converge(t, e, CONVERGED_BELOW_M + d) for d in (0.01, -0.01))
        if early is not None:
            out[s] = (early - slack_s, float("inf") if late is None else late + slack_s)
    return out
