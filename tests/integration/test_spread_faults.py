"""A spread swarm survives a killed follower agent, live: 1 leader + 10 followers (V, follower
chains) in ``mavswarm sitl``-style vehicle hosts, the agents in ``mavswarm formation --agent``
processes on real Zenoh (tcp/127.0.0.1, free ports, bus credentials and MAVLink signing as the
other spread tests), every process stopped by PID (also on failure).

SIGKILL of follower agent 4's process (its own process; follower 6 keeps its offset from 4,
8 from 6): 4's vehicle, without setpoints, holds on its own offboard-loss failsafe; the
process of 6 sees 4's liveliness token go and re-targets 6 up the graph to 2, its slot kept
(docs/faults.md, "Policies"); every other follower ends in formation (< 0.1 m).
"""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest

from gcs.links.mavlink.telemetry import FlightMode
from gcs.service.outcome import ExitCode
from sitl.launcher import Swarm, SwarmConfig, free_base_port
from sitl.monitor import VehicleMonitor
from sitl.ports import free_tcp_port
from sitl.scenarios import builtin_scenario
from tests.integration.test_service import Proc, poll, rows, swarm_key

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

KILLED, ORPHAN, ORPHAN_NOW_FOLLOWS = 4, 6, 2
DURATION_S, KILL_AFTER_STEPS = 28.0, 50  # offline, every follower forms by 13.2 s; 50 steps of 0.3 s = 15 s
COM_OF_LOSS_T_S = 0.5


def _metrics(log_dir: Path) -> dict:
    (path,) = log_dir.glob("metrics-*.json")
    return json.loads(path.read_text())


def test_a_killed_follower_agent_of_ten_leaves_its_vehicle_holding_and_the_others_in_formation(tmp_path):
    """11 agents in 4 processes, so the 2 shared cores keep up at speed-up 1: the leader; the
    killed agent 4 alone (the real SIGKILL); its orphan chain 6, 8, 10; the other followers
    2, 3, 5, 7, 9, 11 (which 6 re-targets to, across processes)."""
    sc = builtin_scenario("line").with_followers(10)
    assert {s: sorted(sc.formation.offsets(s)) for s in (ORPHAN, 8)} == {ORPHAN: [KILLED], 8: [ORPHAN]}
    groups = {"lead": "1", "kill": str(KILLED), "orphans": "6,8,10", "rest": "2,3,5,7,9,11"}
    base, z_lead = free_base_port(len(sc.starts)), free_tcp_port()
    common = ["--scenario=line", "--followers=10", f"--duration={DURATION_S}", "--speedup=1", f"--base-port={base}",
              "--log-level=INFO"]
    procs: dict[str, Proc] = {}
    with VehicleMonitor() as monitor, \
            Swarm(SwarmConfig(starts=sc.starts, base_port=base, speedup=1.0, log_dir=tmp_path / "v",
                              signing_key_file=swarm_key(), outs=(monitor.address,))) as swarm:
        swarm.wait_ready(90)
        try:
            for name, agents in groups.items():  # the followers first: they wait for the leader on the bus
                if name == "lead":
                    continue
                procs[name] = Proc(["formation", f"--agent={agents}",
                                    f"--zenoh-listen=tcp/127.0.0.1:{free_tcp_port()}",
                                    f"--zenoh-connect=tcp/127.0.0.1:{z_lead}", f"--log-dir={tmp_path / name}",
                                    *common], tmp_path / f"{name}.log")
            procs["lead"] = Proc(["formation", "--agent=1", f"--zenoh-listen=tcp/127.0.0.1:{z_lead}",
                                  f"--log-dir={tmp_path / 'lead'}", *common], tmp_path / "lead.log")
            killed = procs["kill"]
            assert poll(lambda: rows(tmp_path / "kill" / f"run-{KILLED}.csv") >= KILL_AFTER_STEPS, 150, killed), \
                killed.text() + procs["lead"].text()
            before = monitor.seen(KILLED)
            assert before is not None and before.mode is FlightMode.OFFBOARD and before.armed, before
            killed.stop(signal.SIGKILL)
            # Its vehicle holds on its own offboard-loss failsafe (then, with no ground station, lands).
            assert monitor.wait(lambda seen: seen[KILLED].first(lambda c: c.startswith("HOLD"), before.t_sim_s)
                                is not None, 30), monitor.seen(KILLED)
            codes = {}
            for name in ("orphans", "rest", "lead"):
                procs[name].p.wait(180)
                codes[name] = procs[name].stop()
        finally:
            for p in procs.values():
                p.stop(signal.SIGKILL if p is procs.get("kill") else signal.SIGTERM)
    seen = monitor.seen(KILLED)
    assert seen is not None
    t_hold = seen.first(lambda c: c.startswith("HOLD"), before.t_sim_s)
    assert t_hold is not None and t_hold - before.t_sim_s <= COM_OF_LOSS_T_S + 1.0, seen.changes
    # The processes tell that an agent went away (not that the run succeeded).
    assert codes == {"orphans": ExitCode.AGENT_LOST, "rest": ExitCode.AGENT_LOST, "lead": ExitCode.AGENT_LOST}, \
        {n: (c, procs[n].text()[-3000:]) for n, c in codes.items()}
    text = procs["orphans"].text()
    assert f"follower {ORPHAN}: neighbour(s) [{KILLED}] lost: now follows [{ORPHAN_NOW_FOLLOWS}]" in text, text
    errors: dict[int, float] = {}
    for name in ("orphans", "rest"):
        m = _metrics(tmp_path / name)
        kinds = {(e["kind"], e["sysid"]) for e in m["events"]}
        assert ("agent_lost", KILLED) in kinds, m["events"]
        if name == "orphans":
            assert kinds & {(k, s) for k in ("retargeted", "agent_lost") for s in (8, 10)} == set(), m["events"]
            assert ("retargeted", ORPHAN) in kinds, m["events"]
        assert m["held_followers"] == [], m
        errors |= {f["sysid"]: f["formation_error_final_m"] for f in m["followers"]}
    assert sorted(errors) == [s for s in sc.formation.followers if s != KILLED], errors
    assert all(e < 0.1 for e in errors.values()), errors
    lead = _metrics(tmp_path / "lead")
    assert lead["leader"]["tracking_error_final_m"] < 0.3, lead["leader"]
