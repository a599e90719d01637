"""Whole scenario files: clear errors for bad ones."""

import pytest

from sitl.scenarios import builtin_scenario, load_scenario, resolve_scenario

GOOD = """
[reference]
kind = "line"
velocity_enu_m_s = [0.1, 0.0, 0.1]
[[vehicle]]
sysid = 1
position = [0.0, 0.0, 0.0]
[[vehicle]]
sysid = 2
position = [1.0, 0.0, 0.0]
[[edge]]
follower = 2
neighbour = 1
offset = [1.0, 0.0, 1.0]
"""


def write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def test_good_file_loads(tmp_path):
    sc = load_scenario(write(tmp_path, GOOD))
    assert sc.name == "s" and sc.leader == 1 and sc.reference.velocity_enu_m_s == (0.1, 0.0, 0.1)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace('kind = "line"', 'kind = "circle"'), "unknown reference kind"),
    (lambda t: t.replace("velocity_enu_m_s", "speed"), "has no field"),
    (lambda t: t.replace("neighbour = 1", "neighbour = 7"), "unknown agent"),
    (lambda t: t.replace("[reference]\nkind = \"line\"\nvelocity_enu_m_s = [0.1, 0.0, 0.1]\n", ""), "needs a [reference]"),
    (lambda t: t.replace("offset = [1.0, 0.0, 1.0]", "offset = [1.0, 0.0]"), "edge #1"),
    (lambda t: t + "\n[[edge]]\nfollower = 2\nneighbour = 1\noffset = [0.0, 0.0, 1.0]\n", "duplicate edge"),
    (lambda t: t.replace("sysid = 2\nposition = [1.0, 0.0, 0.0]", "sysid = 2\nposition = [1.0, 0.0, -1.0]"), "below the ground"),
    (lambda t: "wind = 3\n" + t, "unknown top-level key"),
])
def test_bad_files_name_the_problem(tmp_path, edit, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_scenario(write(tmp_path, edit(GOOD)))


def test_builtins_and_the_big_swarm():
    assert resolve_scenario("line").formation.slot(3).tolist() == [-2.0, 0.0, 2.0]
    big = builtin_scenario("spiral").with_followers(10)
    assert len(big.starts) == 11 and len(big.formation.followers) == 10
    assert any(e.neighbour != 1 for e in big.formation.edges)  # follower-follower edges
    with pytest.raises(ValueError, match="unknown scenario"):
        resolve_scenario("circle")


def test_slots_closer_than_d_safe_are_refused_with_the_file_and_agents(tmp_path):
    two = GOOD + "[[vehicle]]\nsysid = 3\nposition = [3.0, 0.0, 0.0]\n" \
                 "[[edge]]\nfollower = 3\nneighbour = 1\noffset = [1.5, 0.0, 1.0]\n"
    path = write(tmp_path, two)
    with pytest.raises(ValueError, match=r"s\.toml: the slots of agents 2 and 3 are 0\.50 m apart.*d_safe = 0\.90 m"):
        load_scenario(path)
    assert load_scenario(write(tmp_path, "d_safe_m = 0.4\n" + two)).d_safe_m == 0.4  # unless asked for
    with pytest.raises(ValueError, match="d_safe_m must be a number > 0"):
        load_scenario(write(tmp_path, "d_safe_m = -1.0\n" + GOOD))
    with pytest.raises(ValueError, match="the slots of agents 1 and 2"):  # the leader's slot counts too
        load_scenario(write(tmp_path, GOOD.replace("offset = [1.0, 0.0, 1.0]", "offset = [0.3, 0.0, 0.3]")))


def test_swap_puts_each_follower_in_the_others_slot():
    sc = builtin_scenario("swap")
    for i, j in ((2, 3), (3, 2)):
        start = sc.start_of(i).p_enu_m
        assert list(start) == (sc.start_of(1).p_enu_m + sc.formation.slot(j)).tolist()
