"""Vehicle hosts: many vehicles in one process, each its own MAVLink endpoint (real UDP, loopback).

- ``mavswarm vehicle-host`` with 20 vehicles: every one answers on its own port with its
  own system id (heartbeat, a parameter read), and one of them arms and takes off while the
  others stay on the ground;
- ``--bind``: a host bound to 127.0.0.2 answers there;
- ``mavswarm sitl`` spreads vehicles over hosts, and a host that dies is reported with its
  vehicles and its exit code, the others stopped;
- bad input (too many vehicles, ports beyond 65535, a bad vehicle spec) is a one-line error
  and starts nothing.

Every process is stopped by PID, also on failure.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import psutil
import pytest

from sitl.launcher import ExitCode, free_base_port
from tests.integration.test_launcher import READY_TIMEOUT_S, SitlProcess, gone
from tests.procs import REPO, connect, drain, mav, wait_msg

pytestmark = pytest.mark.integration

HOLD_MODE = (4 << 16) | (3 << 24)


class HostProc:
    """``mavswarm vehicle-host`` as a subprocess, stopped by PID (SIGTERM, then SIGKILL)."""

    def __init__(self, specs: list[str], *extra: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "mavswarm", "vehicle-host",
                                      *[f"--vehicle={v}" for v in specs], "--log-level", "WARNING", *extra],
                                     cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(30)
        return self.proc.returncode

    def __enter__(self) -> HostProc:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()


def _command(conn, sysid: int, cmd: int, *params: float):
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(sysid, 1, cmd, 0, *p)
    return wait_msg(conn, "COMMAND_ACK", 30, lambda m: m.command == cmd and m.get_srcSystem() == sysid)


def test_a_host_of_20_vehicles_each_its_own_endpoint():
    base = free_base_port(20)
    specs = [f"{s},{base + s},{2.0 * s},0,0,0" for s in range(1, 21)]
    flyer = 13
    with HostProc(specs, "--speedup", "4") as host:
        conns = {}
        try:
            for s in range(1, 21):
                conns[s] = c = connect(base + s)
                hb = wait_msg(c, "HEARTBEAT", READY_TIMEOUT_S, lambda m: m.get_srcComponent() == 1)
                assert hb.get_srcSystem() == s and hb.type == mav.MAV_TYPE_QUADROTOR
            for s, c in conns.items():
                drain(c)  # a full socket buffer would drop the reply
                c.mav.param_request_read_send(s, 1, b"PHY_MASS_KG", -1)
                pv = wait_msg(c, "PARAM_VALUE", 30, lambda m: m.param_id == "PHY_MASS_KG")
                assert pv.get_srcSystem() == s and pv.param_value == pytest.approx(1.4)
                lpn = wait_msg(c, "LOCAL_POSITION_NED")
                assert lpn.get_srcSystem() == s and lpn.y == pytest.approx(2.0 * s, abs=1e-6)  # its own start
            c = conns[flyer]
            drain(c)
            assert _command(c, flyer, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
            nan = float("nan")
            assert _command(c, flyer, mav.MAV_CMD_NAV_TAKEOFF, *[nan] * 7).result == mav.MAV_RESULT_ACCEPTED
            wait_msg(c, "LOCAL_POSITION_NED", 60, lambda m: m.z < -1.85)
            wait_msg(c, "HEARTBEAT", 30, lambda m: m.custom_mode == HOLD_MODE
                     and m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            for s in (1, 12, 14, 20):  # the others did not move and are not armed
                drain(conns[s])
                assert wait_msg(conns[s], "LOCAL_POSITION_NED").z == pytest.approx(0.0, abs=1e-9)
                assert not wait_msg(conns[s], "HEARTBEAT").base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        finally:
            for c in conns.values():
                c.close()
        assert host.stop() == 0
        ready = host.proc.stdout.read().decode().splitlines()
        assert ready == [f"READY sysid={s} port={base + s}" for s in range(1, 21)]


def test_bind_address():
    port = free_base_port(1, "127.0.0.2") + 1
    with HostProc([f"5,{port},0,0,0,0"], "--bind", "127.0.0.2") as host:
        c = connect(port, host="127.0.0.2")
        try:
            assert wait_msg(c, "HEARTBEAT", READY_TIMEOUT_S, lambda m: m.get_srcComponent() == 1).get_srcSystem() == 5
        finally:
            c.close()
        assert psutil.Process(host.proc.pid).net_connections(kind="udp")[0].laddr == ("127.0.0.2", port)
        assert host.stop() == 0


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


def test_sitl_spreads_vehicles_over_hosts_and_reports_a_dead_host(sitl):
    base = free_base_port(6)
    p = sitl("--vehicles", "6", "--vehicles-per-host", "3", "--base-port", str(base), "--log-level", "WARNING")
    p.wait_line("ALL READY", READY_TIMEOUT_S)
    ready = sorted(int(line.split()[1].split("=")[1]) for line in p.lines if line.startswith("READY"))
    assert ready == [1, 2, 3, 4, 5, 6]
    p.children = psutil.Process(p.proc.pid).children(recursive=True)
    assert len(p.children) == 2 and all("vehicle-host" in c.cmdline() for c in p.children)
    victim = next(c for c in p.children if any(a.startswith(f"--vehicle=4,{base + 4},") for a in c.cmdline()))
    victim.kill()
    needle = f"vehicle host (pid {victim.pid}) of sysids 4-6 (ports {base + 4}-{base + 6}) exited: killed by SIGKILL"
    deadline = time.monotonic() + 60
    while needle not in p.stderr() and time.monotonic() < deadline:
        time.sleep(0.1)
    err = p.stderr()
    assert needle in err and "the other 1 host(s) keep running" in err, err  # docs/faults.md: the others fly on
    assert p.proc.poll() is None
    p.proc.send_signal(signal.SIGTERM)
    assert p.proc.wait(60) == ExitCode.VEHICLE_EXITED
    assert all(gone(c.pid) for c in p.children)


@pytest.mark.parametrize("args, needle", [
    (["sitl", "--vehicles", "251"], "only system ids 1..250 are free"),
    (["sitl", "--vehicles", "40", "--base-port", "65500"], "outside 1024..65535"),
    (["sitl", "--vehicles", "3", "--bind", "not-an-address"], "IPv4"),
    (["vehicle-host", "--vehicle", "1,70000,0,0,0,0"], "port must be an integer in 1024..65535"),
    (["vehicle-host", "--vehicle", "1,15000,0,0"], "SYSID,PORT,X,Y,Z,YAW_DEG"),
    (["vehicle-host", "--vehicle", "1,15000,0,0,0,0", "--vehicle", "1,15001,0,0,0,0"],
     "system ids of a host must be unique"),
    (["vehicle", "--sysid", "3", "--bind", "300.1.1.1"], "IPv4"),
    (["vehicle", "--sysid", "3", "--x", "1e300"], "10000 m from the origin"),
    (["vehicle", "--sysid", "3", "--z", "1e9"], "10000 m from the origin"),
    (["vehicle", "--sysid", "3", "--yaw-deg", "1e300"], "yaw must be within"),
    (["vehicle", "--sysid", "3", "--x", "nan"], "must be finite"),
    (["vehicle", "--sysid", "3", "--epoch", "1e300"], "epoch must be a UNIX time"),
    (["vehicle", "--sysid", "3", "--speedup", "1000"], "speedup must be a number in [0.01, 50]"),
    (["vehicle", "--sysid", "3", "--param", "COM_OF_LOSS_T=100"], "COM_OF_LOSS_T must be in [0.05, 10]"),
    (["vehicle", "--sysid", "3", "--signing-key", "/no/such/key"], "/no/such/key is missing"),
    (["vehicle-host", "--vehicle", "1,15000,1e300,0,0,0"], "within 10000 m"),
    (["sitl", "--vehicles", "3", "--speedup", "100"], "speed-up must be in [0.01, 50]"),
    (["sitl", "--vehicles", "3", "--signing-key", "k", "--no-signing"], "not allowed with argument"),
])
def test_bad_input_is_a_one_line_error_and_starts_nothing(args, needle):
    r = subprocess.run([sys.executable, "-m", "mavswarm", *args], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r
    assert r.stdout == "" and len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, r.stderr
