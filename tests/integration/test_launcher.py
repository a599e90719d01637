"""The swarm launcher with real vehicle processes on loopback.

Crash policy under test (documented in sitl/launcher.py and docs/faults.md): when a vehicle
(host) exits unexpectedly, ``mavswarm sitl`` reports it (its sysids, exit code/signal) and
keeps the others running (they may be in the air); on SIGINT/SIGTERM it stops them and exits
with ExitCode.VEHICLE_EXITED. Every test stops what it started, by PID.
Hosts of many vehicles: tests/integration/test_vehicle_host.py.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from sitl.launcher import ExitCode, Swarm, SwarmConfig, VehicleExitedError, free_base_port
from sitl.scenarios import grid_starts

pytestmark = pytest.mark.integration

READY_TIMEOUT_S = 90.0  # the machine is shared: generous, never a timing assertion
REPO = Path(__file__).resolve().parents[2]


def gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def kill_tree(proc: subprocess.Popen, children: list[psutil.Process]) -> None:
    """Last-resort cleanup for a test that failed half-way: SIGKILL by PID, then reap."""
    for c in children:
        try:
            c.kill()
        except psutil.NoSuchProcess:
            pass
    if proc.poll() is None:
        proc.kill()
    proc.wait(10)


class SitlProcess:
    """``mavswarm sitl`` as a subprocess; stdout read line by line with a deadline."""

    def __init__(self, args: list[str], tmp_path: Path):
        self.stderr_path = tmp_path / f"sitl-{len(list(tmp_path.glob('sitl-*.stderr')))}.stderr"
        self._stderr = open(self.stderr_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "mavswarm", "sitl", *args],
                                     cwd=REPO, stdout=subprocess.PIPE, stderr=self._stderr,
                                     stdin=subprocess.DEVNULL)
        self.lines: list[str] = []
        self._buf = b""
        self.children: list[psutil.Process] = []

    def wait_line(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            for line in self.lines:
                if line.startswith(prefix):
                    return line
            left = deadline - time.monotonic()
            if left <= 0 or (self.proc.poll() is not None and not self._read(0)):
                raise AssertionError(f"no {prefix!r} line; stdout={self.lines} "
                                     f"stderr={self.stderr()[-2000:]}")
            self._read(left)

    def _read(self, timeout_s: float) -> bool:
        r, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        if not r:
            return False
        chunk = os.read(self.proc.stdout.fileno(), 65536)
        self._buf += chunk
        *done, self._buf = self._buf.split(b"\n")
        self.lines += [d.decode() for d in done]
        return bool(chunk)

    def rest(self) -> list[str]:
        while self._read(5.0):
            pass
        return self.lines

    def stderr(self) -> str:
        self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")

    def close(self) -> None:
        try:
            now = psutil.Process(self.proc.pid).children(recursive=True)
        except psutil.NoSuchProcess:
            now = []
        kill_tree(self.proc, self.children + now)
        self.proc.stdout.close()
        self._stderr.close()


@pytest.fixture
def sitl(tmp_path):
    started: list[SitlProcess] = []

    def launch(*args: str) -> SitlProcess:
        p = SitlProcess(list(args), tmp_path)
        started.append(p)
        return p
    try:
        yield launch
    finally:
        for p in started:
            p.close()


def test_three_vehicles_come_up_and_all_stop():
    base = free_base_port(3)
    swarm = Swarm(SwarmConfig(starts=grid_starts(3, 2.0), base_port=base))
    with swarm:
        ready = swarm.wait_ready(READY_TIMEOUT_S)
        assert set(ready) == {1, 2, 3}
        pids = swarm.pids
        assert all(not gone(pid) for pid in pids.values())
        assert swarm.poll() == ()
    assert all(gone(pid) for pid in pids.values())
    # the ports are released again
    assert all(_bindable(base + k) for k in (1, 2, 3))


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def wait_exit_without_reaping(pid: int, timeout_s: float) -> None:
    """Block until ``pid`` exits (pidfd, so the launcher's Popen still reaps it)."""
    fd = os.pidfd_open(pid)
    try:
        select.select([fd], [], [], timeout_s)
    finally:
        os.close(fd)


def test_swarm_poll_reports_a_killed_vehicle_once():
    swarm = Swarm(SwarmConfig(starts=grid_starts(2, 2.0), base_port=free_base_port(2)))
    with swarm:
        swarm.wait_ready(READY_TIMEOUT_S)
        pids = swarm.pids
        os.kill(pids[2], signal.SIGKILL)
        wait_exit_without_reaping(pids[2], 30.0)
        exits = swarm.poll()
        assert [(e.sysid, e.pid, e.returncode) for e in exits] == [(2, pids[2], -signal.SIGKILL)]
        assert "sysid=2" in exits[0].describe() and "SIGKILL" in exits[0].describe()
        assert swarm.poll() == ()  # reported once
        assert not gone(pids[1])  # the class reports; the policy belongs to its user
    assert all(gone(pid) for pid in pids.values())


def test_wait_ready_fails_at_once_when_a_vehicle_dies_before_its_heartbeat():
    swarm = Swarm(SwarmConfig(starts=grid_starts(3, 2.0), base_port=free_base_port(3)))
    with swarm:
        pids = swarm.pids
        os.kill(pids[3], signal.SIGKILL)
        with pytest.raises(VehicleExitedError, match="sysid=3 .* killed by SIGKILL") as info:
            swarm.wait_ready(READY_TIMEOUT_S)
        assert [e.sysid for e in info.value.exits] == [3]
    assert all(gone(pid) for pid in pids.values())


def test_vehicles_start_where_the_scenario_puts_them():
    """Example One's starts arrive at the vehicles: LOCAL_POSITION_NED is (y, x, -z) of ENU."""
    from pymavlink import mavutil

    from sitl.scenarios import ScenarioName, scenario_starts

    starts = scenario_starts(ScenarioName.LINE)
    swarm = Swarm(SwarmConfig(starts=starts, base_port=free_base_port(3)))
    with swarm:
        swarm.wait_ready(READY_TIMEOUT_S)
        for start in starts:
            link = mavutil.mavlink_connection(f"udpout:127.0.0.1:{swarm.ports[start.sysid]}",
                                              source_system=255, dialect="common")
            try:
                link.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                        mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                msg = link.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=30)
            finally:
                link.close()
            assert msg is not None and msg.get_srcSystem() == start.sysid
            x, y, z = start.p_enu_m
            assert (msg.x, msg.y, msg.z) == pytest.approx((y, x, -z), abs=0.05)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_sitl_command_stops_all_children_on_signal(sitl, signum):
    """One process per vehicle (``--vehicles-per-host 1``): each a plain ``mavswarm vehicle``."""
    base = free_base_port(3)
    p = sitl("--vehicles", "3", "--vehicles-per-host", "1", "--base-port", str(base), "--log-level", "WARNING")
    p.wait_line("ALL READY", READY_TIMEOUT_S)
    p.children = psutil.Process(p.proc.pid).children(recursive=True)
    ready = sorted(int(line.split()[1].split("=")[1]) for line in p.lines if line.startswith("READY"))
    assert ready == [1, 2, 3]
    assert len(p.children) == 3
    flags = [dict(a.split("=", 1) for a in c.cmdline() if a.startswith("--") and "=" in a)
             for c in p.children]
    assert len({f["--epoch"] for f in flags}) == 1 and {f["--speedup"] for f in flags} == {"1.0"}
    assert sorted(int(f["--port"]) - base for f in flags) == [1, 2, 3]
    p.proc.send_signal(signum)
    assert p.proc.wait(60) == ExitCode.OK
    assert any(line.startswith(f"STOPPING on {signal.Signals(signum).name}") for line in p.rest())
    assert all(gone(c.pid) for c in p.children)


def test_sitl_command_reports_a_crashed_vehicle_and_keeps_the_rest_flying(sitl):
    base = free_base_port(3)
    p = sitl("--scenario", "line", "--vehicles-per-host", "1", "--base-port", str(base), "--log-level", "WARNING")
    p.wait_line("ALL READY", READY_TIMEOUT_S)
    p.children = psutil.Process(p.proc.pid).children(recursive=True)
    victim = next(c for c in p.children if "--sysid=2" in c.cmdline())
    victim.kill()
    others = [c for c in p.children if c.pid != victim.pid]
    deadline = time.monotonic() + 30
    while "vehicle sysid=2" not in p.stderr() and time.monotonic() < deadline:
        time.sleep(0.1)
    err = p.stderr()
    assert "vehicle sysid=2" in err and "killed by SIGKILL" in err and "the other 2 host(s) keep running" in err
    assert p.proc.poll() is None and all(c.is_running() for c in others)  # the others are not stopped under it
    p.proc.send_signal(signal.SIGTERM)
    assert p.proc.wait(60) == ExitCode.VEHICLE_EXITED
    assert all(gone(c.pid) for c in p.children)


@pytest.mark.parametrize("content, match", [
    ("[[vehicle]]\nsysid = 1\n", "missing key 'position'"),
    ("[[vehicle]\n", "not valid TOML"),
    ("[[vehicle]]\nsysid = 1\nposition = [0, 0, -3]\n", "below the ground"),
])
def test_sitl_command_rejects_bad_scenario_files(sitl, tmp_path, content, match):
    bad = tmp_path / "bad.toml"
    bad.write_text(content)
    p = sitl("--scenario", str(bad), "--base-port", str(free_base_port(3)))
    assert p.proc.wait(60) == 2
    p.children = []
    err = p.stderr()
    assert match in err and str(bad) in err and "Traceback" not in err
    assert not any(line.startswith("STARTED") for line in p.rest())


def test_sitl_command_rejects_missing_file_and_count_mismatch(sitl, tmp_path):
    p = sitl("--scenario", str(tmp_path / "missing.toml"))
    assert p.proc.wait(60) == 2 and "cannot read starts file" in p.stderr()
    q = sitl("--scenario", "spiral", "--vehicles", "5")
    assert q.proc.wait(60) == 2 and "defines 3 vehicles" in q.stderr()


def test_sitl_command_refuses_a_busy_port(sitl):
    base = free_base_port(2)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        squatter.bind(("127.0.0.1", base + 2))
        p = sitl("--vehicles", "2", "--base-port", str(base))
        assert p.proc.wait(60) == ExitCode.PORT_IN_USE
    assert f"{base + 2} (sysid 2)" in p.stderr()
    assert not any(line.startswith("STARTED") for line in p.rest())


@pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG is Linux-only")
def test_vehicles_die_with_a_killed_launcher(sitl):
    """Even SIGKILL of ``mavswarm sitl`` (no clean-up possible) leaves no vehicle behind."""
    p = sitl("--vehicles", "2", "--vehicles-per-host", "1", "--base-port", str(free_base_port(2)),
             "--log-level", "WARNING")
    p.wait_line("ALL READY", READY_TIMEOUT_S)
    p.children = psutil.Process(p.proc.pid).children(recursive=True)
    assert len(p.children) == 2
    p.proc.kill()
    p.proc.wait(30)
    _, alive = psutil.wait_procs(p.children, timeout=60)
    assert alive == []
