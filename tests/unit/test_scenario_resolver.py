"""SET_SCENARIO's lookup (mavswarm.formation.scenario_resolver): built-in names and the
scenario the service started with; never another file a command names."""

from __future__ import annotations

import argparse

import pytest

from mavswarm.formation import scenario_resolver

TWO = """name = "two-above"
duration_s = 20.0
[reference]
kind = "hover"
[[vehicle]]
sysid = 1
position = [0.0, 0.0, 0.0]
[[vehicle]]
sysid = 2
position = [1.0, 0.0, 0.0]
[[edge]]
follower = 2
neighbour = 1
offset = [1.0, 0.0, 2.0]
"""


def args(scenario: str, **kw) -> argparse.Namespace:
    return argparse.Namespace(scenario=scenario, followers=kw.get("followers"), duration=kw.get("duration"))


def test_builtin_names_resolve_with_the_services_followers_and_duration():
    resolve = scenario_resolver(args("line", followers=4, duration=12.0))
    sc = resolve("spiral")
    assert sc.name.startswith("spiral") and len(sc.formation.followers) == 4 and sc.duration_s == 12.0


def test_the_started_file_resolves_by_its_name_and_no_other_file_does(tmp_path, monkeypatch):
    f = tmp_path / "two.toml"
    f.write_text(TWO)
    resolve = scenario_resolver(args(str(f)))
    assert resolve("two-above").formation.followers == (2,)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "other").write_text(TWO)  # a file in the service's directory, named like a scenario
    for name in ("other", "two", "nosuch"):
        with pytest.raises(ValueError, match="unknown scenario"):
            resolve(name)
