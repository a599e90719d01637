"""Faults as data: seeded link impairment, schedules, the [[fault]] table, orphans and exit codes."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.control.formation import Formation, FormationEdge
from gcs.faults import FaultKind, FaultTarget, ProcessFault
from gcs.links.impair import DelayLine, FaultSchedule, Impairer, Impairment, LossWindow, Partition
from gcs.links.mavlink.telemetry import FlightMode
from gcs.service.lifecycle import Verdict, classify
from gcs.service.outcome import EventKind, ExitCode, RunOutcome
from sitl.scenarios import load_scenario
from tests.unit.test_scenario_files import GOOD, write


def test_an_impairer_loses_the_asked_fraction_and_delays_within_the_jitter():
    imp = Impairment(loss=0.2, delay_s=0.05, jitter_s=0.02)
    fates = [Impairer("seed").fate(imp) for _ in range(1)]  # a fresh stream per call: same first fate
    a, b = Impairer(7), Impairer(7)
    seq_a = [a.fate(imp) for _ in range(20_000)]
    seq_b = [b.fate(imp) for _ in range(20_000)]
    assert seq_a == seq_b  # a seed gives the same network every time
    lost = sum(f is None for f in seq_a) / len(seq_a)
    assert lost == pytest.approx(0.2, abs=0.01) and a.dropped == sum(f is None for f in seq_a)
    delays = np.array([f for f in seq_a if f is not None])
    assert delays.min() >= 0.03 - 1e-12 and delays.max() <= 0.07 + 1e-12
    assert delays.mean() == pytest.approx(0.05, abs=0.002)
    assert fates[0] == Impairer("seed").fate(imp)


def test_impairments_refuse_what_no_network_does():
    with pytest.raises(ValueError, match="exceeds the delay"):
        Impairment(0.0, delay_s=0.01, jitter_s=0.02)
    with pytest.raises(ValueError):
        Impairment(loss=1.5)
    with pytest.raises(ValueError):
        Impairment(delay_s=float("nan"))


def test_schedule_windows_and_partitions_pick_each_links_impairment():
    base, bad = Impairment(0.1), Impairment(0.9, 0.05, 0.0)
    sch = FaultSchedule(mavlink=base, neighbour=base,
                        windows=(LossWindow(5.0, 8.0, bad, frozenset({3}), mavlink=True, neighbour=False),),
                        partitions=(Partition(10.0, 12.0, (frozenset({1, 2}), frozenset({3}))),))
    assert sch.mavlink_at(4.9, 3) is base and sch.mavlink_at(5.0, 3) is bad and sch.mavlink_at(5.0, 2) is base
    assert sch.neighbour_at(6.0, 1, 3) is base  # the window is on the MAVLink links only
    assert sch.neighbour_at(11.0, 1, 3) is None and sch.neighbour_at(11.0, 3, 2) is None  # cut
    assert sch.neighbour_at(11.0, 1, 2) is base and sch.neighbour_at(12.0, 1, 3) is base
    with pytest.raises(ValueError, match="overlap"):
        Partition(0.0, 1.0, (frozenset({1, 2}), frozenset({2})))


def test_a_delay_line_delivers_in_due_order():
    d = DelayLine()
    for due, item in ((0.3, "c"), (0.1, "a"), (0.2, "b"), (0.1, "a2")):
        d.put(due, item)
    assert d.pop_due(0.15) == ["a", "a2"] and d.next_due == 0.2 and d.pop_due(1.0) == ["b", "c"] and not d


FAULTS = """
[[fault]]
kind = "kill"
target = "vehicle"
sysid = 2
t_s = 12.0
[[fault]]
kind = "stop"
target = "agent"
sysid = 2
t_s = 3.0
duration_s = 2.0
[[fault]]
kind = "kill"
target = "service"
t_s = 20.0
[[fault]]
kind = "loss"
t_s = 5.0
duration_s = 3.0
loss = 0.5
delay_ms = 50.0
jitter_ms = 20.0
links = "mavlink"
agents = [2]
[[fault]]
kind = "partition"
t_s = 6.0
duration_s = 1.0
groups = [[1], [2]]
"""


def test_fault_tables_parse_into_a_plan(tmp_path):
    sc = load_scenario(write(tmp_path, GOOD + FAULTS))
    plan = sc.faults
    assert [(f.kind, f.target, f.sysid, f.t_s) for f in plan.process] == [
        (FaultKind.STOP, FaultTarget.AGENT, 2, 3.0), (FaultKind.KILL, FaultTarget.VEHICLE, 2, 12.0),
        (FaultKind.KILL, FaultTarget.SERVICE, None, 20.0)]
    assert plan.solo_vehicles == frozenset({2})  # a vehicle that is killed gets a process of its own
    (w,) = plan.links.windows
    assert (w.t0_s, w.t1_s, w.impairment.loss, w.impairment.delay_s, w.agents, w.mavlink, w.neighbour) == \
        (5.0, 8.0, 0.5, 0.05, frozenset({2}), True, False)
    (p,) = plan.links.partitions
    assert p.separates(6.5, 1, 2) and not p.separates(7.5, 1, 2)


@pytest.mark.parametrize("table, message", [
    ('kind = "explode"\nt_s = 1.0', "kind must be one of"),
    ('kind = "kill"\ntarget = "vehicle"\nsysid = 9\nt_s = 1.0', "sysid 9 is not an agent"),
    ('kind = "kill"\ntarget = "vehicle"\nt_s = 1.0', "needs sysid"),
    ('kind = "kill"\ntarget = "service"\nt_s = 99.0', "not within the scenario's duration"),
    ('kind = "stop"\ntarget = "agent"\nsysid = 2\nt_s = 1.0', "missing"),
    ('kind = "loss"\nt_s = 1.0\nduration_s = 1.0\nloss = 2.0', "loss"),
    ('kind = "loss"\nt_s = 1.0\nduration_s = 1.0\nloss = 0.1\ndelay_ms = 5.0\njitter_ms = 9.0', "exceeds the delay"),
    ('kind = "partition"\nt_s = 1.0\nduration_s = 1.0\ngroups = [[1, 2]]', "two groups"),
    ('kind = "kill"\ntarget = "vehicle"\nsysid = 2\nt_s = 1.0\nwhen = 3', "unknown"),
])
def test_a_bad_fault_table_is_refused_naming_the_file_and_entry(tmp_path, table, message):
    with pytest.raises(ValueError, match=message) as e:
        load_scenario(write(tmp_path, GOOD + "[[fault]]\n" + table + "\n"))
    text = str(e.value)
    assert text.startswith(str(tmp_path / "s.toml")) and "fault #1" in text and "\n" not in text


def _chain() -> Formation:
    """1 <- 2 <- 3 <- 4, and 5 <- 2: two followers hang on 2."""
    return Formation(agents=(1, 2, 3, 4, 5), edges=(
        FormationEdge(2, 1, (2.0, 0.0, 0.0)), FormationEdge(3, 2, (2.0, 0.0, 0.0)),
        FormationEdge(4, 3, (2.0, 0.0, 0.0)), FormationEdge(5, 2, (0.0, 2.0, 0.0))))


def test_orphans_are_retargeted_up_the_graph_and_keep_their_slots():
    f = _chain()
    g = f.without({2})
    assert g.offsets(3) == {1: pytest.approx((4.0, 0.0, 0.0))} and set(g.offsets(5)) == {1}
    assert set(g.offsets(4)) == {3}  # not an orphan: untouched
    for i in (3, 4, 5):
        np.testing.assert_allclose(g.slot(i), f.slot(i))
    h = f.without({2, 3})  # through two lost agents
    assert set(h.offsets(4)) == {1}
    np.testing.assert_allclose(h.slot(4), f.slot(4))
    with pytest.raises(ValueError, match="leader"):
        f.without({1})


def test_process_faults_validate():
    with pytest.raises(ValueError, match="duration_s"):
        ProcessFault(FaultKind.STOP, FaultTarget.AGENT, 1.0, 2)
    with pytest.raises(ValueError, match="sysid"):
        ProcessFault(FaultKind.KILL, FaultTarget.SERVICE, 1.0, 2)


def test_the_exit_code_is_the_most_severe_event():
    o = RunOutcome()
    assert o.exit_code() == ExitCode.OK
    o.add(EventKind.RETARGETED, 1.0, 3, "follower 3 now follows 1")
    assert o.exit_code() == ExitCode.OK  # a re-target is the policy working, not a failure
    o.add(EventKind.FAILSAFE_HOLD, 2.0, 3, "hold")
    assert o.exit_code() == ExitCode.FAILSAFE
    o.add(EventKind.VEHICLE_LOST, 3.0, 2, "lost")
    assert o.exit_code() == ExitCode.VEHICLE_LOST and o.exit_code(1) == ExitCode.VEHICLE_LOST
    assert [e["kind"] for e in o.to_json()["events"]] == ["retargeted", "failsafe_hold", "vehicle_lost"]


class _Snap:
    def __init__(self, mode: FlightMode, armed: bool = True, status: int = 4) -> None:
        self.mode, self.armed, self.system_status = mode, armed, status


@pytest.mark.parametrize("snap, kw, verdict", [
    (_Snap(FlightMode.OFFBOARD), {}, Verdict.OK),
    (_Snap(FlightMode.OFFBOARD, armed=False), {}, Verdict.DISARMED),
    (_Snap(FlightMode.LAND), {}, Verdict.LANDED),
    (_Snap(FlightMode.LAND, status=5), {}, Verdict.FAILSAFE_LAND),  # MAV_STATE_CRITICAL
    (_Snap(FlightMode.HOLD, status=5), {}, Verdict.FAILSAFE_HOLD),
    (_Snap(FlightMode.HOLD), {}, Verdict.MODE_CHANGED),
    (_Snap(FlightMode.HOLD), {"held_by_us": True}, Verdict.OK),
    (_Snap(FlightMode.LAND), {"settled": False}, Verdict.OK),  # our own mode command not answered yet
    (None, {"connected": False}, Verdict.LOST),
])
def test_a_vehicle_taken_over_is_told_from_its_own_failsafes(snap, kw, verdict):
    args = {"connected": True, "settled": True, "held_by_us": False, **kw}
    assert classify(snap, **args) is verdict


def test_offline_link_faults_are_seeded_and_cost_nothing_when_off(tmp_path):
    from gcs.runlog import read_run_log
    from sitl.offline import OfflineConfig, run_offline
    from sitl.scenarios import builtin_scenario

    sc = builtin_scenario("line")
    lossy = FaultSchedule(Impairment(0.3), Impairment(0.3, 0.05, 0.02), seed=3)
    logs = {}
    for name, links in (("plain", FaultSchedule()), ("lossy", lossy), ("lossy2", lossy)):
        run_offline(OfflineConfig(sc, duration_s=4.0, links=links), tmp_path / f"{name}.csv")
        logs[name] = read_run_log(tmp_path / f"{name}.csv").vehicles
    np.testing.assert_array_equal(logs["lossy"][2]["x_m"], logs["lossy2"][2]["x_m"])  # one seed, one run
    assert not np.array_equal(logs["lossy"][2]["x_m"], logs["plain"][2]["x_m"])  # the losses did something
    assert np.max(np.abs(logs["lossy"][2]["z_m"] - logs["plain"][2]["z_m"])) < 0.5  # ... and it still flies


def test_the_neighbour_inbox_delays_loses_and_partitions_per_receiver():
    from gcs.links.wire import StateLimited
    from gcs.service.neighbours import Inbox

    clock = {"sim": 10.0, "scenario": 0.0}
    sch = FaultSchedule(neighbour=Impairment(0.0, 0.1, 0.0),
                        partitions=(Partition(5.0, 6.0, (frozenset({1, 2}), frozenset({3}))),))
    inbox = Inbox(schedule=sch, receivers=[2, 3], sim_clock=lambda: clock["sim"],
                  scenario_clock=lambda: clock["scenario"])

    def state(sysid: int, t: float) -> StateLimited:
        return StateLimited(sysid, int(t * 10), t, np.zeros(6), np.zeros(3))

    inbox.put(state(1, 9.9))
    assert 1 in inbox.before(11.0) and 1 not in inbox.before(11.0, 2)  # 0.1 s on its way
    clock["sim"] = 10.11
    assert 1 in inbox.before(11.0, 2) and 1 in inbox.before(11.0, 3)  # arrived at both
    clock["scenario"] = 5.5  # partitioned: 3 hears nothing of 1, 2 still does
    inbox.put(state(1, 10.2))
    clock["sim"] = 10.5
    assert inbox.before(11.0, 2)[1].t_sim_s == 10.2 and inbox.before(11.0, 3)[1].t_sim_s == 9.9
    assert inbox.lost == 1


def test_link_faults_describe_themselves_for_metrics_json():
    w = LossWindow(5.0, 8.0, Impairment(0.5, 0.05, 0.02), frozenset({2, 3}), mavlink=True, neighbour=False)
    assert w.describe() == "loss 50 %, 50 +- 20 ms on MAVLink link touching agents [2, 3] from t = 5 s to 8 s"
    p = Partition(4.0, 5.5, (frozenset({1, 2}), frozenset({3})))
    assert p.describe() == "partition [1, 2] | [3] of the neighbour links from t = 4 s to 5.5 s"
