"""The Zenoh bus with real sessions: peer mode, multicast off, tcp/127.0.0.1, free ports.

Agents run in separate processes (``sys.executable -c AGENT``) that print one JSON line per
event; the test reads them with deadlines, and stops every process by PID in ``finally``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from gcs.control.info import InfoPattern
from gcs.links.wire import (
    Failsafe,
    Telemetry,
    WireMode,
    encode_state_full,
    encode_state_limited,
)
from gcs.links.wire.command import Command, CommandCode, ReplyStatus
from gcs.links.zenoh.bus import (
    BusConfig,
    CommandTimeout,
    SessionMode,
    ZenohBus,
    poll_until,
    to_zenoh_config,
)
from gcs.links.zenoh.keys import Role

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]
DEADLINE_S = 15.0

# One agent: publishes its state every 20 ms (FULL or LIMITED), subscribes to its peer's,
# checks the numbers against the formula both sides know, and reports as JSON lines.
AGENT = r"""
import json, signal, sys, threading, time
import numpy as np
from gcs.control.info import InfoPattern
from gcs.links.wire import StateFull
from gcs.links.zenoh.keys import Role
from gcs.links.zenoh.bus import BusConfig, ZenohBus

swarm, listen, connect, sysid, peer, info = sys.argv[1:7]
sysid, peer, info = int(sysid), int(peer), InfoPattern[info]
signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))
lock = threading.Lock()
def out(**kw):
    with lock:
        print(json.dumps(kw), flush=True)
def expected(i, k):
    x = np.array([i, k, 0.5, -1.0, 2.0, 3.0])
    plan = i + 1e-3 * k + 0.1 * np.arange(10)[:, None] + 0.01 * np.arange(3)[None, :]
    return x, plan
def on_state(m):
    x, plan = expected(m.sysid, m.seq)
    full = isinstance(m, StateFull)
    ok = bool(np.array_equal(m.x_tr, x) and np.array_equal(m.u_tr_first_m_s2, plan[0])
              and (not full or np.array_equal(m.plan_tr_m_s2, plan)))
    out(ev="got", src=m.sysid, seq=m.seq, kind="full" if full else "limited", ok=ok,
        n=m.horizon if full else 1)
bus = ZenohBus(BusConfig.loopback(swarm, int(listen), [int(p) for p in connect.split(",")]))
with bus:
    port = bus.declare_agent(sysid, Role.LEADER if sysid == 1 else Role.FOLLOWER)
    bus.subscribe_states([peer], on_state)
    bus.watch_alive(lambda role, i, up: out(ev="alive", role=role.name, id=i, up=up))
    out(ev="ready")
    k = 0
    while True:
        x, plan = expected(sysid, k)
        port.publish_state(info, 0.3 * k, x, plan)
        if k % 5 == 0:
            out(ev="stats", rejected={key: c.rejected for key, c in bus.rx_counters().items()},
                reasons={r.name: n for r, n in bus.rejections_by_reason().items()})
        k += 1
        time.sleep(0.02)  # the publishing cadence of this test agent, not a readiness wait
"""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class AgentProc:
    """A child agent process and the JSON events it printed."""

    def __init__(self, swarm: str, sysid: int, peer: int, info: InfoPattern, connect: list[int]):
        self.listen_port = free_port()
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen(
            [sys.executable, "-c", AGENT, swarm, str(self.listen_port),
             ",".join(map(str, connect)), str(sysid), str(peer), info.name],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.events: list[dict] = []
        self._q: queue.Queue[dict] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            try:
                self._q.put(json.loads(line))
            except json.JSONDecodeError:
                pass

    def wait_for(self, pred, timeout_s: float = DEADLINE_S) -> dict | None:
        """First event (already seen or new) for which ``pred`` holds, or None at the deadline."""
        for ev in self.events:
            if pred(ev):
                return ev
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                ev = self._q.get(timeout=min(left, 0.2))
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            self.events.append(ev)
            if pred(ev):
                return ev
        return None

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)

    def stderr_tail(self) -> str:
        return "" if self.proc.poll() is None else (self.proc.stderr.read() or "")[-2000:]


@pytest.fixture
def hub():
    """The test's own peer (a viewer): the others connect to it and find each other by gossip."""
    port = free_port()
    bus = ZenohBus(BusConfig.loopback("itest", port), node_id=0).open()
    try:
        bus.watch_alive()
        bus.subscribe_states()
        yield bus, port
    finally:
        bus.close()


@pytest.fixture
def spawn():
    procs: list[AgentProc] = []

    def _spawn(*args, **kw) -> AgentProc:
        p = AgentProc(*args, **kw)
        procs.append(p)
        return p
    try:
        yield _spawn
    finally:
        for p in procs:
            p.stop(signal.SIGKILL)


def test_two_processes_exchange_p2_and_p3(hub, spawn):
    bus, port = hub
    leader = spawn("itest", 1, 2, InfoPattern.FULL, [port])  # P2: shares its whole plan
    follower = spawn("itest", 2, 1, InfoPattern.LIMITED, [port])  # P3: x and u only
    got_full = follower.wait_for(lambda e: e["ev"] == "got" and e["src"] == 1 and e["seq"] > 3)
    assert got_full, f"follower never got the leader's state: {follower.stderr_tail()}"
    got_lim = leader.wait_for(lambda e: e["ev"] == "got" and e["src"] == 2 and e["seq"] > 3)
    assert got_lim, f"leader never got the follower's state: {leader.stderr_tail()}"
    assert (got_full["kind"], got_full["n"], got_full["ok"]) == ("full", 10, True)
    assert (got_lim["kind"], got_lim["n"], got_lim["ok"]) == ("limited", 1, True)
    assert all(e["ok"] for p in (leader, follower) for e in p.events if e["ev"] == "got")
    # latest value wins: the table only moves forward
    seqs = [e["seq"] for e in follower.events if e["ev"] == "got"]
    assert seqs == sorted(set(seqs))
    # what P3 saves over P2, as the hub counts it
    assert poll_until(lambda: all(bus.latest_state(i) is not None for i in (1, 2)), DEADLINE_S)
    rx = bus.rx_counters()
    full, lim = rx["mavswarm/itest/agent/1/state"], rx["mavswarm/itest/agent/2/state"]
    assert full.bytes == 307 * full.messages and lim.bytes == 89 * lim.messages


def test_corrupt_state_is_rejected_and_counted_while_good_ones_flow(hub, spawn):
    bus, port = hub
    leader = spawn("itest", 1, 2, InfoPattern.FULL, [port])
    follower = spawn("itest", 2, 1, InfoPattern.LIMITED, [port])
    assert follower.wait_for(lambda e: e["ev"] == "got" and e["src"] == 1), follower.stderr_tail()
    key = bus.keys.state(1)
    good = encode_state_full(1, 0, 0.0, np.zeros(6), np.zeros((10, 3)))
    bad = [b"garbage", b"XY" + good[2:], good[:-8],
           encode_state_limited(2, 10 ** 6, 0.0, np.zeros(6), np.zeros(3)),  # sysid 2 on key 1
           good[:3] + b"\x63" + good[4:]]  # unknown kind
    nan = bytearray(good)
    nan[-8:] = np.float64(math.nan).tobytes()
    bad.append(bytes(nan))
    for payload in bad:
        bus.session.put(key, payload)
    want = {"BAD_LENGTH", "BAD_MAGIC", "SYSID_MISMATCH", "BAD_KIND", "NON_FINITE"}
    stats = follower.wait_for(lambda e: e["ev"] == "stats" and e["rejected"].get(key, 0) >= len(bad))
    assert stats, f"follower did not count {len(bad)} rejections: {follower.events[-3:]}"
    assert want <= set(stats["reasons"]) and stats["rejected"][key] == len(bad)
    last = max(e["seq"] for e in follower.events if e["ev"] == "got" and e["src"] == 1)
    assert follower.wait_for(lambda e: e["ev"] == "got" and e["src"] == 1 and e["seq"] > last + 5)
    assert poll_until(lambda: bus.rx_counters()[key].rejected == len(bad), DEADLINE_S)
    del leader


def test_killed_agent_shows_as_gone(hub, spawn):
    bus, port = hub
    leader = spawn("itest", 1, 3, InfoPattern.LIMITED, [port])
    doomed = spawn("itest", 3, 1, InfoPattern.LIMITED, [port])
    assert poll_until(lambda: {(Role.LEADER, 1), (Role.FOLLOWER, 3)} <= bus.alive(), DEADLINE_S), \
        f"agents never alive: {bus.alive()} {doomed.stderr_tail()}"
    assert leader.wait_for(lambda e: e == {"ev": "alive", "role": "FOLLOWER", "id": 3, "up": True})
    assert bus.query_alive() >= {(Role.LEADER, 1), (Role.FOLLOWER, 3)}
    doomed.stop(signal.SIGKILL)
    assert poll_until(lambda: (Role.FOLLOWER, 3) not in bus.alive(), DEADLINE_S)
    assert leader.wait_for(lambda e: e == {"ev": "alive", "role": "FOLLOWER", "id": 3, "up": False})
    assert bus.latest_state(3) is None  # a gone agent's state is dropped with its token
    assert (Role.LEADER, 1) in bus.alive()


# ---------------------------------------------------------------- in one process, two sessions

@pytest.fixture
def pair():
    port = free_port()
    a = ZenohBus(BusConfig.loopback("pair", port), node_id=0).open()
    b = ZenohBus(BusConfig.loopback("pair", None, [port]), node_id=201)
    try:
        b.open()
        b.watch_alive()
        yield a, b
    finally:
        b.close()
        a.close()


def test_commands_are_answered_through_the_queryable(pair):
    a, b = pair
    seen: list[Command] = []

    def handler(cmd: Command):
        seen.append(cmd)
        if cmd.code is CommandCode.SET_OFFSET and cmd.target_sysid > 4:
            return ReplyStatus.REFUSED, f"no follower {cmd.target_sysid}"
        return ReplyStatus.ACCEPTED, f"{cmd.code.name.lower()} ok"
    a.serve_commands(handler)
    # Declarations travel in order: a viewer that sees the token can reach the queryable.
    a.declare_presence(Role.SERVICE, 0)
    assert poll_until(lambda: (Role.SERVICE, 0) in b.alive(), DEADLINE_S)
    r = b.send_command(Command.takeoff(2.0))
    assert r.accepted and r.code is CommandCode.TAKEOFF and r.message == "takeoff ok"
    r2 = b.send_command(Command.set_offset(9, (1.0, 0.0, 2.0)))
    assert r2.status is ReplyStatus.REFUSED and "no follower 9" in r2.message
    assert r2.in_reply_to == r.in_reply_to + 1
    assert [c.sysid for c in seen] == [201, 201] and seen[0].altitude_m == 2.0
    # an undecodable command is refused and counted
    replies = list(b.session.get(b.keys.cmd, payload=b"nonsense", timeout=5.0))
    assert len(replies) == 1 and b"cannot decode" in replies[0].ok.payload.to_bytes()
    assert a.rx_counters()[a.keys.cmd].rejected == 1


def test_command_without_a_service_times_out():
    port = free_port()
    with ZenohBus(BusConfig.loopback("lonely", port)) as bus, pytest.raises(CommandTimeout):
        bus.send_command(Command.land(), timeout_s=0.5)


def test_latest_value_wins_and_counters(pair):
    a, b = pair
    b.subscribe_states([2])
    b.subscribe_telemetry()
    port = a.declare_agent(2, Role.FOLLOWER)
    assert poll_until(lambda: (Role.FOLLOWER, 2) in b.alive(), DEADLINE_S)
    plan = np.ones((10, 3))

    def sent_and_seen(seq: int) -> bool:
        if b.latest_state(2) is None or b.latest_state(2).seq < seq:
            port.publish_state(InfoPattern.LIMITED, 0.3, np.zeros(6), plan)
        return b.latest_state(2) is not None and b.latest_state(2).seq >= seq
    assert poll_until(lambda: sent_and_seen(3), DEADLINE_S)
    newest = b.latest_state(2).seq
    old = encode_state_limited(2, 1, 0.0, np.full(6, 7.0), np.zeros(3))
    a.session.put(a.keys.state(2), old)
    key = b.keys.state(2)
    assert poll_until(lambda: b.rx_counters()[key].stale >= 1, DEADLINE_S)
    assert b.latest_state(2).seq >= newest and b.latest_state(2).x_tr[0] == 0.0
    assert a.state_bytes_sent(2) == 89 * a.tx_counters()[key].messages
    with pytest.raises(ValueError):
        port.publish_state(InfoPattern.FULL, 0.3, np.zeros(5), plan)  # nothing sent
    assert a.state_bytes_sent(2) == 89 * a.tx_counters()[key].messages
    tel = Telemetry(sysid=2, seq=0, t_sim_s=0.3, role=Role.FOLLOWER, mode=WireMode.HOLD,
                    armed=True, failsafe=Failsafe.SETPOINT_TIMEOUT, p_enu_m=(1.0, 2.0, 3.0),
                    q_wxyz=(1.0, 0.0, 0.0, 0.0), v_enu_m_s=(0.0, 0.0, 0.0),
                    rotor_rad_s=(557.0, 557.0, 557.0, 557.0), error_m=0.5)

    def telemetry_seen() -> bool:
        port.publish_telemetry(tel)
        return 2 in b.latest_telemetry()
    assert poll_until(telemetry_seen, DEADLINE_S)
    got = b.latest_telemetry()[2]
    assert got.mode is WireMode.HOLD and got.error_m == 0.5 and got.solve_time_s is None
    with pytest.raises(ValueError):
        port.publish_telemetry(dataclasses.replace(tel, sysid=3))
    port.close()  # graceful leave: the token goes
    assert poll_until(lambda: (Role.FOLLOWER, 2) not in b.alive(), DEADLINE_S)
    with pytest.raises(RuntimeError):
        port.publish_state(InfoPattern.LIMITED, 0.3, np.zeros(6), plan)


def test_gossip_turns_a_star_into_a_mesh():
    """Two peers that only know the hub's port end up linked to each other directly (peers
    do not forward for one another in Zenoh's default peer-to-peer routing)."""
    port = free_port()
    with ZenohBus(BusConfig.loopback("mesh", port)), \
            ZenohBus(BusConfig.loopback("mesh", free_port(), [port])) as a, \
            ZenohBus(BusConfig.loopback("mesh", free_port(), [port])) as b:
        b_zid = str(b.session.zid())
        assert poll_until(lambda: b_zid in {str(z) for z in a.session.info.peers_zid()}, DEADLINE_S)


# ---------------------------------------------------------------- configuration

def test_bus_config_to_zenoh_config():
    cfg = BusConfig.loopback("s1", 7500, [7501, 7502])
    z = to_zenoh_config(cfg)
    assert isinstance(z, zenoh.Config)
    assert json.loads(z.get_json("mode")) == "peer"
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7500"]
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7501", "tcp/127.0.0.1:7502"]
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("scouting/gossip/enabled")) is True
    client = BusConfig("s1", connect=("tcp/10.0.0.2:7447",), mode=SessionMode.CLIENT)
    assert json.loads(to_zenoh_config(client).get_json("mode")) == "client"


@pytest.mark.parametrize("kw", [
    dict(swarm="a/b", listen=("tcp/127.0.0.1:1",)),
    dict(listen=("127.0.0.1:7447",)),
    dict(listen="tcp/127.0.0.1:7447"),
    dict(mode=SessionMode.CLIENT, listen=("tcp/127.0.0.1:1",), connect=("tcp/127.0.0.1:2",)),
    dict(mode=SessionMode.CLIENT),
    dict(),  # no way to meet anyone
    dict(mode="satellite", listen=("tcp/127.0.0.1:1",)),
])
def test_bad_bus_config_is_a_value_error(kw):
    with pytest.raises(ValueError):
        BusConfig(**kw)


def test_service_status_reaches_a_late_joiner_at_once_and_follows_changes():
    """The service puts one status, then nothing: a viewer that joins afterwards has it from
    the queryable alone; a change reaches it as a put; garbage is rejected; when the service's
    token goes, the status is forgotten (a restarted service numbers from 0)."""
    from gcs.links.wire.status import ServicePhase, make_status
    port = free_port()
    slots = {2: (2.0, 0.0, 2.0), 3: (4.0, 0.0, 2.0)}
    first = make_status(ServicePhase.IDLE, InfoPattern.FULL, 1.0, "spiral", 1, slots, [(2, 1), (3, 2)])
    with ZenohBus(BusConfig.loopback("status", port)) as svc:
        token = svc.declare_presence(Role.SERVICE, 0)
        assert svc.publish_service_status(first) == 30 + 6 + 50 + 2 + 4
        with ZenohBus(BusConfig.loopback("status", None, [port]), node_id=7) as viewer:
            viewer.watch_alive()
            got = []
            viewer.subscribe_service_status(got.append)
            assert poll_until(lambda: viewer.latest_service_status() is not None, DEADLINE_S)
            st = viewer.latest_service_status()
            assert st == dataclasses.replace(first, seq=0)
            assert st.neighbours(3) == (2,)  # the follower-follower edge
            key = viewer.keys.service_status
            assert svc.tx_counters()[key].messages == 2  # one put, one query answer
            held = dataclasses.replace(first, phase=ServicePhase.HELD, info=InfoPattern.LIMITED)
            svc.publish_service_status(held)
            assert poll_until(lambda: viewer.latest_service_status().seq == 1, DEADLINE_S)
            assert viewer.latest_service_status().phase is ServicePhase.HELD
            assert [m.seq for m in got] == [0, 1]
            svc.session.put(key, b"MS\x01\x06garbage")
            assert poll_until(lambda: viewer.rx_counters()[key].rejected == 1, DEADLINE_S)
            assert viewer.latest_service_status().seq == 1
            with pytest.raises(ValueError):
                svc.publish_service_status("running")  # nothing sent
            assert poll_until(lambda: (Role.SERVICE, 0) in viewer.alive(), DEADLINE_S)
            token.undeclare()
            assert poll_until(lambda: viewer.latest_service_status() is None, DEADLINE_S)
