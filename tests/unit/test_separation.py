"""Separation constraints in P2/P3: the rows, the plans they give, and the shared split."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.follower_mpc import (
    FollowerFormulation,
    FollowerMpc,
    FollowerMpcConfig,
    NeighbourData,
    SeparationConfig,
)
from gcs.control.separation import default_d_safe_m, separation_rows
from vehicles.params import PAPER_QUAD

D_SAFE = default_d_safe_m(PAPER_QUAD.arm_m)
N = 10
LEADER = [0.0, -20.0, 2.0]  # far away: the follower's targets are its offsets from here


def _cfg(**sep) -> FollowerMpcConfig:
    return FollowerMpcConfig(formulation=FollowerFormulation.PAPER, separation=SeparationConfig(**sep))


def _still(sysid, p, t_s=0.0) -> NeighbourData:
    return NeighbourData(sysid, np.r_[p, 0.0, 0.0, 0.0], np.zeros((N, 3)), t_s)


def test_default_d_safe_is_four_arm_lengths():
    assert pytest.approx(4 * 0.225) == D_SAFE
    assert FollowerMpc(PAPER_QUAD, {1: [0, 0, 1]}).d_safe_m == pytest.approx(D_SAFE)
    for bad in (dict(d_safe_m=0.0), dict(range_m=-1.0), dict(max_vehicles=0), dict(keep_right_rad=2.0)):
        with pytest.raises(ValueError):
            SeparationConfig(**bad)


def test_rows_only_for_vehicles_in_range_and_each_row_is_a_safe_half_space():
    su3 = np.tile(np.eye(3, 3 * N), (N, 1, 1))  # any sensitivity: we check the geometry
    p_lin = np.column_stack([np.linspace(0, 5, N + 1), np.zeros(N + 1), np.full(N + 1, 2.0)])
    far = p_lin + [0.0, 10.0, 0.0]
    near = p_lin[::-1] + [0.0, 0.3, 0.0]  # head-on, 0.3 m off the line
    rows, lower, used = separation_rows(p_lin, [far, near], np.array([1.0, 1.0]), su3, p_lin[1:], D_SAFE,
                                        SeparationConfig())
    assert used == [1] and rows.shape == (2 * N, 3 * N) and lower.shape == (2 * N,)
    # every row's normal is a unit vector: n . (p_i - p_j) >= d implies |p_i - p_j| >= d
    normals = rows[:, :3]  # with this su3 the row is the normal itself
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    rows0, _, used0 = separation_rows(p_lin, [far], np.array([1.0]), su3, p_lin[1:], D_SAFE, SeparationConfig())
    assert used0 == [] and rows0.shape == (0, 3 * N)


def test_a_still_vehicle_on_the_way_is_passed_at_d_safe():
    """The follower's target lies beyond a hovering stranger: its plan keeps d_safe all along."""
    mpc = FollowerMpc(PAPER_QUAD, {1: [4.0, 20.0, 0.0]}, _cfg())
    lead = {1: _still(1, LEADER)}
    stranger = {7: _still(7, [2.0, 0.05, 2.0])}
    x = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0])
    for _ in range(12):  # re-linearised each step, as in flight
        res = mpc.solve(x, lead, others=stranger)
        assert res.status.usable
        gap = np.linalg.norm(res.x_pred[1:, :3] - [2.0, 0.05, 2.0], axis=1)
        x = res.x_pred[1].copy()
    assert gap.min() >= D_SAFE - 1e-3 and res.separation_slack_m < 1e-6
    free = FollowerMpc(PAPER_QUAD, {1: [4.0, 20.0, 0.0]}, _cfg(enabled=False))
    res = free.solve(np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0]), lead, others=stranger)
    assert np.linalg.norm(res.x_pred[1:, :3] - [2.0, 0.05, 2.0], axis=1).min() < D_SAFE  # it would not


def test_head_on_the_follower_keeps_right():
    """Facing a vehicle head-on (east-bound, the other west-bound), it swerves south: its right."""
    mpc = FollowerMpc(PAPER_QUAD, {1: [6.0, 20.0, 0.0]}, _cfg())
    lead = {1: _still(1, LEADER)}
    other = {3: NeighbourData(3, np.r_[3.0, 0.0, 2.0, -1.0, 0.0, 0.0], np.zeros((N, 3)), 0.0)}
    res = mpc.solve(np.array([1.0, 0.0, 2.0, 1.0, 0.0, 0.0]), lead, others=other)
    assert res.separation_vehicles == (3,)
    assert res.x_pred[4, 1] < -0.05  # y < 0: south of the line


def test_shared_responsibility_asks_half_of_a_cooperative_vehicle():
    """With a cooperative vehicle the follower keeps d_safe / 2 from the midpoint of the two plans."""
    lead = {1: _still(1, LEADER)}
    other = {3: NeighbourData(3, np.r_[3.0, 0.0, 2.0, -1.0, 0.0, 0.0], np.zeros((N, 3)), 0.0)}
    x0 = np.array([1.0, 0.0, 2.0, 1.0, 0.0, 0.0])
    mins = {}
    for share, coop in (("full", ()), ("half", {3})):
        mpc = FollowerMpc(PAPER_QUAD, {1: [6.0, 20.0, 0.0]}, _cfg(keep_right_rad=math.radians(10.0)))
        for _ in range(3):
            res = mpc.solve(x0, lead, others=other, cooperative=coop)
        other_path = np.array([[3.0 - 0.3 * h - 0.3, 0.0, 2.0] for h in range(N + 1)])
        mins[share] = np.linalg.norm(res.x_pred[:, :3] - other_path, axis=1).min()
    assert mins["half"] < mins["full"]  # half the swerve: the other swerves too


def test_stale_data_of_a_stranger_is_not_used():
    mpc = FollowerMpc(PAPER_QUAD, {1: [4.0, 20.0, 0.0]}, _cfg())
    lead = {1: _still(1, LEADER, t_s=9.7)}
    res = mpc.solve(np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0]), lead, now_s=10.0,
                    others={7: _still(7, [2.0, 0.0, 2.0], t_s=5.0)})
    assert res.separation_vehicles == ()


def test_compiled_rows_are_the_half_spaces_of_their_definition():
    """SeparationRows against the formula written out here: for a vehicle j with share s,
    stage h's two rows are n . Su_h (n = n_h, then n_{h-1}, rotated keep_right about +z) with
    lower bound s d_safe + n . (c_j(h) - p_free(h)), c_j = p_j + (1 - s)(p_lin - p_j)."""
    rng = np.random.default_rng(3)
    su3 = rng.normal(size=(N, 3, 3 * N))
    p_lin = rng.normal(size=(N + 1, 3))
    p_free = rng.normal(size=(N, 3))
    others = [p_lin + rng.normal(scale=0.8, size=(N + 1, 3)) for _ in range(4)]
    others[1] = p_lin.copy()  # on top of each other: separated along +x
    share = np.array([1.0, 0.5, 0.5, 1.0])
    cfg = SeparationConfig()
    rows, lower, used = separation_rows(p_lin, others, share, su3, p_free, D_SAFE, cfg)
    c, s = math.cos(cfg.keep_right_rad), math.sin(cfg.keep_right_rad)
    closest = [min(np.linalg.norm(p_lin[h] - o[h]) for h in range(1, N + 1)) for o in others]
    assert used == sorted(range(4), key=lambda i: closest[i])[:cfg.max_vehicles]
    for k, j in enumerate(used):
        pj = others[j]

        def normal(h):
            d = p_lin[h] - pj[h]
            n = d / np.linalg.norm(d) if np.linalg.norm(d) >= 1e-6 else np.array([1.0, 0.0, 0.0])
            return np.array([c * n[0] - s * n[1], s * n[0] + c * n[1], n[2]])

        for first in (True, False):
            for h in range(1, N + 1):
                n = normal(h if first else h - 1)
                r = 2 * N * k + (0 if first else N) + h - 1
                centre = pj[h] + (1.0 - share[j]) * (p_lin[h] - pj[h])
                np.testing.assert_allclose(rows[r], n @ su3[h - 1], atol=1e-12)
                assert lower[r] == pytest.approx(share[j] * D_SAFE + n @ (centre - p_free[h - 1]), abs=1e-12)


def test_others_predicted_once_give_the_same_solve_as_the_mapping():
    """predict_others once for the step, shared by the followers, is what each follower
    would predict itself from the mapping; the follower's own entry is left out."""
    lead = {1: _still(1, LEADER)}
    heard = {**lead, 5: _still(5, [2.0, 0.4, 2.0]), 6: _still(6, [1.0, -0.6, 2.0]), 7: _still(7, [0.0, 0.0, 2.0])}
    x0 = np.array([0.0, 0.0, 2.0, 1.0, 0.0, 0.0])
    mapping = FollowerMpc(PAPER_QUAD, {1: [4.0, 20.0, 0.0]}, _cfg(), sysid=7)
    shared = FollowerMpc(PAPER_QUAD, {1: [4.0, 20.0, 0.0]}, _cfg(), sysid=7)
    paths = shared.predict_others(heard)
    assert sorted(paths.ids.tolist()) == [1, 5, 6, 7]
    a = mapping.solve(x0, lead, others=heard, cooperative={5, 6})
    b = shared.solve(x0, lead, others=paths, cooperative={5, 6})
    assert 7 not in a.separation_vehicles and set(a.separation_vehicles) == set(b.separation_vehicles) == {5, 6}
    np.testing.assert_array_equal(a.plan, b.plan)
    other = FollowerMpc(PAPER_QUAD, {1: [4.0, 20.0, 0.0]}, _cfg(max_age_s=0.5))
    with pytest.raises(ValueError, match="predicted"):
        other.solve(x0, lead, others=paths)


@pytest.mark.parametrize("slots", [4, 16])  # 4: more others than free slots (pre-filtered); 16: all fit
def test_the_step_data_chooses_and_fills_the_rows_as_separation_rows_does(slots):
    """The compiled step's choice (nearest within reach first, ties to the earlier vehicle:
    the neighbours, then ``others`` in order) and the rows it writes into A are
    separation_rows' for the same paths."""
    lead = {1: _still(1, [0.5, 0.2, 2.0])}
    spots = {4: [1.5, 0.3, 2.0], 5: [0.0, 1.2, 2.0], 6: [9.0, 0.0, 2.0], 7: [0.0, 1.2, 2.0], 8: [-1.6, -0.5, 2.0],
             9: [0.2, -1.9, 2.0]}  # 6 out of reach; 5 and 7 tie for the third place: 5 has it
    others = {j: _still(j, p) for j, p in spots.items()}
    coop = frozenset({5, 8})
    mpc = FollowerMpc(PAPER_QUAD, {1: [4.0, 20.0, 0.0]}, _cfg(), slots=slots, sysid=3)
    x0 = np.array([0.0, 0.0, 2.0, 0.3, 0.0, 0.0])
    for step in range(2):  # (the second with a linearisation path from the first plan)
        res = mpc.solve(x0, lead, others={**others, 3: _still(3, x0[:3])}, cooperative=coop)
        d = mpc._data
        ids = [1, *others]
        paths = [mpc.predict_others(lead).paths[0], *mpc.predict_others(others).paths]
        share = np.array([0.5 if j in coop else 1.0 for j in ids])
        rows, lower, used = separation_rows(d.p_lin, paths, share, mpc._su.reshape(N, 3, 3 * N), d.p_free, D_SAFE,
                                            SeparationConfig())
        assert res.separation_vehicles == tuple(ids[i] for i in used) and len(used) == 3
        if step == 0:
            assert res.separation_vehicles == (1, 4, 5)
        m = 2 * N * len(used)
        np.testing.assert_array_equal(mpc._amat[4 * N:4 * N + m, :-1], rows)
        np.testing.assert_array_equal(mpc._solver.row_lower[4 * N:4 * N + m], lower)
        assert np.all(mpc._amat[4 * N + m:, :-1] == 0.0)
        x0 = res.x_pred[1].copy()


def _moving(sysid, p, u, t_s=0.0) -> NeighbourData:
    """A vehicle at p, at rest, whose plan asks for the acceleration u from its second stage on."""
    plan = np.zeros((N, 3))
    plan[1:] = u
    return NeighbourData(sysid, np.r_[p, 0.0, 0.0, 0.0], plan, t_s)


def test_a_followers_plan_is_predicted_through_the_lag_as_it_predicts_itself():
    """With the lag-aware formulation the other followers (``lagged``) are predicted as each
    follower predicts itself: their plan asks for u_tr, which the attitude loop realises
    late (its state when published taken at rest: [p, v] do not say); the leader's plan is
    its acceleration (the double integrator)."""
    from gcs.control.follower_model import (
        DEFAULT_ATTITUDE_LAG,
        neighbour_path_map,
        prediction_model,
        stacked_prediction,
    )
    from gcs.control.follower_mpc import Discretisation, transition_matrices

    a2, b2 = transition_matrices(0.3, Discretisation.ZERO_ORDER_HOLD)
    a10, b10 = prediction_model(FollowerFormulation.LAG_AWARE, DEFAULT_ATTITUDE_LAG, 0.3)
    step = _moving(5, [0.0, 0.0, 2.0], [1.0, 0.0, 0.0])
    m2, m10 = (neighbour_path_map(a, b, N, 0, N, True, False) for a, b in ((a2, b2), (a10, b10)))
    phi, gamma = stacked_prediction(a10, b10, N)  # the lag model's own prediction, the lag at rest
    own = (phi @ np.r_[step.x_tr, np.zeros(4)] + gamma @ step.u_plan.ravel())[:, 0:3].ravel()
    np.testing.assert_allclose(m10 @ step.flat, own, atol=1e-12)
    coast = NeighbourData(5, np.r_[1.0, 2.0, 2.0, 0.5, -0.2, 0.1], np.zeros((N, 3)), 0.0)
    np.testing.assert_allclose(m10 @ coast.flat, m2 @ coast.flat, atol=1e-12)  # no input: no lag to show
    m2, m10 = (neighbour_path_map(a, b, N, 1, N, True, False) for a, b in ((a2, b2), (a10, b10)))
    p2, p10 = (m @ step.flat for m in (m2, m10))
    assert np.all(p10[6::3] < p2[6::3] - 1e-3)  # x from h = 2 on: behind
    np.testing.assert_allclose(p10[2::3], p2[2::3], atol=1e-12)  # vertical: no lag

    heard = {1: _moving(1, [0.0, 3.0, 2.0], [1.0, 0.0, 0.0]), 5: step}
    lag = FollowerMpcConfig(separation=SeparationConfig())
    ours = FollowerMpc(PAPER_QUAD, {1: [4.0, 20.0, 0.0]}, lag, sysid=3, lagged={3, 5}).predict_others(heard)
    plain = FollowerMpc(PAPER_QUAD, {1: [4.0, 20.0, 0.0]}, lag, sysid=3).predict_others(heard)
    rows = {int(j): r for r, j in enumerate(ours.ids)}
    np.testing.assert_array_equal(ours.paths[rows[1]], plain.paths[rows[1]])  # the leader: as it was
    np.testing.assert_allclose(ours.paths[rows[5]].ravel(), p10, atol=1e-12)
    assert ours.spec != plain.spec  # (a follower predicting otherwise cannot reuse them)
    paper = (FollowerMpc(PAPER_QUAD, {1: [4.0, 20.0, 0.0]}, _cfg(), sysid=3, lagged=g).predict_others(heard)
             for g in ({3, 5}, ()))
    np.testing.assert_array_equal(*(p.paths for p in paper))  # the paper's scheme: as the paper predicts


def test_a_follower_neighbour_is_kept_from_once_on_its_lagged_path():
    """A neighbour that is a follower, within reach: kept from on the path through the lag
    (given again with the others), not on its cost path as well."""
    nb = _moving(5, [0.0, 1.3, 2.0], [0.0, -1.0, 0.0])
    lag = FollowerMpcConfig(separation=SeparationConfig())
    mpc = FollowerMpc(PAPER_QUAD, {5: [0.0, -2.0, 0.0]}, lag, sysid=3, lagged={3, 5})
    x0 = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0])
    heard = {5: nb, 3: _still(3, x0[:3])}
    res = mpc.solve(x0, {5: nb}, others=mpc.predict_others(heard), cooperative=frozenset({5}))
    assert res.separation_vehicles == (5,)
    d = mpc._data
    np.testing.assert_array_equal(d.paths[1], mpc.predict_others(heard).paths[0].ravel())  # slot 1: lagged
    assert not np.array_equal(d.paths[0], d.paths[1])  # slot 0: its cost path (the double integrator)
    assert int(d.pick[0]) == 1
    alone = mpc.solve(x0, {5: nb}, cooperative=frozenset({5}))  # no others: its cost path, as before
    assert alone.separation_vehicles == (5,) and int(d.pick[0]) == 0
