"""The authenticated bus with real Zenoh sessions (peer mode, multicast off, tcp/127.0.0.1
endpoints on free ports, carried as TLS): outsiders cannot join, each identity may say only
what is its own, and the receivers' own rules (stamp order, stamps ahead, garbage) hold on an
open bus too. In one process, several sessions; each test closes every session it opened.
"""

from __future__ import annotations

import random
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from gcs.control.info import InfoPattern
from gcs.links.wire import StateLimited, encode_state_limited
from gcs.links.wire.command import Command, CommandCode, ReplyStatus, encode_command_reply
from gcs.links.wire.command import CommandReply as Reply
from gcs.links.wire.status import ServicePhase, encode_service_status, make_status
from gcs.links.zenoh.bus import CommandTimeout, ZenohBus, poll_until
from gcs.links.zenoh.config import BusConfig
from gcs.links.zenoh.credentials import swarm_bus_security
from gcs.links.zenoh.keys import Role
from gcs.links.zenoh.latest import STAMP_AHEAD_LIMIT_S
from gcs.links.zenoh.security import OBSERVER, SERVICE, VIEWER, BusSecurity, agent_identity
from sitl.ports import free_tcp_port
from tests.hostile import hostile_payloads

pytestmark = pytest.mark.integration
SWARM = "auth"
DEADLINE_S = 15.0
FORGED_X = 666.0
U32_MAX = 0xFFFFFFFF
BLOCK = zenoh.CongestionControl.BLOCK


@pytest.fixture
def sessions() -> Iterator[list[ZenohBus]]:
    opened: list[ZenohBus] = []
    try:
        yield opened
    finally:
        for b in reversed(opened):
            b.close()


def open_bus(opened: list[ZenohBus], listen: int | None, connect: list[int], security: BusSecurity | None,
             node_id: int = 0, **kw) -> ZenohBus:
    bus = ZenohBus(BusConfig.loopback(SWARM, listen, connect, security=security, connect_timeout_s=3.0),
                   node_id=node_id, **kw)
    opened.append(bus)
    return bus.open()


def creds(tmp_path, identity: str, swarm_dir: str = "swarm") -> BusSecurity:
    return swarm_bus_security(SWARM, tmp_path / swarm_dir, identity)[0]


def state(sysid: int, seq: int, t: float, x0: float = 0.0) -> bytes:
    return encode_state_limited(sysid, seq, t, np.array([x0, 0, 2, 0, 0, 0], dtype=float), np.zeros(3))


class Service:
    """A secured 'service' session: hosts agent 1 (real states, x = 0) and the status, and
    answers commands; counts what it served."""

    def __init__(self, bus: ZenohBus) -> None:
        self.bus = bus
        self.commands: list[Command] = []
        self.port = bus.declare_agent(1, Role.LEADER)
        bus.serve_commands(self._handle)
        bus.declare_presence(Role.SERVICE, 0)
        bus.publish_service_status(make_status(ServicePhase.RUNNING, InfoPattern.LIMITED, 1.0, "line", 1,
                                               {2: (2.0, 0.0, 2.0)}, [(2, 1)], t_sim_s=1.0))
        self.k = 0

    def _handle(self, cmd: Command) -> tuple[ReplyStatus, str]:
        self.commands.append(cmd)
        return ReplyStatus.ACCEPTED, "served by the service"

    def step(self) -> None:
        self.k += 1
        self.port.publish_state(InfoPattern.LIMITED, 0.3 * self.k, np.array([0, 0, 2, 0, 0, 0.0]), np.zeros((10, 3)))


def watch_forged(bus: ZenohBus) -> list[float]:
    """The forged markers (x >= FORGED_X) of every state this session accepts."""
    seen: list[float] = []
    bus.subscribe_states(None, lambda m: seen.append(float(m.x_tr[0])) if m.x_tr[0] >= FORGED_X else None)
    return seen


def test_outsiders_without_the_swarms_credentials_cannot_join(tmp_path, sessions):
    port = free_tcp_port()
    svc = Service(open_bus(sessions, port, [], creds(tmp_path, SERVICE)))
    forged = watch_forged(svc.bus)
    viewer = open_bus(sessions, None, [port], creds(tmp_path, VIEWER), node_id=9)
    viewer.watch_alive()
    viewer.subscribe_states([1])
    assert poll_until(lambda: (Role.SERVICE, 0) in viewer.alive(), DEADLINE_S)
    assert viewer.send_command(Command.hold(), 5).message == "served by the service"
    outsiders = {
        "no credentials": open_bus(sessions, None, [port], None, node_id=66),
        "another swarm's credentials": open_bus(sessions, None, [port], creds(tmp_path, VIEWER, "elsewhere"), 67),
        "another swarm's service": open_bus(sessions, None, [port], creds(tmp_path, SERVICE, "elsewhere"), 68),
    }
    for name, bus in outsiders.items():
        assert list(bus.session.info.peers_zid()) == [], name
        bus.session.put(bus.keys.state(1), state(1, U32_MAX, 0.3, FORGED_X))
        with pytest.raises(CommandTimeout):
            bus.send_command(Command.land(), 1.0)
        assert bus.query_alive(0.5) == frozenset(), name  # it sees nobody
    svc.step()
    assert poll_until(lambda: viewer.latest_state(1) is not None, DEADLINE_S)
    assert [c.code for c in svc.commands] == [CommandCode.HOLD] and forged == []
    assert all(not list(b.session.info.peers_zid()) for b in outsiders.values())


def test_each_identity_may_say_only_what_is_its_own(tmp_path, sessions):
    """A mesh of a service (agent 1), a follower's process (agent-2), a viewer and an
    observer, with links opened both ways: whatever the insiders forge, every other receiver
    drops (a session hears its own puts locally, past any access control: not counted)."""
    p_svc, p_a2 = free_tcp_port(), free_tcp_port()
    svc = Service(open_bus(sessions, p_svc, [], creds(tmp_path, SERVICE)))
    a2 = open_bus(sessions, p_a2, [p_svc], creds(tmp_path, agent_identity(2)), node_id=2)
    viewer = open_bus(sessions, None, [p_svc, p_a2], creds(tmp_path, VIEWER), node_id=9)
    observer = open_bus(sessions, None, [p_svc], creds(tmp_path, OBSERVER), node_id=10)
    receivers = {"service": svc.bus, "agent-2": a2, "viewer": viewer, "observer": observer}
    liars = {"agent-2": a2, "viewer": viewer, "observer": observer}
    marker = {name: FORGED_X + i for i, name in enumerate(liars)}
    forged = {name: watch_forged(b) for name, b in receivers.items()}
    statuses: dict[str, list] = {name: [] for name in receivers}
    for name, b in receivers.items():
        b.watch_alive()
        b.subscribe_service_status(statuses[name].append)
    own = a2.declare_agent(2, Role.FOLLOWER)
    assert poll_until(lambda: all({(Role.SERVICE, 0), (Role.LEADER, 1), (Role.FOLLOWER, 2)} <= b.alive()
                                  for b in receivers.values()), DEADLINE_S)
    # what the insiders try: others' keys, a hijacking command queryable, tokens not theirs
    hijack = a2.session.declare_queryable(a2.keys.cmd, lambda q: q.reply(
        a2.keys.cmd, encode_command_reply(Reply(ReplyStatus.ACCEPTED, CommandCode.LAND, 0, "hijacked", sysid=2))))
    tokens = [a2.session.liveliness().declare_token(a2.keys.alive(Role.FOLLOWER, 5)),
              viewer.session.liveliness().declare_token(viewer.keys.alive(Role.FOLLOWER, 6))]
    fake_status = {name: encode_service_status(make_status(
        ServicePhase.LANDING, InfoPattern.FULL, 9.0, f"forged-{name}", 1, {2: (9.0, 9.0, 9.0)}, [(2, 1)],
        t_sim_s=1.2), seq=U32_MAX) for name in liars}
    for k in range(1, 6):
        svc.step()
        own.publish_state(InfoPattern.LIMITED, 0.3 * k, np.array([2, 0, 4, 0, 0, 0.0]), np.zeros((10, 3)))
        for name, liar in liars.items():
            for s in (1, 3):
                liar.session.put(liar.keys.state(s), state(s, U32_MAX - k, 0.3 * k + 0.1, marker[name]))
            liar.session.put(liar.keys.service_status, fake_status[name])
    # commands: the viewer's reach the service (and only its answer comes back); the others' nowhere
    r = viewer.send_command(Command.hold(), 5)
    assert r.accepted and r.message == "served by the service"
    hijack.undeclare()  # (else agent-2's own command is answered by it, locally)
    for who in (a2, observer):
        with pytest.raises(CommandTimeout):
            who.send_command(Command.land(), 1.0)
    assert [c.code for c in svc.commands] == [CommandCode.HOLD]
    # the real ones got through ...
    def heard(b: ZenohBus, sysid: int) -> bool:
        m = b.latest_state(sysid)
        return m is not None and m.seq >= 4

    for name, b in receivers.items():
        assert poll_until(lambda b=b: heard(b, 1) and (b is a2 or heard(b, 2)), DEADLINE_S), name
        assert poll_until(lambda name=name: any(st.scenario == "line" for st in statuses[name]), DEADLINE_S), name
    # ... and nobody else's forgeries anywhere
    for name, b in receivers.items():
        mine = marker.get(name)
        assert [x for x in forged[name] if x != mine] == [], name
        assert {st.scenario for st in statuses[name]} <= {"line", f"forged-{name}"}, name
        assert not {(Role.FOLLOWER, 5), (Role.FOLLOWER, 6)} & b.alive() - ({(Role.FOLLOWER, 5)} if b is a2 else set()) \
            - ({(Role.FOLLOWER, 6)} if b is viewer else set()), name
    for t in tokens:
        t.undeclare()


def test_a_forged_jump_or_a_restart_does_not_lock_the_sender_out(sessions):
    """An open bus (any outsider may put): the receivers' own rule. A forged message with the
    largest seq at the current stamp holds that stamp only; one stamped far ahead of the
    receiver's clock is dropped and counted; a sender restarted while its old token lingers
    numbers from 0 again and is heard at once."""
    port = free_tcp_port()
    now = [0.0]
    receiver = open_bus(sessions, port, [], None, clock=lambda: now[0])
    receiver.subscribe_states([1])
    sender = open_bus(sessions, None, [port], None)
    leader = sender.declare_agent(1, Role.LEADER)
    outsider = open_bus(sessions, None, [port], None, node_id=66)
    key = receiver.keys.state(1)

    def publish(port_, k: int) -> None:
        now[0] = 0.3 * k
        port_.publish_state(InfoPattern.LIMITED, now[0], np.zeros(6), np.zeros((10, 3)))

    def heard(seq: int, t: float) -> bool:
        m = receiver.latest_state(1)
        return m is not None and m.seq == seq and m.t_sim_s == pytest.approx(t)

    for k in range(3):  # the leader's seq 0, 1, 2 at t = 0, 0.3, 0.6
        publish(leader, k)
    assert poll_until(lambda: heard(2, 0.6), DEADLINE_S)
    outsider.session.put(key, state(1, U32_MAX, 0.6, FORGED_X), congestion_control=BLOCK)  # a jump at t = 0.6
    outsider.session.put(key, state(1, U32_MAX, 0.6 + STAMP_AHEAD_LIMIT_S + 5.0, FORGED_X), congestion_control=BLOCK)
    assert poll_until(lambda: receiver.rx_counters()[key].ahead == 1, DEADLINE_S)
    assert poll_until(lambda: heard(U32_MAX, 0.6), DEADLINE_S)  # the jump holds its own stamp ...
    publish(leader, 3)
    assert poll_until(lambda: heard(3, 0.9), DEADLINE_S)  # ... and the leader's next step is heard again
    restarted = open_bus(sessions, None, [port], None).declare_agent(1, Role.LEADER)  # seq 0 again
    publish(restarted, 4)
    assert poll_until(lambda: heard(0, 1.2), DEADLINE_S)
    c = receiver.rx_counters()[key]
    assert (c.ahead, c.rejected) == (1, 0)
    assert receiver.rx_summary()["ahead"] == 1


def test_a_far_ahead_message_taken_before_the_clock_was_known_gives_way(sessions):
    """Before its vehicles' clock is known a receiver cannot bound stamps; once it is, a
    real message displaces what was taken beyond the limit, and new ones beyond it are dropped."""
    port = free_tcp_port()
    now: list[float | None] = [None]
    receiver = open_bus(sessions, port, [], None, clock=lambda: now[0])
    receiver.subscribe_states(None)
    outsider = open_bus(sessions, None, [port], None)
    assert poll_until(lambda: bool(list(outsider.session.info.peers_zid())), DEADLINE_S)
    key = receiver.keys.state(2)

    def put(payload: bytes, seen: int) -> None:
        outsider.session.put(key, payload, congestion_control=BLOCK)
        assert poll_until(lambda: key in receiver.rx_counters() and receiver.rx_counters()[key].messages == seen,
                          DEADLINE_S)

    put(state(2, U32_MAX, 1e6, FORGED_X), 1)  # no clock yet: taken
    assert receiver.latest_state(2).seq == U32_MAX
    now[0] = 5.0
    put(state(2, 0, 5.3), 2)  # the real sender: the held one is beyond the limit, void
    assert (receiver.latest_state(2).seq, receiver.latest_state(2).t_sim_s) == (0, 5.3)
    put(state(2, 1, 5.0 + 100.0, FORGED_X), 3)
    assert receiver.latest_state(2).seq == 0 and receiver.rx_counters()[key].ahead == 1


def test_without_a_clock_only_the_order_counts(sessions):
    """A viewer has no clock of its own: a jump forward (a swarm heard again after a pause)
    is taken, an older stamp is stale."""
    port = free_tcp_port()
    viewer = open_bus(sessions, port, [], None)
    viewer.subscribe_states(None)
    outsider = open_bus(sessions, None, [port], None)
    assert poll_until(lambda: bool(list(outsider.session.info.peers_zid())), DEADLINE_S)
    for payload in (state(2, 0, 5.0), state(2, 1, 5.0 + 100.0), state(2, 2, 5.6)):
        outsider.session.put(viewer.keys.state(2), payload, congestion_control=BLOCK)
    assert poll_until(lambda: viewer.rx_summary()["received"] == 3, DEADLINE_S)
    assert viewer.latest_state(2).seq == 1
    assert (viewer.rx_summary()["stale"], viewer.rx_summary()["ahead"]) == (1, 0)


def test_ten_thousand_hostile_payloads_against_a_receiver(sessions):
    """Random, truncated and mutated valid payloads on every key a receiver reads: each is
    counted (decoded or rejected), none stops it, and a real sender is still heard after."""
    port = free_tcp_port()
    now = [1.0]
    receiver = open_bus(sessions, port, [], None, clock=lambda: now[0])
    receiver.subscribe_states(None)
    receiver.subscribe_telemetry()
    receiver.subscribe_service_status(query_timeout_s=0.5)
    receiver.serve_commands(lambda c: (ReplyStatus.REFUSED, "no"))
    outsider = open_bus(sessions, None, [port], None, node_id=66)
    assert poll_until(lambda: bool(list(outsider.session.info.peers_zid())), DEADLINE_S)
    rng = random.Random(10)
    keys = [receiver.keys.state(1), receiver.keys.state(2), receiver.keys.telemetry(2), receiver.keys.service_status]
    n = 10_000
    for i, payload in enumerate(hostile_payloads(rng, n, sysid=2)):
        outsider.session.put(keys[i % len(keys)], payload, congestion_control=BLOCK)
    answers = [outsider.session.get(receiver.keys.cmd, payload=p, timeout=5.0)
               for p in hostile_payloads(rng, 200, sysid=9)]
    replies = [list(a) for a in answers]

    def counted() -> int:
        rx = receiver.rx_counters()
        return sum(rx[k].messages for k in keys if k in rx)
    assert poll_until(lambda: counted() == n, DEADLINE_S), receiver.rx_counters()
    rx = receiver.rx_counters()
    assert sum(rx[k].rejected for k in keys) > n // 2  # the random and truncated halves at least
    assert all(len(r) == 1 and r[0].ok is not None for r in replies)  # every command answered
    # it still hears a real sender (stamped past anything hostile that decoded: <= clock + limit)
    now[0] = 10.0
    sender = open_bus(sessions, None, [port], None).declare_agent(1, Role.LEADER)
    assert poll_until(lambda: (sender.publish_state(InfoPattern.LIMITED, 10.0, np.zeros(6), np.zeros((10, 3)))
                               and isinstance(receiver.latest_state(1), StateLimited)
                               and receiver.latest_state(1).t_sim_s == 10.0), DEADLINE_S)


def test_your_own_tool_joins_with_the_configuration_mavswarm_credentials_writes(tmp_path, sessions):
    """``mavswarm credentials viewer --zenoh-config FILE``: plain Zenoh opens FILE and
    commands the service; what it puts on an agent's key is dropped."""
    import subprocess
    import sys

    from gcs.links.wire import decode
    from gcs.links.wire.command import encode_command
    from tests.procs import REPO

    port, secrets, conf = free_tcp_port(), tmp_path / "swarm", tmp_path / "viewer.json5"
    out = subprocess.run([sys.executable, "-m", "mavswarm", "credentials", "viewer", f"--swarm={SWARM}",
                          f"--bus-credentials={secrets}", f"--zenoh-connect=tcp/127.0.0.1:{port}",
                          f"--zenoh-config={conf}", "--log-level=WARNING"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert str(secrets / "bus" / "viewer.pem") in out.stdout and "send commands" in out.stdout
    svc = Service(open_bus(sessions, port, [], creds(tmp_path, SERVICE)))
    forged = watch_forged(svc.bus)
    with zenoh.open(zenoh.Config.from_file(str(conf))) as tool:
        replies = list(tool.get(f"mavswarm/{SWARM}/cmd", payload=encode_command(Command.hold()), timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None
        assert decode(replies[0].ok.payload.to_bytes()).message == "served by the service"
        tool.put(f"mavswarm/{SWARM}/agent/1/state", state(1, U32_MAX, 0.3, FORGED_X))
        # a query after it on the same link: its answer comes once the put was handled
        assert len(list(tool.get(f"mavswarm/{SWARM}/service/status", timeout=5.0))) == 1
    assert [c.code for c in svc.commands] == [CommandCode.HOLD] and forged == []
