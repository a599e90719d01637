"""The formation service's command rules (gcs.service.commands.decide): accept and refuse."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.control.formation import paper_formation, v_formation
from gcs.control.info import InfoPattern
from gcs.links.wire.command import Command, ReplyStatus
from gcs.service.commands import ActionKind, CommandContext, Phase, decide


def ctx(formation=None, leader_z=2.0, on_ground=True):
    return CommandContext(formation or paper_formation(), InfoPattern.FULL, leader_z, on_ground)


@pytest.mark.parametrize("phase, cmd, next_phase, action", [
    (Phase.IDLE, Command.arm_all(), Phase.ARMED, ActionKind.ARM),
    (Phase.ARMED, Command.takeoff(2.0), Phase.ARMED, ActionKind.TAKEOFF),
    (Phase.IDLE, Command.start(), Phase.RUNNING, ActionKind.START),
    (Phase.ARMED, Command.start(), Phase.RUNNING, ActionKind.START),
    (Phase.RUNNING, Command.hold(), Phase.HELD, ActionKind.HOLD),
    (Phase.HELD, Command.resume(), Phase.RUNNING, ActionKind.RESUME),
    (Phase.RUNNING, Command.land(), Phase.LANDING, ActionKind.LAND),
    (Phase.FINISHED, Command.land(), Phase.LANDING, ActionKind.LAND),
    (Phase.LANDING, Command.disarm(), Phase.IDLE, ActionKind.DISARM),
    (Phase.HELD, Command.set_info_pattern(InfoPattern.LIMITED), Phase.HELD, ActionKind.SET_INFO),
])
def test_accepted_in_the_right_phase(phase, cmd, next_phase, action):
    d = decide(phase, cmd, ctx())
    assert d.status is ReplyStatus.ACCEPTED, d.message
    assert d.phase is next_phase and d.action.kind is action


@pytest.mark.parametrize("phase, cmd", [
    (Phase.IDLE, Command.takeoff(2.0)),  # not armed
    (Phase.RUNNING, Command.start()),
    (Phase.IDLE, Command.hold()),
    (Phase.RUNNING, Command.resume()),
    (Phase.IDLE, Command.land()),
    (Phase.RUNNING, Command.arm_all()),
    (Phase.LANDING, Command.set_info_pattern(InfoPattern.LIMITED)),
])
def test_refused_in_the_wrong_phase(phase, cmd):
    d = decide(phase, cmd, ctx())
    assert d.status is ReplyStatus.REFUSED and d.action is None
    assert d.phase is phase and cmd.code.name in d.message and phase.name in d.message


@pytest.mark.parametrize("phase, on_ground, again", [
    (Phase.IDLE, True, False), (Phase.ARMED, True, False), (Phase.ARMED, False, False),
    (Phase.FINISHED, False, True),  # hovering where the run ended: flies it again from there
    (Phase.FINISHED, True, True),  # --land-at-end landed them: takes off again
    (Phase.HELD, False, True),  # paused: START runs it from t = 0 (RESUME continues)
    (Phase.LANDING, True, True),  # touched down (disarmed or not yet): takes off again
])
def test_start_runs_the_scenario_from_every_phase_where_it_makes_sense(phase, on_ground, again):
    d = decide(phase, Command.start(), ctx(on_ground=on_ground))
    assert d.accepted, d.message
    assert d.phase is Phase.RUNNING and d.action.kind is ActionKind.START
    assert ("again from its t = 0" in d.message) is again
    assert ("from the ground" if on_ground else "from where the vehicles are") in d.message


def test_start_while_landing_in_the_air_is_refused():
    d = decide(Phase.LANDING, Command.start(), ctx(on_ground=False))
    assert not d.accepted and d.phase is Phase.LANDING and d.action is None
    assert d.message.startswith("START refused while LANDING") and "touchdown" in d.message


def test_start_again_refused_when_agents_live_elsewhere():
    f = paper_formation()
    first = decide(Phase.IDLE, Command.start(), CommandContext(f, InfoPattern.FULL, 0.0, True, agents_here=(1,)))
    assert first.accepted  # the first run of a spread swarm: its follower processes wait for it
    d = decide(Phase.FINISHED, Command.start(), CommandContext(f, InfoPattern.FULL, 2.0, False, agents_here=(1,)))
    assert not d.accepted and "restart the swarm" in d.message


def test_start_while_running_is_refused():
    d = decide(Phase.RUNNING, Command.start(), ctx())
    assert not d.accepted and "START refused in phase RUNNING" in d.message


def test_disarm_in_the_air_is_refused():
    d = decide(Phase.FINISHED, Command.disarm(), ctx(on_ground=False))
    assert not d.accepted and "in the air" in d.message


@pytest.mark.parametrize("phase", list(Phase))
def test_set_speedup_accepted_in_every_phase_when_flying_the_whole_swarm(phase):
    f = paper_formation()
    for here in ((), tuple(f.agents)):
        c = CommandContext(f, InfoPattern.FULL, 2.0, True, agents_here=here)
        d = decide(phase, Command.set_speedup(2.5), c)
        assert d.accepted and d.phase is phase and "2.5" in d.message
        assert d.action.kind is ActionKind.SET_SPEEDUP and d.action.speedup == 2.5


def test_set_speedup_bounds():
    assert decide(Phase.RUNNING, Command.set_speedup(50.0), ctx()).accepted
    d = decide(Phase.RUNNING, Command.set_speedup(50.5), ctx())
    assert not d.accepted and "(0, 50]" in d.message and d.action is None


def test_set_speedup_refused_when_agents_live_elsewhere():
    f = paper_formation()
    here = tuple(f.agents)[:-1]
    c = CommandContext(f, InfoPattern.FULL, 2.0, True, agents_here=here)
    d = decide(Phase.RUNNING, Command.set_speedup(2.0), c)
    assert not d.accepted and d.phase is Phase.RUNNING and d.action is None
    assert "SET_SPEEDUP refused" in d.message and str(sorted(here)) in d.message


def test_set_info_pattern_maps_the_wire_enum():
    d = decide(Phase.IDLE, Command.set_info_pattern(InfoPattern.LIMITED), ctx())
    assert d.action.info is InfoPattern.LIMITED and d.action.from_step is None  # not running: at once


def _running(followers_here=(), switch_at=(12, 4.5)):
    return CommandContext(paper_formation(), InfoPattern.FULL, 2.0, False, followers_here, switch_at=switch_at)


@pytest.mark.parametrize("wire, info, kind", [(InfoPattern.LIMITED, InfoPattern.LIMITED, "StateLimited"),
                                              (InfoPattern.FULL, InfoPattern.FULL, "StateFull")])
def test_set_info_pattern_while_running_names_the_step(wire, info, kind):
    d = decide(Phase.RUNNING, Command.set_info_pattern(wire), _running(followers_here=(2, 3)))
    assert d.accepted and d.phase is Phase.RUNNING, d.message
    assert d.action.kind is ActionKind.SET_INFO and d.action.info is info and d.action.from_step == 12
    assert "from step 12" in d.message and "4.500 s" in d.message and kind in d.message


def test_set_info_pattern_while_running_refused_when_followers_live_elsewhere():
    d = decide(Phase.RUNNING, Command.set_info_pattern(InfoPattern.LIMITED), _running(followers_here=(2,)))
    assert not d.accepted and d.action is None and d.phase is Phase.RUNNING
    assert "flies followers [2] of [2, 3]" in d.message and "old pattern" in d.message
    d = decide(Phase.HELD, Command.set_info_pattern(InfoPattern.LIMITED), _running(followers_here=(2,)))
    assert d.accepted  # not running: each process switches on its own before RESUME


def test_set_info_pattern_while_running_before_the_first_step_is_refused():
    d = decide(Phase.RUNNING, Command.set_info_pattern(InfoPattern.LIMITED), _running(switch_at=None))
    assert not d.accepted and "no next step" in d.message


def test_set_offset_accepted_builds_the_new_formation():
    d = decide(Phase.RUNNING, Command.set_offset(2, (3.0, 0.0, 1.0)), ctx())
    assert d.accepted, d.message
    f = d.action.formation
    np.testing.assert_allclose(f.slot(2), [3.0, 0.0, 1.0])
    np.testing.assert_allclose(f.slot(3), paper_formation().slot(3))


def test_set_offset_below_ground_is_refused():
    d = decide(Phase.RUNNING, Command.set_offset(2, (2.0, 0.0, -3.0)), ctx(leader_z=2.0))
    assert not d.accepted and "below the ground" in d.message


def test_set_offset_before_the_leader_reports_is_refused_as_unknown_height():
    d = decide(Phase.IDLE, Command.set_offset(2, (2.0, 0.0, 1.0)), ctx(leader_z=float("nan")))
    assert not d.accepted and "not known yet" in d.message and "below the ground" not in d.message


def test_set_offset_too_close_to_another_slot_is_refused():
    slot3 = paper_formation().slot(3)
    d = decide(Phase.RUNNING, Command.set_offset(2, tuple(slot3 + [0.3, 0, 0])), ctx())
    assert not d.accepted and "within 0.5 m" in d.message and "agent 3" in d.message
    d = decide(Phase.RUNNING, Command.set_offset(2, (0.2, 0.0, 0.1)), ctx())  # onto the leader
    assert not d.accepted and "agent 1" in d.message


def test_set_offset_of_a_non_follower_is_refused():
    d = decide(Phase.RUNNING, Command.set_offset(7, (2.0, 0.0, 2.0)), ctx())
    assert not d.accepted and "not a follower" in d.message


def test_set_offset_that_conflicts_with_dependants_is_refused():
    f = v_formation(3)  # follower-follower edges: moving one breaks the others' offsets
    j = f.followers[0]
    dependants = f.dependants(j)
    assert dependants, "the test needs a follower that another follower depends on"
    d = decide(Phase.RUNNING, Command.set_offset(j, tuple(f.slot(j) + [0.0, 0.0, 1.5])), ctx(f))
    assert not d.accepted and "conflicting offsets" in d.message


# ---------------------------------------------------------------- SET_SCENARIO
def _with_resolver(resolve, formation=None, followers_here=(), on_ground=True):
    return CommandContext(formation or paper_formation(), InfoPattern.FULL, 2.0, on_ground, followers_here, resolve)


def _resolve(name):
    from sitl.scenarios import resolve_scenario
    return resolve_scenario(name)


@pytest.mark.parametrize("phase, next_phase", [
    (Phase.IDLE, Phase.IDLE), (Phase.ARMED, Phase.ARMED), (Phase.HELD, Phase.HELD),
    (Phase.FINISHED, Phase.HELD),  # vehicles hold already: RESUME flies the new scenario
])
def test_set_scenario_accepted_when_not_running(phase, next_phase):
    from gcs.control.references import SpiralReference
    d = decide(phase, Command.set_scenario("spiral"), _with_resolver(_resolve))
    assert d.accepted, d.message
    assert d.phase is next_phase and d.action.kind is ActionKind.SET_SCENARIO
    assert isinstance(d.action.reference, SpiralReference) and d.action.scenario == "spiral"
    assert d.action.formation.agents == paper_formation().agents and d.action.duration_s == 40.0
    assert "spiral" in d.message and "SpiralReference" in d.message


def test_set_scenario_refused_while_running():
    d = decide(Phase.RUNNING, Command.set_scenario("spiral"), _with_resolver(_resolve))
    assert not d.accepted and d.action is None and d.phase is Phase.RUNNING
    assert "RUNNING" in d.message and "HOLD" in d.message


def test_set_scenario_refused_while_landing_in_the_air():
    d = decide(Phase.LANDING, Command.set_scenario("spiral"), _with_resolver(_resolve, on_ground=False))
    assert not d.accepted and "LANDING" in d.message and "touchdown" in d.message


def test_set_scenario_after_touchdown_is_accepted_and_start_flies_it():
    d = decide(Phase.LANDING, Command.set_scenario("spiral"), _with_resolver(_resolve))
    assert d.accepted and d.phase is Phase.IDLE and d.action.kind is ActionKind.SET_SCENARIO
    assert "START flies it" in d.message


def test_set_scenario_refused_for_other_agents():
    five = v_formation(4)  # this swarm flies 1..5; the paper's spiral has 1..3
    d = decide(Phase.HELD, Command.set_scenario("spiral"), _with_resolver(_resolve, five))
    assert not d.accepted and d.action is None
    assert d.message.endswith(f"scenario spiral has agents [1, 2, 3], this swarm flies {sorted(five.agents)}")


def test_set_scenario_refused_unknown_name_and_without_resolver():
    d = decide(Phase.HELD, Command.set_scenario("nosuch"), _with_resolver(_resolve))
    assert not d.accepted and "unknown scenario 'nosuch'" in d.message
    d = decide(Phase.HELD, Command.set_scenario("spiral"), ctx())
    assert not d.accepted and "resolver" in d.message


def test_set_scenario_takes_a_tuple_and_reports_moved_slots():
    from gcs.control.references import LineReference
    f = paper_formation()
    moved = f.with_offsets(2, {1: (3.0, 0.0, 2.0)})
    d = decide(Phase.IDLE, Command.set_scenario("mine"), _with_resolver(lambda n: (LineReference(), moved)))
    assert d.accepted and d.action.formation is moved and d.action.duration_s is None
    assert "followers [2]" in d.message
    d = decide(Phase.IDLE, Command.set_scenario("bad"), _with_resolver(lambda n: (None, moved)))
    assert not d.accepted


def test_set_scenario_refused_when_followers_live_elsewhere():
    d = decide(Phase.HELD, Command.set_scenario("spiral"), _with_resolver(_resolve, followers_here=(2,)))
    assert not d.accepted and "would keep the old formation" in d.message
