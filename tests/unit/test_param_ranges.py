"""Every vehicle parameter has a documented range, enforced on every write."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from vehicles.autopilot_config import AutopilotConfig
from vehicles.param_table import RANGES, RUNTIME_WRITABLE, ParamTable
from vehicles.params import PAPER_QUAD

DOC = Path(__file__).resolve().parents[2] / "docs" / "mavlink.md"


def table() -> ParamTable:
    return ParamTable(PAPER_QUAD, AutopilotConfig())


def test_every_parameter_has_a_range_holding_its_default():
    t = table()
    assert set(RANGES) == set(t.names)
    for name in t.names:
        lo, hi = RANGES[name]
        assert lo <= t.value(name) <= hi, name


@pytest.mark.parametrize("name", sorted(RANGES))
def test_out_of_range_writes_are_refused_with_the_range_and_change_nothing(name):
    t = table()
    lo, hi = RANGES[name]
    for bad in (hi * 10 + 1, lo - 1, float("nan"), float("inf")):
        before = (t.quad, t.config, t.speedup)
        with pytest.raises(ValueError, match=name):
            t.set(name, bad, running=False)
        assert (t.quad, t.config, t.speedup) == before
    if name in RUNTIME_WRITABLE:
        with pytest.raises(ValueError, match=rf"\[{lo:g}, {hi:g}\]"):
            t.set(name, hi * 2 + 1, running=True)


def test_the_attack_values_of_issue_10_are_refused():
    t = table()
    for name, value in (("COM_OF_LOSS_T", 100.0), ("COM_DL_LOSS_T", 1000.0), ("SIM_SPEEDUP", 500.0)):
        with pytest.raises(ValueError, match="must be in"):
            t.set(name, value, running=True)
    with pytest.raises(ValueError, match="COM_OF_LOSS_T"):
        t.apply_assignments(["COM_OF_LOSS_T=100"])


def section(title: str) -> str:
    text = DOC.read_text()
    return text[text.index(f"## {title}\n"):].split("\n## ", 1)[0]


def test_docs_table_lists_every_range():
    rows = dict(re.findall(r"^\| `([A-Z0-9_]+)` \| ([^|]+) \|", section("Parameters"), flags=re.M))
    assert set(rows) == set(RANGES), sorted(set(rows) ^ set(RANGES))
    for name, (lo, hi) in RANGES.items():
        assert rows[name].strip() == f"{lo:g} .. {hi:g}", name


def test_docs_list_every_counter():
    from vehicles.mavlink_out import COUNTERS

    assert re.findall(r"^\| `([A-Z_]+)` \|", section("Counters"), flags=re.M) == list(COUNTERS)
