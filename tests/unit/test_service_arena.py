"""The scenario's arena (gcs.service.arena) and the command bounds it sets (decide)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs.control.info import InfoPattern
from gcs.links.wire.command import Command, ReplyStatus
from gcs.service.arena import ARENA_MARGIN_M, Arena
from gcs.service.commands import ActionKind, CommandContext, Phase, decide
from sitl.scenarios import builtin_scenario

T = 0.3


def line_arena() -> Arena:
    sc = builtin_scenario("line")
    return Arena.of(sc.reference, sc.formation, sc.duration_s, T)


def test_the_line_arena_is_its_path_and_slots_grown_by_the_margin():
    a = line_arena()  # eq. (27): 0.2 t on every axis for 30 s; slots (2, 0, 2) and (-2, 0, 2)
    assert a.path_lo_enu_m == pytest.approx((0.0, 0.0, 0.0)) and a.path_hi_enu_m == pytest.approx((6.0, 6.0, 6.0))
    m = ARENA_MARGIN_M
    assert a.lo_enu_m == pytest.approx((-2.0 - m, -m, 0.0))  # the floor is the ground
    assert a.hi_enu_m == pytest.approx((8.0 + m, 6.0 + m, 8.0 + m))
    lo, hi = a.offset_range()
    assert lo[:2] == pytest.approx((-2.0 - m, -m)) and lo[2] == -np.inf
    assert hi == pytest.approx((2.0 + m, m, 2.0 + m))
    assert a.ceiling_m == pytest.approx(8.0 + m)


def test_the_arena_takes_the_spiral_and_a_wide_formation():
    sc = builtin_scenario("spiral")
    a = Arena.of(sc.reference, sc.formation, sc.duration_s, T)
    assert a.path_hi_enu_m[0] == pytest.approx(10.0)  # eq. (28): R = 10 m about the origin at t = 0
    wide = builtin_scenario("line").with_followers(10)
    b = Arena.of(wide.reference, wide.formation, wide.duration_s, T)
    lo, hi = b.offset_range()
    for i in wide.formation.followers:  # the scenario's own slots are always inside
        assert b.offset_problem(wide.formation.slot(i)) is None, (i, wide.formation.slot(i))
    assert np.all(hi - lo >= 2 * ARENA_MARGIN_M)


def ctx(arena: Arena | None, leader_z: float = 2.0) -> CommandContext:
    return CommandContext(builtin_scenario("line").formation, InfoPattern.FULL, leader_z, True, arena=arena)


@pytest.mark.parametrize("d", [(1e6, 0.0, 2.0), (0.0, -11.0, 2.0), (12.5, 0.0, 2.0), (3.0, 0.0, 13.0)])
def test_set_offset_beyond_the_arena_is_refused_in_one_line(d):
    r = decide(Phase.RUNNING, Command.set_offset(2, d), ctx(line_arena()))
    assert r.status is ReplyStatus.REFUSED and r.action is None and r.phase is Phase.RUNNING
    assert r.message.startswith("SET_OFFSET refused: slot") and "leaves the arena" in r.message
    assert "\n" not in r.message


def test_set_offset_inside_the_arena_is_accepted():
    for d in [(12.0, 0.0, 2.0), (4.0, 10.0, 12.0), (3.0, 1.0, -1.0)]:  # -1 m: the leader is 2 m up now
        r = decide(Phase.RUNNING, Command.set_offset(2, d), ctx(line_arena()))
        assert r.accepted and r.action.kind is ActionKind.SET_FORMATION, (d, r.message)
    r = decide(Phase.RUNNING, Command.set_offset(2, (1e6, 0.0, 2.0)), ctx(None))  # no arena: no bound
    assert r.accepted


def test_takeoff_above_the_ceiling_is_refused():
    a = line_arena()
    assert decide(Phase.ARMED, Command.takeoff(a.ceiling_m), ctx(a)).accepted
    r = decide(Phase.ARMED, Command.takeoff(a.ceiling_m + 0.5), ctx(a))
    assert not r.accepted and "ceiling" in r.message and r.phase is Phase.ARMED


def test_set_offset_arena_comes_from_the_scenario_not_the_moved_slots():
    sc = builtin_scenario("line")
    a = line_arena()
    moved = sc.formation.with_offsets(2, {1: (12.0, 0.0, 2.0)})
    c = dataclasses.replace(ctx(a), formation=moved)  # a slot moved to the edge: the arena stays
    assert decide(Phase.RUNNING, Command.set_offset(3, (-12.0, 0.0, 2.0)), c).accepted
    assert not decide(Phase.RUNNING, Command.set_offset(3, (-14.5, 0.0, 2.0)), c).accepted


def test_bad_arena_is_a_value_error():
    with pytest.raises(ValueError):
        Arena((0, 0, 0), (1, 1, 1), (0, 0, 0), (2, 2, 2))  # the path outside the box
    with pytest.raises(ValueError):
        Arena((0, 0, float("nan")), (1, 1, 1), (0, 0, 0), (1, 1, 1))
    sc = builtin_scenario("line")
    with pytest.raises(ValueError):
        Arena.of(sc.reference, sc.formation, sc.duration_s, T, margin_m=-1.0)
