"""The formation service live: real vehicle processes, MAVLink on loopback UDP, Zenoh on
loopback TCP, free ports, every process stopped by PID (also on failure).

- a short Example One run (``mavswarm demo --headless``) reaches formation and leaves
  metrics.json, run.csv and readable .tlog files, and flies what ``mavswarm simulate`` flies;
- the swap scenario keeps d_safe live with the separation constraints, and not without;
- SIGINT of ``mavswarm demo --headless`` leaves no process behind and readable logs;
- a spread swarm (``mavswarm formation --agent 1`` and ``--agent 2`` in two processes):
  killing the leader's process makes the follower hold and exit; pausing it (SIGSTOP) past
  the hold age holds the follower, which resumes by itself when the leader does.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from gcs.runlog import read_run_log
from gcs.service.outcome import ExitCode
from sitl.launcher import Swarm, SwarmConfig, free_base_port
from sitl.ports import free_tcp_port
from sitl.scenarios import builtin_scenario
from sitl.signing_key import load_signing_key, swarm_signing_key
from tests.procs import REPO, formation_windows

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

pytestmark = pytest.mark.timeout(240)


class Proc:
    """A ``python -m mavswarm ...`` child, output to a file, stopped by PID on exit."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.log = log
        self._out = open(log, "wb")
        self.p = subprocess.Popen([sys.executable, "-m", "mavswarm", *args], cwd=REPO, stdout=self._out,
                                  stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, grace_s: float = 30.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self._out.close()
        return self.p.returncode


def swarm_key():
    """The test session's swarm key file, which the `mavswarm formation` processes use by default."""
    return swarm_signing_key("default")[0]


def viewer_security(swarm: str = "default"):
    """A viewer's credentials in the swarm's default secrets directory, which the processes a
    test starts without ``--bus-credentials`` use too (tests/conftest.py keeps it per session)."""
    from gcs.links.zenoh.credentials import swarm_bus_security
    from gcs.links.zenoh.security import VIEWER
    return swarm_bus_security(swarm, None, VIEWER)[0]


def kill_tree(procs: list[psutil.Process]) -> None:
    for q in procs:
        try:
            q.kill()
        except psutil.Error:
            pass


def poll(pred, timeout_s: float, proc: Proc | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if proc is not None and proc.p.poll() is not None:
            return bool(pred())
        time.sleep(0.2)
    return False


def rows(path: Path) -> int:
    try:
        return max(0, sum(1 for _ in open(path)) - 1)
    except FileNotFoundError:
        return 0


def tlog_types(path: Path) -> dict[str, int]:
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    seen: dict[str, int] = {}
    while (m := conn.recv_match()) is not None:
        seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
    conn.close()
    return seen


def _headless_demo(tmp_path: Path, scenario: str, duration_s: float, *flags: str) -> tuple[Path, dict, str]:
    """``mavswarm demo --headless`` at speed-up 2 to its end (exit 0): its log dir, metrics and output."""
    out = tmp_path / "run"
    demo = Proc(["demo", "--headless", "--scenario", scenario, "--duration", str(duration_s), "--speedup", "2",
                 f"--base-port={free_base_port(3)}", f"--log-dir={out}", "--log-level=WARNING", *flags],
                tmp_path / "demo.log")
    try:
        demo.p.wait(200)
    finally:
        rc = demo.stop()
    assert rc == 0, demo.text()
    return out, json.loads((out / "metrics.json").read_text()), demo.text()


@pytest.mark.parametrize("streams", ["auto", "lean"])  # lean: sampled on the 60 ms grid, the same flight
def test_demo_headless_reaches_formation_and_writes_logs(tmp_path, streams):
    out, m, text = _headless_demo(tmp_path, "line", 10, f"--streams={streams}")
    assert m["scenario"] == "line" and m["info"] == "full" and m["live"] is True
    # the story at the end, as `mavswarm simulate` tells it, and its figures
    assert "line / full: leader error" in text and "follower 3: formation error" in text
    assert (out / "figures" / "trajectories_3d.png").is_file() and (out / "figures" / "rotors_2.png").is_file()
    assert m["leader"]["tracking_error_final_m"] < 0.3, m["leader"]
    for f in m["followers"]:  # offline after 10 s: 0.014 and 0.047 m
        assert f["formation_error_final_m"] < 0.5, f
    assert m["latency_ms"]["median"] is not None
    log = read_run_log(out / "run.csv")
    assert sorted(log.vehicles) == [1, 2, 3] and len(log.vehicles[1]["t_s"]) >= 30
    for s in (1, 2, 3):
        seen = tlog_types(out / f"vehicle-{s}.tlog")
        assert seen.get("HEARTBEAT", 0) > 5 and seen.get("LOCAL_POSITION_NED", 0) > 100, seen
        sent = "SET_ACTUATOR_CONTROL_TARGET" if s == 1 else "SET_ATTITUDE_TARGET"
        assert seen.get(sent, 0) >= 30, seen
    # Live flies what the offline runner flies (timed setpoints + lockstep): the same states
    # at the same step times, hence the same formation times.
    from sitl.offline import OfflineConfig, simulate_to_dir
    off = simulate_to_dir(OfflineConfig(builtin_scenario("line"), duration_s=10.0), tmp_path / "offline",
                          figures=False)
    assert m["leader"]["time_to_track_s"] == pytest.approx(off["leader"]["time_to_track_s"], abs=1.0)
    olog = read_run_log(tmp_path / "offline" / "run.csv")
    windows = formation_windows(tmp_path / "offline")  # (within 1 s, threshold-robust)
    for f in m["followers"]:
        if f["sysid"] in windows:
            lo, hi = windows[f["sysid"]]
            assert f["time_to_formation_s"] is not None and lo <= f["time_to_formation_s"] <= hi, (f, windows)
    for s in (1, 2, 3):
        live, ref = log.vehicles[s], olog.vehicles[s]
        n = min(len(live["t_s"]), len(ref["t_s"]))
        np.testing.assert_allclose(live["t_s"][:n], ref["t_s"][:n], atol=1e-6)
        for c in ("x_m", "y_m", "z_m"):
            np.testing.assert_allclose(live[c][:n], ref[c][:n], atol=0.05, err_msg=f"vehicle {s} {c}")


@pytest.mark.parametrize("avoid", [True, False])
def test_live_swap_keeps_d_safe_with_avoidance_and_not_without(tmp_path, avoid):
    """Two followers start in each other's slots (their straight paths cross): live, as
    offline, every pair stays at or above d_safe with the separation constraints, and the two
    pass closer without them."""
    _, m, _ = _headless_demo(tmp_path, "swap", 8, "--no-figures", *([] if avoid else ["--no-avoidance"]))
    assert m["min_separation_pair"] == [2, 3], m["min_separation_pair"]
    d_safe = builtin_scenario("swap").d_safe_m
    assert (m["min_separation_m"] >= d_safe) is avoid, (m["min_separation_m"], d_safe)


def test_sigint_of_demo_leaves_no_process_and_readable_logs(tmp_path):
    out = tmp_path / "run"
    demo = Proc(["demo", "--headless", "--scenario", "line", "--duration", "120", "--speedup", "2",
                 f"--base-port={free_base_port(3)}", f"--log-dir={out}", "--log-level=WARNING"],
                tmp_path / "demo.log")
    children: list[psutil.Process] = []
    try:
        assert poll(lambda: rows(out / "run.csv") >= 15, 150, demo), demo.text()
        children = psutil.Process(demo.p.pid).children(recursive=True)
        assert len(children) >= 2  # the vehicle hosts (3 vehicles over one host per core)
        demo.p.send_signal(signal.SIGINT)
        rc = demo.p.wait(90)
        assert rc == 0, demo.text()
        gone, alive = psutil.wait_procs(children, timeout=10)
        assert not alive, f"left behind: {alive}"
    finally:
        demo.stop()
        kill_tree(children)
    log = read_run_log(out / "run.csv")
    assert len(log.vehicles[1]["t_s"]) >= 5
    assert json.loads((out / "metrics.json").read_text())["control_steps"] >= 5
    assert tlog_types(out / "vehicle-2.tlog").get("SET_ATTITUDE_TARGET", 0) >= 5


def _leader_and_follower(tmp_path, duration_s: float, speedup: float):
    """Common flags of a 2-process spread swarm (line: leader 1, follower 2)."""
    base = free_base_port(2)
    z_leader, z_follower = free_tcp_port(), free_tcp_port()
    starts = tuple(s for s in builtin_scenario("line").starts if s.sysid in (1, 2))
    common = ["--scenario=line", f"--duration={duration_s}", f"--speedup={speedup}", f"--base-port={base}",
              "--log-level=INFO"]
    swarm = Swarm(SwarmConfig(starts=starts, base_port=base, speedup=speedup, log_dir=tmp_path / "vehicles",
                              signing_key_file=swarm_key()))
    leader_args = ["formation", "--agent=1", "--followers-wait=0", f"--zenoh-listen=tcp/127.0.0.1:{z_leader}",
                   f"--log-dir={tmp_path / 'l'}", *common]
    follower_args = ["formation", "--agent=2", f"--zenoh-listen=tcp/127.0.0.1:{z_follower}",
                     f"--zenoh-connect=tcp/127.0.0.1:{z_leader}", f"--log-dir={tmp_path / 'f'}", *common]
    return swarm, leader_args, follower_args


def test_spread_swarm_follower_holds_and_exits_when_its_leader_dies(tmp_path):
    """SIGKILL of the leader's process: the follower stops flying on its data (stale ->
    HOLD, or at once when the leader's liveliness token goes) and exits by itself, with
    AGENT_LOST (the run did not succeed; docs/faults.md)."""
    swarm, leader_args, follower_args = _leader_and_follower(tmp_path, 120, 2.0)
    with swarm:
        swarm.wait_ready(60)
        leader = Proc(leader_args, tmp_path / "leader.log")
        follower = Proc(follower_args, tmp_path / "follower.log")
        try:
            assert poll(lambda: rows(tmp_path / "f" / "run-2.csv") >= 10, 150, follower), \
                follower.text() + leader.text()
            leader.stop(signal.SIGKILL)  # the leader's agent dies: its data ages on the bus
            rc = follower.p.wait(60)
            text = follower.text()
            assert rc in (ExitCode.AGENT_LOST, ExitCode.FAILSAFE), text  # its vehicle may have held on its own
            assert "the leader's process (agent 1) is gone" in text or "HOLD until it is fresh again" in text, text
            assert "scenario done" in text or "the run ends" in text, text
        finally:
            leader.stop(signal.SIGKILL)
            follower.stop()
    log = read_run_log(tmp_path / "f" / "run-2.csv")
    assert list(log.vehicles) == [2]


def test_spread_swarm_held_follower_resumes_when_its_leader_comes_back(tmp_path):
    """SIGSTOP of the leader's process for longer than the hold age (6 T sim), SIGCONT: the
    follower holds on the stale data, then, fresh again, streams a setpoint, re-enters
    OFFBOARD by itself, converges, and both processes exit at the end of the scenario."""
    swarm, leader_args, follower_args = _leader_and_follower(tmp_path, 26, 2.0)
    with swarm:
        swarm.wait_ready(60)
        # The stopped leader process sends no heartbeat either: its vehicle would land on the
        # 3 s (1.5 s wall) GCS-loss failsafe, which the follower's hold detection plus this
        # test's polling can exceed. Here the leader is to come back, so give it 20 s.
        from gcs.links.mavlink.link import LinkConfig, MavlinkLink
        signed = LinkConfig(signing=load_signing_key(swarm_key()))  # the vehicles refuse unsigned writes
        with MavlinkLink(1, swarm.config.base_port + 1, config=signed) as link:
            link.wait_connected(10)
            link.set_param("COM_DL_LOSS_T", 20.0)
        follower = Proc(follower_args, tmp_path / "follower.log")  # first: it waits for fresh data
        leader = Proc(leader_args, tmp_path / "leader.log")
        try:
            assert poll(lambda: rows(tmp_path / "f" / "run-2.csv") >= 10, 150, follower), \
                follower.text() + leader.text()
            leader.p.send_signal(signal.SIGSTOP)
            try:  # hold age 1.8 s sim = 0.9 s wall at speed-up 2; well under Zenoh's 10 s lease
                assert poll(lambda: "HOLD until it is fresh again" in follower.text(), 20, follower), follower.text()
            finally:
                leader.p.send_signal(signal.SIGCONT)
            assert poll(lambda: "back in OFFBOARD" in follower.text(), 30, follower), follower.text() + leader.text()
            # The stopped leader's vehicle held on its own failsafe meanwhile: the leader says so.
            assert leader.p.wait(120) in (ExitCode.OK, ExitCode.FAILSAFE), leader.text()
            assert follower.p.wait(60) == 0, follower.text()  # its leader finished: it did too
        finally:
            leader.p.send_signal(signal.SIGCONT)
            leader.stop()
            follower.stop()
    m = json.loads((tmp_path / "f" / "metrics-2.json").read_text())
    assert m["follower_holds"] >= 1 and m["follower_resumes"] >= 1 and m["held_followers"] == [], m
    assert m["followers"][0]["formation_error_final_m"] < 0.5, m["followers"][0]


def test_viewer_commands_over_zenoh_drive_the_service(tmp_path):
    from gcs.control.info import InfoPattern as WireInfo
    from gcs.links.wire import StateFull, StateLimited, WireMode
    from gcs.links.wire.command import Command
    from gcs.links.zenoh.bus import ZenohBus, poll_until
    from gcs.links.zenoh.config import BusConfig
    from gcs.links.zenoh.keys import Role

    sc = builtin_scenario("line")
    base, zport = free_base_port(3), free_tcp_port()
    with Swarm(SwarmConfig(starts=sc.starts, base_port=base, speedup=2.0, log_dir=tmp_path / "v",
                           signing_key_file=swarm_key())) as swarm:
        swarm.wait_ready(60)
        svc = Proc(["formation", "--wait-start", f"--zenoh-listen=tcp/127.0.0.1:{zport}", "--speedup=2",
                    f"--base-port={base}", "--log-level=INFO"], tmp_path / "service.log")
        try:
            with ZenohBus(BusConfig.loopback("default", None, [zport], security=viewer_security()), node_id=9) as bus:
                bus.watch_alive()
                bus.subscribe_telemetry()
                assert poll_until(lambda: (Role.SERVICE, 0) in bus.alive(), 90), svc.text()
                # the service's status: answered at once by its queryable, then put on changes
                from gcs.links.wire.status import ServicePhase
                bus.subscribe_service_status()
                bus.subscribe_states(None)
                assert poll_until(lambda: bus.latest_service_status() is not None, 30), svc.text()
                st = bus.latest_service_status()
                assert (st.phase, st.scenario, st.speedup, st.leader) == (ServicePhase.IDLE, "line", 2.0, 1)
                assert st.followers == (2, 3) and all(st.neighbours(i) for i in st.followers)

                def phase():
                    return bus.latest_service_status().phase

                def mode(s):
                    t = bus.latest_telemetry().get(s)
                    return None if t is None else t.mode

                assert not bus.send_command(Command.hold(), 5).accepted  # not running yet
                # the below-ground check needs the leader's height: wait for its telemetry
                assert poll_until(lambda: bus.latest_telemetry().get(1) is not None, 30), svc.text()
                r = bus.send_command(Command.set_speedup(60.0), 5)
                assert not r.accepted and "(0, 50]" in r.message
                r = bus.send_command(Command.set_offset(2, (2.0, 0.0, -5.0)), 5)
                assert not r.accepted and "below the ground" in r.message
                before = bus.latest_service_status().slot(2)
                new = (before[0], before[1] + 1.0, before[2])
                assert bus.send_command(Command.set_offset(2, new), 5).accepted  # the formation changes
                assert poll_until(lambda: bus.latest_service_status().slot(2) == new, 30), svc.text()
                assert bus.send_command(Command.start(), 5).accepted
                assert poll_until(lambda: phase() is ServicePhase.RUNNING, 30), svc.text()
                r = bus.send_command(Command.start(), 5)
                assert not r.accepted and "RUNNING" in r.message
                assert poll_until(lambda: mode(2) is WireMode.OFFBOARD and mode(1) is WireMode.OFFBOARD, 60), \
                    svc.text()
                # a live speed-up: every vehicle's SIM_SPEEDUP, the status follows, the run flies on
                r = bus.send_command(Command.set_speedup(3.0), 5)
                assert r.accepted and "speed-up 3" in r.message, r.message
                assert poll_until(lambda: bus.latest_service_status().speedup == 3.0, 30), svc.text()

                def kinds(kind, after_s=-1.0):  # every agent's latest state is ``kind``, stamped after after_s
                    st = [bus.latest_state(s) for s in (1, 2, 3)]
                    return all(isinstance(m, kind) and m.t_sim_s > after_s for m in st)

                # P2 -> P3 while RUNNING: from the step the reply names, everyone publishes StateLimited
                assert poll_until(lambda: kinds(StateFull), 30), svc.text()
                r = bus.send_command(Command.set_info_pattern(WireInfo.LIMITED), 5)
                assert r.accepted and "from step" in r.message and "StateLimited" in r.message, r.message
                t_switch = float(r.message.split("sim time ")[1].split(" s")[0])
                assert poll_until(lambda: kinds(StateLimited), 30), svc.text()
                assert poll_until(lambda: bus.latest_service_status().info is WireInfo.LIMITED, 30), svc.text()
                assert poll_until(lambda: kinds(StateLimited, t_switch + 1.0), 30), svc.text()  # still flying
                assert phase() is ServicePhase.RUNNING
                assert bus.send_command(Command.hold(), 5).accepted
                assert poll_until(lambda: phase() is ServicePhase.HELD, 30), svc.text()
                assert poll_until(lambda: mode(3) in (WireMode.HOLD, WireMode.ON_GROUND), 60), svc.text()
                assert bus.send_command(Command.resume(), 5).accepted
                assert poll_until(lambda: mode(3) is WireMode.OFFBOARD, 60), svc.text()
                # the run goes on under P3 to the scenario's end, in formation
                assert poll_until(lambda: phase() is ServicePhase.FINISHED, 90), svc.text()
                errs = {s: bus.latest_telemetry()[s].error_m for s in (2, 3)}
                assert all(e is not None and e < 0.5 for e in errs.values()), errs
                assert bus.send_command(Command.land(), 5).accepted
                assert poll_until(lambda: mode(1) is WireMode.LAND, 60), svc.text()
        finally:
            assert svc.stop() == 0, svc.text()


def test_demo_viewer_connects_where_the_service_listens(tmp_path):
    """``mavswarm demo --zenoh-listen tcp/0.0.0.0:P`` (not headless): the viewer process is
    told to connect to tcp/127.0.0.1:P, and a bus connected the same way sees the service."""
    from gcs.links.zenoh.bus import ZenohBus, poll_until
    from gcs.links.zenoh.config import BusConfig
    from gcs.links.zenoh.keys import Role

    zport, http = free_tcp_port(), free_tcp_port()
    demo = Proc(["demo", "--scenario=line", "--speedup=2", f"--base-port={free_base_port(3)}",
                 f"--zenoh-listen=tcp/0.0.0.0:{zport}", f"--port={http}", "--log-level=WARNING"],
                tmp_path / "demo.log")
    children: list[psutil.Process] = []

    def viewer() -> psutil.Process | None:
        try:
            kids = psutil.Process(demo.p.pid).children(recursive=True)
        except psutil.Error:
            return None
        children[:] = kids
        return next((k for k in kids if "view" in k.cmdline()[3:4]), None)

    try:
        assert poll(lambda: viewer() is not None, 150, demo), demo.text()
        connect = [a.split("=", 1)[1] for a in viewer().cmdline() if a.startswith("--zenoh-connect=")]
        assert connect == [f"tls/127.0.0.1:{zport}"], viewer().cmdline()  # the bus is authenticated: TLS
        with ZenohBus(BusConfig(swarm="default", connect=tuple(connect), security=viewer_security()), node_id=9) as bus:
            bus.watch_alive()
            assert poll_until(lambda: (Role.SERVICE, 0) in bus.alive(), 90), demo.text()
            assert poll_until(lambda: (Role.LEADER, 1) in bus.alive(), 30), demo.text()
    finally:
        demo.stop(signal.SIGINT, grace_s=60)
        psutil.wait_procs(children, timeout=10)
        kill_tree(children)


def test_spread_swarm_one_process_per_agent_reaches_formation(tmp_path):
    """1 leader + 3 followers (V with follower-follower edges), each agent its own
    ``mavswarm formation --agent S`` process on Zenoh: every follower ends near its slot,
    and each process leaves its own run-<S>.csv and metrics-<S>.json."""
    sc = builtin_scenario("line").with_followers(3)
    base, z1 = free_base_port(len(sc.starts)), free_tcp_port()
    common = ["--scenario=line", "--followers=3", "--duration=15", "--speedup=1", f"--base-port={base}",
              "--log-level=WARNING"]
    agents: dict[int, Proc] = {}
    with Swarm(SwarmConfig(starts=sc.starts, base_port=base, speedup=1.0, log_dir=tmp_path / "v",
                           signing_key_file=swarm_key())) as swarm:
        swarm.wait_ready(60)
        try:
            for s in sc.formation.followers:  # before the leader: they wait for it on the bus
                agents[s] = Proc(["formation", f"--agent={s}", f"--zenoh-listen=tcp/127.0.0.1:{free_tcp_port()}",
                                  f"--zenoh-connect=tcp/127.0.0.1:{z1}", f"--log-dir={tmp_path / str(s)}", *common],
                                 tmp_path / f"agent-{s}.log")
            agents[1] = Proc(["formation", "--agent=1", f"--zenoh-listen=tcp/127.0.0.1:{z1}",
                              f"--log-dir={tmp_path / '1'}", *common], tmp_path / "agent-1.log")
            for a in agents.values():
                a.p.wait(180)
        finally:
            codes = {s: a.stop() for s, a in agents.items()}
    assert all(c == 0 for c in codes.values()), {s: (c, agents[s].text()) for s, c in codes.items()}
    lead = json.loads((tmp_path / "1" / "metrics-1.json").read_text())
    assert lead["leader"]["tracking_error_final_m"] < 0.3, lead["leader"]
    # The processes start together, at the leader's t_0: the offline runner's formation times.
    from sitl.offline import OfflineConfig, simulate_to_dir
    off = simulate_to_dir(OfflineConfig(sc, duration_s=15.0), tmp_path / "offline", figures=False)
    off_t = {f["sysid"]: f["time_to_formation_s"] for f in off["followers"]}
    windows = formation_windows(tmp_path / "offline")
    for s in sc.formation.followers:
        m = json.loads((tmp_path / str(s) / f"metrics-{s}.json").read_text())
        assert m["leader"] is None and [f["sysid"] for f in m["followers"]] == [s]
        assert m["followers"][0]["formation_error_final_m"] < 0.5, (s, m["followers"][0])
        assert m["control_steps"] >= 30 and m["held_followers"] == [], m
        if s in windows:
            t = m["followers"][0]["time_to_formation_s"]
            assert t is not None and windows[s][0] <= t <= windows[s][1], (s, t, windows, off_t)


def _service_with_viewer_bus(tmp_path, extra: list[str]):
    """A swarm of Example One at speed-up 2, ``mavswarm formation`` on it with ``extra``
    flags, and a viewer's Zenoh bus that sees the service alive: yields (svc, bus, log dir)."""
    from gcs.links.zenoh.bus import ZenohBus, poll_until
    from gcs.links.zenoh.config import BusConfig
    from gcs.links.zenoh.keys import Role

    sc = builtin_scenario("line")
    base, zport, out = free_base_port(3), free_tcp_port(), tmp_path / "run"
    with Swarm(SwarmConfig(starts=sc.starts, base_port=base, speedup=2.0, log_dir=tmp_path / "v",
                           signing_key_file=swarm_key())) as swarm:
        swarm.wait_ready(60)
        svc = Proc(["formation", f"--zenoh-listen=tcp/127.0.0.1:{zport}", "--speedup=2", f"--base-port={base}",
                    f"--log-dir={out}", "--log-level=INFO", *extra], tmp_path / "service.log")
        try:
            with ZenohBus(BusConfig.loopback("default", None, [zport], security=viewer_security()), node_id=9) as bus:
                bus.watch_alive()
                bus.subscribe_telemetry()
                assert poll_until(lambda: (Role.SERVICE, 0) in bus.alive(), 90), svc.text()
                yield svc, bus, out
        finally:
            svc.stop()


def test_set_offset_over_zenoh_moves_the_follower_to_its_new_slot(tmp_path):
    """Example One live for 15 s; follower 2's slot is moved to d = (3, 0, 2) m early on:
    the run log's error of follower 2 (measured from leader + its slot now) falls under
    0.1 m before the end (and ends under 0.3 m: on this shared machine it was seen to ring
    at 0.1-0.2 m late in the run), and its target is the leader plus the NEW slot."""
    from gcs.links.wire.command import Command

    gen = _service_with_viewer_bus(tmp_path, ["--duration=15"])
    svc, bus, out = next(gen)
    try:
        assert poll_until_rows(out / "run.csv", 10, svc), svc.text()  # running: slots move under way
        r = bus.send_command(Command.set_offset(2, (3.0, 0.0, 2.0)), 5)
        assert r.accepted, r.message
        svc.p.wait(120)
    finally:
        gen.close()
    assert svc.p.returncode == 0, svc.text()
    log = read_run_log(out / "run.csv")
    f2, lead = log.vehicles[2], log.vehicles[1]
    n = min(len(f2["t_s"]), len(lead["t_s"]))
    slot = [f2[f"target_{a}_m"][n - 1] - lead[f"{a}_m"][n - 1] for a in "xyz"]
    assert slot == pytest.approx([3.0, 0.0, 2.0], abs=1e-6), slot  # the error is from the new slot
    err = np.asarray(f2["error_m"])
    assert float(np.min(err[n // 2:])) < 0.1 and float(err[-1]) < 0.3, np.round(err, 3)
    assert float(np.max(err[:n // 3])) > 1.0, np.round(err, 3)  # it moved there: 3 m from its old slot


def poll_until_rows(path: Path, n: int, proc: Proc) -> bool:
    return poll(lambda: rows(path) >= n, 90, proc)


def test_set_scenario_while_held_flies_the_new_scenario_from_its_start(tmp_path):
    """Line for a few seconds, HOLD, SET_SCENARIO spiral (refused while RUNNING, accepted
    held), RESUME: the line's log is kept as run.1.csv, run.csv starts at t = 0 on the
    spiral, and the leader's tracking error of it falls."""
    from gcs.links.wire.command import Command

    gen = _service_with_viewer_bus(tmp_path, ["--wait-start", "--duration=20"])
    svc, bus, out = next(gen)
    try:
        assert bus.send_command(Command.start(), 5).accepted
        assert poll_until_rows(out / "run.csv", 3 * 12, svc), svc.text()  # ~3.6 s of line (T = 0.3 s, 3 rows a step)
        r = bus.send_command(Command.set_scenario("spiral"), 5)
        assert not r.accepted and "RUNNING" in r.message, r.message
        assert bus.send_command(Command.hold(), 5).accepted
        r = bus.send_command(Command.set_scenario("nosuch"), 5)
        assert not r.accepted and "unknown scenario" in r.message, r.message
        r = bus.send_command(Command.set_scenario("spiral"), 5)
        assert r.accepted and "SpiralReference" in r.message and "RESUME" in r.message, r.message
        assert poll(lambda: (out / "run.1.csv").is_file(), 30, svc), svc.text()
        assert bus.send_command(Command.resume(), 5).accepted
        # 20 s of spiral (67 steps of T = 0.3 s, 3 rows a step): then FINISHED, held
        assert poll(lambda: rows(out / "run.csv") >= 3 * 67, 120, svc), svc.text()
        assert poll(lambda: "scenario done" in svc.text(), 30, svc), svc.text()
    finally:
        gen.close()
    line = read_run_log(out / "run.1.csv").vehicles[1]
    assert len(line["t_s"]) >= 12 and float(line["target_x_m"][0]) != pytest.approx(10.0, abs=0.3)
    lead = read_run_log(out / "run.csv").vehicles[1]
    t, err = np.asarray(lead["t_s"]), np.asarray(lead["error_m"])
    back = 0  # the spiral's t = 0
    assert t[back] == pytest.approx(0.0, abs=1e-9) and np.all(np.diff(t) > 0) and len(t) >= 60
    spiral = err[back:]
    assert float(spiral[-1]) < 0.5 and float(spiral[-1]) < 0.25 * float(np.max(spiral[:20])), spiral[::5]
    assert float(lead["target_x_m"][back]) == pytest.approx(10.0, abs=0.3)  # eq. (28) at t = 0: (10, 0, 0)
