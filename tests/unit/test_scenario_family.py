"""A user's own scenarios: every reference kind from every kind of start flies without a P1
fallback (the offline runner, real solvers, scenario files written and read as a user would).

The family is kinds x starts: on the ground or in the air, at the reference's start or
10 m away (and, in the air, above it), one follower behind the leader. 8 s each keeps the
whole family to tens of seconds; the transients that used to fail are in the first seconds.
The README's own scenario-file example is flown to its end.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from gcs.control.references import (
    FigureEightReference,
    HoverReference,
    LineReference,
    Reference,
    SpiralReference,
    WaypointReference,
)
from gcs.runlog import read_run_log
from sitl.offline import OfflineConfig, simulate_to_dir
from sitl.scenarios import load_scenario

README = Path(__file__).resolve().parents[2] / "README.md"

# kind -> (TOML lines of its [reference] table, the same reference as an object)
KINDS: dict[str, tuple[str, Reference]] = {
    "line": ('kind = "line"', LineReference()),
    "spiral": ('kind = "spiral"', SpiralReference()),
    "hover": ('kind = "hover"\np_enu_m = [0.0, 0.0, 2.0]', HoverReference((0.0, 0.0, 2.0))),
    "figure8": ('kind = "figure8"', FigureEightReference()),
    "waypoints": ('kind = "waypoints"\ntimes_s = [0.0, 8.0, 16.0]\n'
                  'points_enu_m = [[0.0, 0.0, 1.0], [4.0, 0.0, 2.0], [4.0, 4.0, 2.0]]',
                  WaypointReference((0.0, 8.0, 16.0), ((0.0, 0.0, 1.0), (4.0, 0.0, 2.0), (4.0, 4.0, 2.0)))),
}
# start -> (horizontal offset from the reference's start, height; None: 2 m or the reference's)
STARTS = {
    "ground-at": ((0.0, 0.0), 0.0),
    "ground-10m": ((10.0, 0.0), 0.0),
    "air-at": ((0.0, 0.0), None),
    "air-10m": ((-6.0, 8.0), 5.0),
}
DURATION_S = 8.0


def _scenario_toml(kind: str, start: str) -> str:
    table, ref = KINDS[kind]
    (dx, dy), z = STARTS[start]
    r0 = ref.sample(0.0).p_enu_m
    p = (float(r0[0]) + dx, float(r0[1]) + dy, max(float(r0[2]), 2.0) if z is None else z)
    return (f'name = "{kind}-{start}"\nduration_s = {DURATION_S}\n[reference]\n{table}\n'
            f"[[vehicle]]\nsysid = 1\nposition = [{p[0]}, {p[1]}, {p[2]}]\n"
            f"[[vehicle]]\nsysid = 2\nposition = [{p[0] - 1.5}, {p[1]}, {p[2]}]\n"
            "[[edge]]\nfollower = 2\nneighbour = 1\noffset = [1.0, 0.0, 2.0]\n")


@pytest.mark.parametrize("start", list(STARTS))
@pytest.mark.parametrize("kind", list(KINDS))
def test_every_kind_from_every_start_flies_without_fallbacks(tmp_path, kind, start):
    path = tmp_path / "s.toml"
    path.write_text(_scenario_toml(kind, start))
    m = simulate_to_dir(OfflineConfig(load_scenario(path)), tmp_path / "out", figures=False)
    assert m["fallbacks"] == 0 and m["constraint_violations"] == 0
    lead = read_run_log(tmp_path / "out" / "run.csv").vehicles[1]
    assert set(lead["status"]) == {"SOLVED"}
    assert m["leader"]["rotor_min_rad_s"] >= 0.0 and m["leader"]["rotor_max_rad_s"] <= 600.0
    assert lead["z_m"].min() >= -0.01
    # A sane transient: P1 limits the predicted tilt (25 deg); between samples it may exceed it a little.
    assert np.degrees(np.hypot(lead["roll_rad"], lead["pitch_rad"])).max() < 40.0
    assert m["leader"]["tracking_error_final_m"] < 0.1, m["leader"]


def test_the_readme_scenario_file_flies_and_forms(tmp_path):
    """The example in README.md ("Scenario files"), verbatim: it used to end in 36 HOVER fallbacks."""
    block = re.search(r"### Scenario files.*?```toml\n(.*?)```", README.read_text(), re.S)
    assert block is not None, "README lost its scenario-file example"
    path = tmp_path / "readme.toml"
    path.write_text(block.group(1))
    m = simulate_to_dir(OfflineConfig(load_scenario(path)), tmp_path / "out", figures=False)
    assert m["fallbacks"] == 0 and m["constraint_violations"] == 0
    assert m["leader"]["time_to_track_s"] is not None
    for f in m["followers"]:
        assert f["time_to_formation_s"] is not None, f
