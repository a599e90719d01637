"""Closed loop: short golden runs of the paper's examples through the offline runner.

The full 30/40 s acceptance runs are in the closing notes (``mavswarm simulate``); here a
shorter horizon keeps the suite quick while still checking convergence, limits and
determinism with tolerances.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from gcs.control.follower_mpc import InfoPattern
from gcs.runlog import read_run_log
from sitl.offline import OfflineConfig, run_offline, simulate_to_dir
from sitl.scenarios import builtin_scenario, load_scenario


@pytest.mark.parametrize("info", [InfoPattern.FULL, InfoPattern.LIMITED])
def test_example_one_forms_and_tracks(tmp_path, info):
    m = simulate_to_dir(OfflineConfig(builtin_scenario("line"), info, duration_s=18.0), tmp_path, figures=False)
    assert m["leader"]["tracking_error_final_m"] < 0.01
    assert m["leader"]["time_to_track_s"] is not None and m["leader"]["time_to_track_s"] < 4.0
    for f in m["followers"]:
        assert f["formation_error_final_m"] < 0.05, f
        assert f["time_to_formation_s"] is not None and f["time_to_formation_s"] < 14.0
        assert 0.0 <= f["rotor_min_rad_s"] and f["rotor_max_rad_s"] <= 600.0
    assert m["constraint_violations"] == 0 and m["fallbacks"] == 0
    assert 0.0 <= m["leader"]["rotor_min_rad_s"] and m["leader"]["rotor_max_rad_s"] <= 600.0


def test_example_two_limited_forms_on_the_spiral(tmp_path):
    m = simulate_to_dir(OfflineConfig(builtin_scenario("spiral"), InfoPattern.LIMITED, duration_s=24.0),
                        tmp_path, figures=False)
    assert m["leader"]["tracking_error_final_m"] < 0.01
    for f in m["followers"]:
        assert f["formation_error_final_m"] < 0.05, f
    assert m["constraint_violations"] == 0


def test_p3_sends_fewer_bytes_than_p2(tmp_path):
    sc = builtin_scenario("line")
    full = simulate_to_dir(OfflineConfig(sc, InfoPattern.FULL, duration_s=1.5), tmp_path / "f", figures=False)
    lim = simulate_to_dir(OfflineConfig(sc, InfoPattern.LIMITED, duration_s=1.5), tmp_path / "l", figures=False)
    assert lim["neighbour_bytes_per_s"] < 0.5 * full["neighbour_bytes_per_s"]


def test_runs_are_deterministic(tmp_path):
    cfg = OfflineConfig(builtin_scenario("line"), InfoPattern.LIMITED, duration_s=3.0)
    a = read_run_log(run_offline(cfg, tmp_path / "a.csv").log_path)
    b = read_run_log(run_offline(cfg, tmp_path / "b.csv").log_path)
    for sysid in a.vehicles:
        for col in ("x_m", "y_m", "z_m", "omega1_rad_s", "error_m"):
            assert np.array_equal(a.vehicles[sysid][col], b.vehicles[sysid][col])


def test_nobody_goes_below_ground_and_followers_climb_first(tmp_path):
    run = run_offline(OfflineConfig(builtin_scenario("line"), duration_s=4.0), tmp_path / "r.csv")
    log = read_run_log(run.log_path)
    for cols in log.vehicles.values():
        assert cols["z_m"].min() >= -0.01
    assert log.vehicles[2]["z_m"][-1] > 1.0


SCENARIO_TOML = """
name = "two-above"
duration_s = 6.0
[reference]
kind = "hover"
p_enu_m = [0.0, 0.0, 2.0]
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


def test_mavswarm_simulate_cli_writes_metrics_log_and_figures(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SCENARIO_TOML)
    assert load_scenario(path).formation.slot(2).tolist() == [1.0, 0.0, 1.0]
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "mavswarm", "simulate", "--scenario", str(path),
                           "--info", "limited", "--out", str(out), "--no-progress"],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scenario"] == "two-above" and metrics["info"] == "limited"
    assert {"leader", "followers", "constraint_violations", "neighbour_bytes_per_s"} <= set(metrics)
    assert (out / "run.csv").stat().st_size > 0
    assert {"trajectories_3d.png", "leader_tracking_error.png", "solve_times.png", "rotors_1.png",
            "follower_2_relative.png"} <= {p.name for p in (out / "figures").iterdir()}


@pytest.mark.parametrize("argv, message", [
    (["--scenario", "nope"], "unknown scenario"),
    (["--info", "partial"], "invalid choice"),
    (["--duration", "-1"], "must be a finite number > 0"),
])
def test_simulate_rejects_bad_arguments_with_one_line(tmp_path, argv, message):
    proc = subprocess.run([sys.executable, "-m", "mavswarm", "simulate", "--out", str(tmp_path / "o"), *argv],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and message in proc.stderr
    assert not (tmp_path / "o").exists()
