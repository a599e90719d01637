"""A reference the leader's vehicle cannot follow is refused when its scenario file is read:
one line naming the file and the [reference] entry, and nothing is started."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from gcs.control.envelope import FlightEnvelope, catch_up_time_s, reference_problem
from gcs.control.references import LineReference, SpiralReference, WaypointReference
from sitl.scenarios import builtin_scenario, check_reference_flyable, load_scenario
from vehicles.params import PAPER_QUAD

BASE = """
name = "mine"
duration_s = 30.0
[reference]
{reference}
[[vehicle]]
sysid = 1
position = [{x}, 0.0, 0.0]
[[vehicle]]
sysid = 2
position = [5.0, 0.0, 0.0]
[[edge]]
follower = 2
neighbour = 1
offset = [1.0, 0.0, 2.0]
"""


def _file(tmp_path, reference: str, x: float = 6.0):
    path = tmp_path / "mine.toml"
    path.write_text(BASE.format(reference=reference, x=x))
    return path


def test_the_envelope_comes_from_the_vehicle():
    env = FlightEnvelope.of(PAPER_QUAD)
    assert env.thrust_max_n == pytest.approx(0.9 * 4 * PAPER_QUAD.b_thrust * 600.0 ** 2)
    # Hover takes 86 % of the rotors' thrust: little is left to climb with.
    assert env.up_accel_max_m_s2 == pytest.approx(env.thrust_max_n / 1.4 - 9.8)
    assert 0.3 < env.up_accel_max_m_s2 < 0.5
    # Level flight: the thrust binds before the 25 deg tilt does.
    assert env.horizontal_accel_max_m_s2 < 9.8 * math.tan(math.radians(25.0))
    thrust, tilt = env.thrust_tilt(np.array([[0.0, 0.0, 0.0], [9.8, 0.0, 0.0]]), np.zeros((2, 3)))
    np.testing.assert_allclose(thrust, [1.4 * 9.8, 1.4 * 9.8 * math.sqrt(2.0)])
    np.testing.assert_allclose(tilt, [0.0, math.pi / 4])


@pytest.mark.parametrize("offset, speed", [(2.0, 0.0), (0.0, 0.35), (-3.0, 1.0), (10.0, -2.0)])
def test_catch_up_time_is_the_bang_bang_time(offset, speed):
    """Simulate the two arcs (full acceleration towards, then braking) and land on (0, 0)."""
    a = 1.5
    t = catch_up_time_s(offset, speed, a)
    e, de = (offset, speed) if offset > 0 or (offset == 0 and speed >= 0) else (-offset, -speed)
    t1 = (de + math.sqrt(0.5 * de * de + a * e)) / a
    e1, de1 = e + de * t1 - 0.5 * a * t1 * t1, de - a * t1
    t2 = t - t1
    assert e1 + de1 * t2 + 0.5 * a * t2 * t2 == pytest.approx(0.0, abs=1e-9)
    assert de1 + a * t2 == pytest.approx(0.0, abs=1e-9)
    assert catch_up_time_s(0.0, 0.0, a) == 0.0


def test_the_builtins_and_a_gentle_file_are_flyable(tmp_path):
    for name in ("line", "spiral"):
        check_reference_flyable(builtin_scenario(name), name)
    assert load_scenario(_file(tmp_path, 'kind = "spiral"\nradius_m = 6.0')).reference.radius_m == 6.0
    assert reference_problem(WaypointReference((0.0, 8.0, 16.0), ((0, 0, 1), (4, 0, 2), (4, 4, 2))),
                             (0.0, 0.0, 0.0), 20.0, PAPER_QUAD) is None


@pytest.mark.parametrize("reference, x, message", [
    ('kind = "spiral"\nradius_m = 6.0\nangular_rate_rad_s = 0.8', 6.0, "N of thrust"),  # 3.8 m/s^2 around
    ('kind = "waypoints"\ntimes_s = [0.0, 2.0, 4.0]\n'
     'points_enu_m = [[0.0, 0.0, 1.0], [4.0, 0.0, 1.0], [0.0, 0.0, 1.0]]', 0.0, "N of thrust"),  # 2 m/s reversal
    ('kind = "line"\nvelocity_enu_m_s = [30.0, 0.0, 0.0]', 0.0, "catching up from rest"),  # too fast
    ('kind = "hover"\np_enu_m = [0.0, 0.0, 400.0]', 0.0, "catching up from rest"),  # 400 m up
])
def test_an_unflyable_reference_is_refused_in_one_line(tmp_path, reference, x, message):
    path = _file(tmp_path, reference, x)
    with pytest.raises(ValueError) as err:
        load_scenario(path)
    text = str(err.value)
    assert "\n" not in text and str(path) in text and "[reference]" in text and message in text


def test_simulate_refuses_it_and_starts_nothing(tmp_path):
    path = _file(tmp_path, 'kind = "spiral"\nradius_m = 6.0\nangular_rate_rad_s = 0.8')
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "mavswarm", "simulate", "--scenario", str(path),
                           "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "cannot be followed" in proc.stderr and str(path) in proc.stderr
    assert not out.exists()


def test_with_thrust_to_spare_the_tilt_limit_is_what_refuses():
    strong = PAPER_QUAD.with_changes(omega_max_rad_s=1200.0)  # a hypothetical vehicle
    fast_turn = SpiralReference(radius_m=3.0, angular_rate_rad_s=1.5)  # 6.75 m/s^2 around
    assert "tilt" in reference_problem(fast_turn, (3.0, 0.0, 0.0), 30.0, strong)
    assert "thrust" in reference_problem(fast_turn, (3.0, 0.0, 0.0), 30.0, PAPER_QUAD)
    assert reference_problem(LineReference(), (2.0, 0.0, 0.0), 30.0, PAPER_QUAD) is None
