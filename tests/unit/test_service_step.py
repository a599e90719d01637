"""One control step's decisions (gcs.service.step.decide_step), alone: no links, no bus, no clock."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from gcs.agents import FollowerAgent, LeaderAgent, initial_neighbour_data
from gcs.control.follower_mpc import FollowerMpcConfig, InfoPattern, NeighbourData
from gcs.service.failsafe import FreshVerdict
from gcs.service.step import AttitudeSetpoint, RotorSetpoint, StepInput, StepSettings, decide_step
from sitl.scenarios import builtin_scenario
from vehicles.dynamics import DynamicsModel, initial_state, view
from vehicles.params import PAPER_QUAD as P

T, N = 0.3, 10
SC = builtin_scenario("line")


def _clock():
    ticks = itertools.count()
    return lambda: 1e-3 * next(ticks)  # every solve "takes" 1 ms


def _agents(info=InfoPattern.FULL):
    cfg = FollowerMpcConfig(info=info)
    leader = LeaderAgent(SC.leader, P, SC.reference, info)
    followers = {i: FollowerAgent(i, P, SC.formation.offsets(i), cfg) for i in SC.formation.followers}
    return leader, followers


def _views():
    return {s.sysid: view(DynamicsModel.PAPER, initial_state(DynamicsModel.PAPER, s.p_enu_m, s.yaw_rad))
            for s in SC.starts}


def _input(views, heard, *, t_k=0.0, held=frozenset(), starting=True, info=InfoPattern.FULL):
    zero = {s: 0.0 for s in views}
    acting = {s: RotorSetpoint(np.zeros(4)) if s == SC.leader else AttitudeSetpoint(np.array([1.0, 0, 0, 0]), 0.0)
              for s in views}
    return StepInput(t_k, t_k, views, zero, zero, acting, heard, info, held, starting)


SETTINGS = StepSettings(P, DynamicsModel.PAPER, SC.reference, T, 3 * T, 6 * T)


def _at_rest(views, t_k=0.0, info=InfoPattern.FULL):
    return {s: initial_neighbour_data(s, v, t_k, T, N, info) for s, v in views.items()}


def test_step_zero_is_what_the_offline_runner_decides():
    views = _views()
    heard = _at_rest(views)
    out = decide_step(_input(views, heard), *_agents(), SETTINGS, _clock())
    assert out.leader_error is None and sorted(out.decisions) == [1, 2, 3]
    leader, followers = _agents()  # fresh agents, driven by hand as sitl.offline does
    ls = leader.step(0.0, views[1], _clock())
    lead = out.decisions[1]
    assert isinstance(lead.setpoint, RotorSetpoint) and lead.entry.leader
    np.testing.assert_allclose(lead.setpoint.omega_rad_s, ls.omega_rad_s)
    np.testing.assert_allclose(lead.published.u_plan, ls.published.u_plan)
    for i, agent in followers.items():
        fs = agent.step(0.0, views[i], heard, float(ls.euler_ref_rad[2]), _clock())
        d = out.decisions[i]
        assert isinstance(d.setpoint, AttitudeSetpoint) and not d.entry.leader
        np.testing.assert_allclose(d.setpoint.q_wxyz_enu_flu, fs.q_wxyz_enu_flu)
        assert d.setpoint.thrust_n == pytest.approx(fs.thrust_n)
        assert d.published.t_s == 0.0 and out.freshness[i].verdict is FreshVerdict.STEP
    assert all(d.entry.solve_s == pytest.approx(1e-3) for d in out.decisions.values())


def test_records_are_frozen():
    views = _views()
    out = decide_step(_input(views, _at_rest(views)), *_agents(), SETTINGS, _clock())
    with pytest.raises(AttributeError):
        out.decisions[2].setpoint.thrust_n = 1.0


def test_stale_neighbours_hold_a_follower_and_it_sends_nothing():
    views = _views()
    heard = {s: NeighbourData(d.sysid, d.x_tr, d.u_plan, -10.0) for s, d in _at_rest(views).items()}
    out = decide_step(_input(views, heard, t_k=3.0, starting=False), *_agents(), SETTINGS, _clock())
    assert 1 in out.decisions  # the leader needs nobody
    for i in (2, 3):
        assert out.freshness[i].verdict is FreshVerdict.HOLD and i not in out.decisions


def test_a_held_follower_resumes_on_fresh_data_and_solves():
    views = _views()
    out = decide_step(_input(views, _at_rest(views, 3.0), t_k=3.0, held=frozenset({2}), starting=False),
                      *_agents(), SETTINGS, _clock())
    assert out.freshness[2].verdict is FreshVerdict.RESUME and 2 in out.decisions
    assert out.freshness[3].verdict is FreshVerdict.STEP


def test_never_heard_neighbours_wait_at_the_start():
    views = _views()
    out = decide_step(_input(views, {}), None, _agents()[1], SETTINGS, _clock())
    assert not out.decisions and {f.verdict for f in out.freshness.values()} == {FreshVerdict.WAIT}


def test_limited_information_publishes_one_input():
    views = _views()
    out = decide_step(_input(views, _at_rest(views, info=InfoPattern.LIMITED), info=InfoPattern.LIMITED),
                      *_agents(InfoPattern.LIMITED), SETTINGS, _clock())
    assert all(np.asarray(d.published.u_plan).reshape(-1, 3).shape[0] == 1 for d in out.decisions.values())
