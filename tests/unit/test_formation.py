"""The formation graph: offsets, slots, and every way a formation can be wrong."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.control.formation import Formation, FormationEdge, formation_from_slots, paper_formation, v_formation


def test_paper_formation_matches_example_one() -> None:
    f = paper_formation()
    assert f.leader == 1 and f.followers == (2, 3)
    assert f.neighbours(2) == (1,) and f.neighbours(3) == (1,)
    np.testing.assert_array_equal(f.offsets(2)[1], [2.0, 0.0, 2.0])
    np.testing.assert_array_equal(f.offsets(3)[1], [-2.0, 0.0, 2.0])
    # Sign convention: p_i = p_j + d_ij, so the followers sit 2 m above the leader.
    np.testing.assert_array_equal(f.slot(2), [2.0, 0.0, 2.0])
    np.testing.assert_array_equal(f.slot(1), [0.0, 0.0, 0.0])
    assert f.dependants(1) == (2, 3)


def test_slots_sum_offsets_along_a_chain() -> None:
    f = Formation(agents=(1, 2, 3), edges=(FormationEdge(2, 1, (1, 0, 2)), FormationEdge(3, 2, (0, -1, 0.5))))
    np.testing.assert_allclose(f.slot(3), [1.0, -1.0, 2.5])


def test_consistent_cycle_is_accepted_and_conflicting_one_is_not() -> None:
    edges = [FormationEdge(2, 1, (2, 0, 2)), FormationEdge(3, 1, (-2, 0, 2)),
             FormationEdge(2, 3, (4, 0, 0)), FormationEdge(3, 2, (-4, 0, 0))]
    Formation(agents=(1, 2, 3), edges=tuple(edges))
    edges[2] = FormationEdge(2, 3, (4, 0, 0.5))
    with pytest.raises(ValueError, match="conflicting offsets"):
        Formation(agents=(1, 2, 3), edges=tuple(edges))


@pytest.mark.parametrize("agents, edges, message", [
    ((1, 2), ((2, 7, (1, 0, 0)),), "unknown agent 7"),
    ((1, 2, 3), ((2, 1, (1, 0, 0)), (2, 1, (1, 0, 0)), (3, 1, (0, 1, 0))), "duplicate edge 2->1"),
    ((1, 2, 3), ((2, 1, (1, 0, 0)),), r"\[3\] have no path"),
    ((1, 2, 3), ((2, 1, (1, 0, 0)), (3, 2, (1, 0, 0)), (2, 3, (-1, 0, 0)), (1, 2, (0, 0, 0))), "leader 1 runs P1"),
    ((1, 2, 2), ((2, 1, (1, 0, 0)),), "duplicate agent"),
    ((2, 3), ((3, 2, (1, 0, 0)),), "leader 1 is not among"),
    ((1, 300), (), "not a MAVLink sysid"),
])
def test_invalid_formations_are_rejected(agents, edges, message) -> None:
    with pytest.raises(ValueError, match=message):
        Formation(agents=agents, edges=tuple(FormationEdge(*e) for e in edges))


def test_follower_ring_without_the_leader_is_disconnected() -> None:
    with pytest.raises(ValueError, match="no path"):
        Formation(agents=(1, 2, 3), edges=(FormationEdge(2, 3, (1, 0, 0)), FormationEdge(3, 2, (-1, 0, 0))))


@pytest.mark.parametrize("offset", [(math.nan, 0, 0), (0, math.inf, 0), (1, 2)])
def test_bad_offsets_are_rejected(offset) -> None:
    with pytest.raises(ValueError, match="offset d_21"):
        FormationEdge(2, 1, offset)


def test_self_loop_is_rejected() -> None:
    with pytest.raises(ValueError, match="self-loop"):
        FormationEdge(2, 2, (0, 0, 1))


def test_with_offsets_replaces_one_followers_edges_and_validates() -> None:
    f = paper_formation()
    g = f.with_offsets(2, {1: (3.0, 0.0, 1.0)})
    np.testing.assert_array_equal(g.slot(2), [3.0, 0.0, 1.0])
    np.testing.assert_array_equal(f.slot(2), [2.0, 0.0, 2.0])  # the original is untouched
    with pytest.raises(ValueError, match="unknown agent 9"):
        f.with_offsets(2, {9: (0, 0, 1)})
    with pytest.raises(ValueError, match="not a follower"):
        f.with_offsets(1, {2: (0, 0, 1)})


def test_v_formation_has_follower_follower_edges_and_consistent_slots() -> None:
    f = v_formation(10)
    assert f.followers == tuple(range(2, 12))
    ff_edges = [e for e in f.edges if e.neighbour != f.leader]
    assert len(ff_edges) > len(f.followers) - 2  # chains plus cross links
    for e in f.edges:
        np.testing.assert_allclose(f.slot(e.follower), f.slot(e.neighbour) + e.offset, atol=1e-12)
    # Every follower is above the leader (z >= 0 is feasible from the ground).
    assert all(f.slot(i)[2] > 0.0 for i in f.followers)
    # Every follower links to the leader or to a follower nearer the leader.
    for i in f.followers:
        assert any(np.linalg.norm(f.slot(j)) < np.linalg.norm(f.slot(i)) for j in f.neighbours(i))
    with pytest.raises(ValueError, match="n_followers"):
        v_formation(0)


def test_formation_from_slots_checks_its_links() -> None:
    with pytest.raises(ValueError, match="unknown agent 4"):
        formation_from_slots({1: (0, 0, 0), 2: (1, 0, 1)}, [(2, 1), (4, 1)])
    with pytest.raises(ValueError, match="leader's slot must be zero"):
        formation_from_slots({1: (0, 0, 1), 2: (1, 0, 1)}, [(2, 1)])
