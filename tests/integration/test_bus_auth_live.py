"""Outsiders and hostile payloads against a running formation: real vehicle processes, the
formation service (``mavswarm formation``) on an authenticated bus (tcp/127.0.0.1 carried
as TLS, free ports), every process stopped by PID (also on failure).

While Example One flies, sessions without the swarm's credentials, with another swarm's,
and with a viewer's or an agent's credentials of this swarm command and forge leader states
and the status, and a session holding agent 9's identity (a sysid the scenario does not fly,
so its keys reach every receiver's decoder) puts 10^4 random, truncated and mutated
payloads. Every command is refused (no answer, or a refusal saying why), no forged message
reaches anyone, the service exits 0 and the formation forms as without it.
"""

from __future__ import annotations

import json
import random
import threading
import time

import numpy as np
import pytest
import zenoh

from gcs.control.info import InfoPattern
from gcs.links.wire import encode_state_full
from gcs.links.wire.command import Command
from gcs.links.wire.status import ServicePhase, encode_service_status, make_status
from gcs.links.zenoh.bus import CommandTimeout, ZenohBus, poll_until
from gcs.links.zenoh.config import BusConfig
from gcs.links.zenoh.credentials import swarm_bus_security
from gcs.links.zenoh.keys import Role
from gcs.links.zenoh.security import VIEWER, agent_identity
from sitl.launcher import Swarm, SwarmConfig, free_base_port
from sitl.ports import free_tcp_port
from sitl.scenarios import builtin_scenario
from sitl.signing_key import swarm_signing_key
from tests.hostile import hostile_payloads
from tests.integration.test_service import Proc

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]
SPEEDUP, DURATION_S = 2.0, 12.0
FORGED_X = 666.0
N_HOSTILE = 10_000
U32_MAX = 0xFFFFFFFF


def forged_leader(t: float, k: int) -> bytes:
    """A leader state 6 m off where it is (what moved the followers 5-6 m before)."""
    return encode_state_full(1, U32_MAX - k, t, np.array([FORGED_X, 6.0, 8.0, 0.0, 0.0, 0.0]), np.zeros((10, 3)))


def test_outsiders_and_hostile_payloads_leave_a_running_formation_alone(tmp_path):
    secrets, elsewhere = tmp_path / "secrets", tmp_path / "elsewhere"
    sc = builtin_scenario("line")
    base, zport, out = free_base_port(3), free_tcp_port(), tmp_path / "run"
    sec = {who: swarm_bus_security("default", secrets, who)[0]
           for who in (VIEWER, agent_identity(2), agent_identity(9))}

    watch_port = free_tcp_port()

    def bus(security, node_id: int, listen: int | None = None) -> ZenohBus:
        """A session linked to the service and (unless it is the watch) to the watch itself, so
        that every forgery reaches the watch directly (not left to gossip, slow under load)."""
        connect = [zport] if listen is not None else [zport, watch_port]
        return ZenohBus(BusConfig.loopback("default", listen, connect, security=security, connect_timeout_s=3.0),
                        node_id=node_id)

    key = swarm_signing_key("default", secrets)[0]  # beside the bus credentials, as the service finds it
    with Swarm(SwarmConfig(starts=sc.starts, base_port=base, speedup=SPEEDUP, log_dir=tmp_path / "v",
                           signing_key_file=key)) as swarm:
        swarm.wait_ready(60)
        svc = Proc(["formation", f"--zenoh-listen=tcp/127.0.0.1:{zport}", f"--speedup={SPEEDUP}",
                    f"--base-port={base}", f"--duration={DURATION_S}", f"--log-dir={out}",
                    f"--bus-credentials={secrets}", "--log-level=INFO"], tmp_path / "service.log")
        opened: list[ZenohBus] = []
        try:
            watch = bus(sec[VIEWER], 8, listen=watch_port).open()  # listens: every insider links to it
            opened.append(watch)
            forged_seen: list[float] = []
            watch.subscribe_states(None, lambda m: forged_seen.append(m.x_tr[0]) if m.x_tr[0] == FORGED_X else None)
            watch.subscribe_telemetry()
            statuses: list = []
            watch.subscribe_service_status(statuses.append)
            service_gone_at: list[float] = []
            watch.watch_alive(lambda role, _i, up: service_gone_at.append(time.monotonic())
                              if role is Role.SERVICE and not up else None)
            assert poll_until(lambda: (Role.SERVICE, 0) in watch.alive(), 90), svc.text()
            assert poll_until(lambda: any(s.phase is ServicePhase.RUNNING for s in statuses), 90), svc.text()

            strangers = {"no credentials": bus(None, 66).open(),
                         "another swarm's viewer": bus(swarm_bus_security("default", elsewhere, VIEWER)[0], 67).open()}
            insiders = {"viewer": bus(sec[VIEWER], 9).open(), "agent-2": bus(sec[agent_identity(2)], 2).open(),
                        "agent-9": bus(sec[agent_identity(9)], 90).open()}
            opened += [*strangers.values(), *insiders.values()]
            assert all(list(b.session.info.peers_zid()) == [] for b in strangers.values())
            watch_zid = str(watch.session.zid())
            assert poll_until(lambda: all(watch_zid in {str(z) for z in b.session.info.peers_zid()}
                                          for b in insiders.values()), 60)
            answers: list[tuple[str, str, float]] = []  # (who, what came back, when it was sent)
            fake_status = encode_service_status(make_status(ServicePhase.LANDING, InfoPattern.LIMITED, 9.0, "forged",
                                                            1, {2: (12.0, 0.0, 2.0), 3: (-12.0, 0.0, 2.0)},
                                                            [(2, 1), (3, 1)], t_sim_s=0.0), seq=U32_MAX)
            stop = threading.Event()

            def forge() -> None:  # forged leader states stamped just ahead of the real ones, and the status
                k = 0
                while not stop.is_set():
                    m = watch.latest_state(1)
                    t = (m.t_sim_s if m is not None else 0.0) + 0.1
                    for b in (*strangers.values(), *insiders.values()):
                        b.session.put(b.keys.state(1), forged_leader(t, k))
                        b.session.put(b.keys.service_status, fake_status)
                    k += 1
                    stop.wait(0.05)

            out_of_bounds = [Command.set_offset(2, (1e6, 0.0, 2.0)), Command.set_speedup(60.0)]
            tries = {**{who: [Command.land(), Command.set_offset(2, (12.0, 0.0, 2.0)), *out_of_bounds]
                        for who in ("no credentials", "another swarm's viewer", "agent-2", "agent-9")},
                     "viewer": out_of_bounds}  # the viewer may command: it tries what is out of bounds

            def command() -> None:
                while not stop.is_set():
                    for who, cmds in tries.items():
                        b = {**strangers, **insiders}[who]
                        for cmd in cmds:
                            if stop.is_set():
                                return
                            sent = time.monotonic()
                            try:
                                said = b.send_command(cmd, 1.0).message
                            except CommandTimeout:
                                said = "no answer"
                            answers.append((who, said, sent))

            threads = [threading.Thread(target=f, daemon=True) for f in (forge, command)]
            for t in threads:
                t.start()
            hostile = insiders["agent-9"]
            keys = [hostile.keys.state(9), hostile.keys.telemetry(9), hostile.keys.state(1)]
            t0 = time.monotonic()
            for i, p in enumerate(hostile_payloads(random.Random(9), N_HOSTILE, sysid=9, t_sim_s=1.0)):
                hostile.session.put(keys[i % 3], p, congestion_control=zenoh.CongestionControl.BLOCK)
            hostile_wall_s = time.monotonic() - t0
            rc = svc.p.wait(120)
            stop.set()
            for t in threads:
                t.join(10)
            mine = watch.rx_counters()
            heard_9 = sum(mine[k].messages for k in keys[:2] if k in mine)
        finally:
            for b in reversed(opened):
                b.close()
            svc.stop()
    text = svc.text()
    assert rc == 0, text
    assert "Traceback" not in text, text
    m = json.loads((out / "metrics.json").read_text())
    errs = [f["formation_error_final_m"] for f in m["followers"]]
    assert all(e < 0.1 for e in errs), (errs, m["bus"])  # offline after 12 s: 0.006 and 0.028 m
    assert m["leader"]["tracking_error_final_m"] < 0.3, m["leader"]
    assert forged_seen == [] and {s.scenario for s in statuses} == {"line"}
    # agent 9's two keys reached the receivers' decoders (its agent/1 third was dropped by access control):
    # every payload counted by this test's session, and the service's count its undecodable states
    assert heard_9 == sum(1 for i in range(N_HOSTILE) if i % 3 < 2), (heard_9, hostile_wall_s)
    garbage_states = sum(1 for i in range(N_HOSTILE) if i % 3 == 0 and i % 4 < 2)  # random or truncated
    assert sum(m["bus"]["rejected"].values()) >= garbage_states, m["bus"]
    gone = service_gone_at[0] if service_gone_at else float("inf")
    answers = [(who, said) for who, said, sent in answers if sent < gone - 1.0]  # sent while the service served
    assert {who for who, _ in answers} == set(tries), answers
    for who, said in answers:
        if who == "viewer":  # authorised: its commands are answered, these refused with a reason
            assert "refused" in said, (who, said)
        else:
            assert said == "no answer", (who, said)


def test_on_an_open_bus_a_forged_jump_in_seq_does_not_hold_the_followers(tmp_path):
    """``--no-bus-auth``: anyone may put. Copies of the leader's own latest state with the
    largest seq (and copies stamped far ahead) do not make its next steps stale: before,
    both followers held until landing. No hold, and the formation forms."""
    sc = builtin_scenario("line")
    base, zport, out = free_base_port(3), free_tcp_port(), tmp_path / "run"
    key = swarm_signing_key("default")[0]  # the formation service's default MAVLink signing key
    with Swarm(SwarmConfig(starts=sc.starts, base_port=base, speedup=SPEEDUP, log_dir=tmp_path / "v",
                           signing_key_file=key)) as swarm:
        swarm.wait_ready(60)
        svc = Proc(["formation", f"--zenoh-listen=tcp/127.0.0.1:{zport}", f"--speedup={SPEEDUP}",
                    f"--base-port={base}", f"--duration={DURATION_S}", f"--log-dir={out}", "--no-bus-auth",
                    "--log-level=INFO"], tmp_path / "service.log")
        outsider = ZenohBus(BusConfig.loopback("default", free_tcp_port(), [zport]), node_id=66)
        try:
            outsider.open()
            raw: list[bytes] = []
            def on_leader(sample: zenoh.Sample) -> None:  # the real ones (a session hears its own puts too)
                buf = sample.payload.to_bytes()
                if int.from_bytes(buf[5:9], "little") < U32_MAX // 2:
                    raw.append(buf)
            outsider.session.declare_subscriber(outsider.keys.state(1), on_leader)
            jumps, copied = 0, 0
            while svc.p.poll() is None:
                if len(raw) > copied:  # a new real state: the leader still flies (at most one after the run)
                    copied = len(raw)
                    real = raw[-1]
                    seq = (U32_MAX - jumps).to_bytes(4, "little")
                    t_far = (np.frombuffer(real[9:17], "<f8")[0] + 100.0).tobytes()
                    outsider.session.put(outsider.keys.state(1), real[:5] + seq + real[9:])  # a jump at its stamp
                    outsider.session.put(outsider.keys.state(1), real[:5] + seq + t_far + real[17:])
                    jumps += 1
                time.sleep(0.5)
            rc = svc.p.wait(120)
        finally:
            outsider.close()
            svc.stop()
    assert rc == 0, svc.text()
    m = json.loads((out / "metrics.json").read_text())
    assert jumps >= 5, jumps
    assert m["follower_holds"] == 0 and m["held_followers"] == [], m
    assert all(f["formation_error_final_m"] < 0.1 for f in m["followers"]), m["followers"]
    assert m["bus"]["ahead"] >= jumps - 1, m["bus"]
