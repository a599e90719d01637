"""Big formations: every shape, any N up to every free system id, a graph of bounded depth."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from gcs.control.shapes import MAX_FOLLOWERS, FormationShape, depth_bound, graph_depth, shaped_formation
from sitl.scenarios import DEFAULT_D_SAFE_M, builtin_scenario, check_slot_separation


@pytest.mark.parametrize("shape", list(FormationShape))
@pytest.mark.parametrize("n", [1, 2, 3, 7, 10, 24, 99, 150, MAX_FOLLOWERS])
def test_shape_depth_is_bounded_and_slots_keep_their_separation(shape: FormationShape, n: int) -> None:
    f = shaped_formation(shape, n)
    assert f.followers == tuple(range(2, n + 2))
    assert graph_depth(f) <= depth_bound(n) <= math.ceil(math.sqrt(n)) + 2
    check_slot_separation(f, DEFAULT_D_SAFE_M)
    assert all(s[2] == 2.0 for a, s in f.slots().items() if a != f.leader)  # all above the leader


def test_v_keeps_its_rank_to_rank_chain_while_short() -> None:
    f = shaped_formation(FormationShape.V, 10)
    assert f.neighbours(2) == (1,) and f.neighbours(4) == (2,) and f.neighbours(11) == (9,)
    long_v = shaped_formation(FormationShape.V, 99)
    assert graph_depth(long_v) == 10 and long_v.neighbours(12) == (2,)  # rank 6 of the east arm -> rank 1


def test_ring_has_spokes_to_the_leader() -> None:
    f = shaped_formation(FormationShape.RING, 99)
    spokes = [a for a in f.followers if f.neighbours(a) == (f.leader,)]
    assert len(spokes) == 10
    radius = {round(float(math.hypot(*f.slot(a)[:2])), 6) for a in f.followers}
    assert len(radius) == 1 and radius.pop() >= 99 * 2.0 / (2 * math.pi) - 1e-6


@pytest.mark.parametrize("n", [0, MAX_FOLLOWERS + 1, 300])
def test_followers_beyond_the_free_system_ids_are_refused(n: int) -> None:
    with pytest.raises(ValueError, match="free for followers"):
        builtin_scenario("line").with_followers(n, shape=FormationShape.GRID)


@pytest.mark.parametrize("argv, says", [
    (["demo", "--headless", "--followers", "250"], "only system ids 2..250 are free for followers"),
    (["formation", "--followers", "300"], "only system ids 2..250 are free for followers"),
    (["simulate", "--followers", "250", "--out", "unused"], "only system ids 2..250 are free for followers"),
    (["demo", "--headless", "--followers", "10", "--base-port", "65530"], "outside 1024..65535"),
    (["formation", "--base-port", "65534"], "outside 1024..65535"),
])
def test_bad_swarm_size_or_port_is_one_line_and_starts_nothing(argv: list[str], says: str, tmp_path) -> None:
    r = subprocess.run([sys.executable, "-m", "mavswarm", *argv], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], r.stderr
    assert not (tmp_path / "unused").exists()
