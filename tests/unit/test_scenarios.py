"""Scenario starts: the paper's examples, the grid, and TOML files with clear errors."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from sitl.scenarios import ScenarioName, VehicleStart, grid_starts, load_starts_toml, resolve_starts, scenario_starts


def test_example_one_line_starts():
    starts = scenario_starts(ScenarioName.LINE)
    assert [(s.sysid, s.p_enu_m) for s in starts] == [
        (1, (2.0, 0.0, 0.0)), (2, (1.0, 0.0, 0.0)), (3, (3.0, 0.0, 0.0))]


def test_example_two_spiral_starts():
    starts = scenario_starts(ScenarioName.SPIRAL)
    assert [(s.sysid, s.p_enu_m) for s in starts] == [
        (1, (4.0, 0.0, 0.0)), (2, (3.0, 0.0, 0.0)), (3, (4.5, 0.0, 0.0))]
    assert all(s.yaw_rad == 0.0 for s in starts)


@pytest.mark.parametrize("kwargs, match", [
    (dict(sysid=0, p_enu_m=(0, 0, 0)), "sysid"),
    (dict(sysid=251, p_enu_m=(0, 0, 0)), "sysid"),
    (dict(sysid=True, p_enu_m=(0, 0, 0)), "sysid"),
    (dict(sysid=1, p_enu_m=(0, 0)), "3 finite"),
    (dict(sysid=1, p_enu_m=(0, math.nan, 0)), "3 finite"),
    (dict(sysid=1, p_enu_m=(0, 0, -0.5)), "below the ground"),
    (dict(sysid=1, p_enu_m=(0, 0, 0), yaw_rad=math.inf), "yaw_rad"),
])
def test_vehicle_start_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VehicleStart(**kwargs)


def test_grid_is_square_distinct_and_on_the_ground():
    starts = grid_starts(10, 2.0)
    assert [s.sysid for s in starts] == list(range(1, 11))
    assert len({s.p_enu_m for s in starts}) == 10
    assert all(s.p_enu_m[2] == 0.0 for s in starts)
    assert starts[3].p_enu_m == (6.0, 0.0, 0.0) and starts[4].p_enu_m == (0.0, 2.0, 0.0)
    with pytest.raises(ValueError, match="spacing"):
        grid_starts(3, 0.0)
    with pytest.raises(ValueError, match="number of vehicles"):
        grid_starts(0, 1.0)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "starts.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_toml_file_loads_sorted_with_yaw(tmp_path):
    path = _write(tmp_path, """
[[vehicle]]
sysid = 2
position = [1.0, -2.0, 0.5]
yaw_deg = 90

[[vehicle]]
sysid = 1
position = [0, 0, 0]
""")
    starts = load_starts_toml(path)
    assert [s.sysid for s in starts] == [1, 2]
    assert starts[1].p_enu_m == (1.0, -2.0, 0.5)
    assert starts[1].yaw_rad == pytest.approx(math.pi / 2)
    assert starts[0].yaw_rad == 0.0


@pytest.mark.parametrize("text, match", [
    ("[[vehicle]\nsysid = 1", "not valid TOML"),
    ("title = 'x'\n", "unknown top-level"),
    ("", "no vehicles"),
    ("[[vehicle]]\nposition = [0, 0, 0]\n", "missing key 'sysid'"),
    ("[[vehicle]]\nsysid = 1\n", "missing key 'position'"),
    ("[[vehicle]]\nsysid = 1\nposition = [0, 0]\n", "position must be"),
    ("[[vehicle]]\nsysid = 1\nposition = [0, 'a', 0]\n", "position must be"),
    ("[[vehicle]]\nsysid = '1'\nposition = [0, 0, 0]\n", "sysid must be an integer"),
    ("[[vehicle]]\nsysid = 300\nposition = [0, 0, 0]\n", "vehicle #1: sysid must be"),
    ("[[vehicle]]\nsysid = 1\nposition = [0, 0, -1]\n", "below the ground"),
    ("[[vehicle]]\nsysid = 1\nposition = [0, 0, 0]\nyaw = 3\n", "unknown key"),
    ("[[vehicle]]\nsysid = 1\nposition = [0, 0, 0]\nyaw_deg = 'north'\n", "yaw_deg"),
    ("[[vehicle]]\nsysid = 1\nposition = [0, 0, 0]\n[[vehicle]]\nsysid = 1\nposition = [1, 0, 0]\n",
     "vehicle #2 repeats sysid 1"),
])
def test_bad_toml_files_give_clear_errors(tmp_path, text, match):
    path = _write(tmp_path, text)
    with pytest.raises(ValueError, match=match) as info:
        load_starts_toml(path)
    assert str(path) in str(info.value)


def test_missing_file_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="cannot read starts file"):
        load_starts_toml(tmp_path / "nope.toml")


def test_resolve_starts_by_name_file_and_grid(tmp_path):
    assert resolve_starts("line", None, 2.0) == scenario_starts(ScenarioName.LINE)
    assert resolve_starts("spiral", 3, 2.0) == scenario_starts(ScenarioName.SPIRAL)
    assert len(resolve_starts(None, None, 2.0)) == 3
    assert len(resolve_starts(None, 7, 1.5)) == 7
    path = _write(tmp_path, "[[vehicle]]\nsysid = 4\nposition = [0, 0, 0]\n")
    assert [s.sysid for s in resolve_starts(str(path), None, 2.0)] == [4]
    with pytest.raises(ValueError, match="defines 3 vehicles, but --vehicles 5"):
        resolve_starts("line", 5, 2.0)
    with pytest.raises(ValueError, match="unknown scenario 'circle'"):
        resolve_starts("circle", None, 2.0)
