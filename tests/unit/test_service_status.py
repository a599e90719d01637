"""The service's status as built from its phase and formation (gcs.service.status)."""

from __future__ import annotations

import pytest

from gcs.control.formation import paper_formation, v_formation
from gcs.control.info import InfoPattern
from gcs.control.info import InfoPattern as WireInfo
from gcs.links.wire import decode
from gcs.links.wire.status import ServicePhase, encode_service_status
from gcs.service.commands import Phase
from gcs.service.status import build_status, same_status


@pytest.mark.parametrize("phase", list(Phase))
def test_every_phase_has_a_wire_value(phase):
    st = build_status(phase, InfoPattern.FULL, 1.0, "line", paper_formation())
    assert st.phase is ServicePhase[phase.name]


def test_formation_slots_and_every_edge():
    f = v_formation(3)
    st = build_status(Phase.RUNNING, InfoPattern.LIMITED, 2.0, "spiral", f, t_sim_s=4.2)
    assert st.info is WireInfo.LIMITED and st.speedup == 2.0 and st.scenario == "spiral"
    assert st.leader == f.leader and st.followers == f.followers
    assert set(st.edges) == {(e.follower, e.neighbour) for e in f.edges}
    assert any(n != f.leader for _, n in st.edges)  # the V has follower-follower edges
    for i in f.followers:
        assert st.slot(i) == pytest.approx(tuple(f.slot(i)))
    back = decode(encode_service_status(st))
    assert same_status(back, st) and back.t_sim_s == 4.2


def test_changes_are_seen_and_long_names_cut():
    f = paper_formation()
    a = build_status(Phase.IDLE, InfoPattern.FULL, 1.0, "x" * 80, f)
    assert a.scenario == "x" * 64
    assert same_status(a, build_status(Phase.IDLE, InfoPattern.FULL, 1.0, "x" * 80, f, t_sim_s=9.0))
    moved = f.with_offsets(f.followers[0], {f.leader: (3.0, 0.0, 2.0)})
    assert not same_status(a, build_status(Phase.IDLE, InfoPattern.FULL, 1.0, "x" * 80, moved))
    assert not same_status(a, build_status(Phase.ARMED, InfoPattern.FULL, 1.0, "x" * 80, f))
    assert not same_status(a, None) and same_status(None, None)
