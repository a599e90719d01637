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

from gcs.control.follower_mpc import FollowerFormulation, FollowerMpcConfig, SeparationConfig
from gcs.control.info import InfoPattern
from gcs.runlog import read_run_log
from sitl.offline import OfflineConfig, run_offline, simulate_to_dir
from sitl.scenarios import builtin_scenario, load_scenario
from sitl.vehicle_models import FollowerModel


@pytest.mark.parametrize("info", [InfoPattern.FULL, InfoPattern.LIMITED])
def test_example_one_forms_and_tracks(tmp_path, info):
    m = simulate_to_dir(OfflineConfig(builtin_scenario("line"), info, duration_s=18.0), tmp_path, figures=False)
    assert m["leader"]["tracking_error_final_m"] < 0.01
    assert m["leader"]["time_to_track_s"] is not None and m["leader"]["time_to_track_s"] < 4.0
    for f in m["followers"]:
        assert f["formation_error_final_m"] < 0.05, f
        assert f["time_to_formation_s"] is not None and f["time_to_formation_s"] < 14.0
        assert f["rotor_min_rad_s"] >= 0.0 and f["rotor_max_rad_s"] <= 600.0
    assert m["constraint_violations"] == 0 and m["fallbacks"] == 0
    assert m["leader"]["rotor_min_rad_s"] >= 0.0 and m["leader"]["rotor_max_rad_s"] <= 600.0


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


@pytest.mark.parametrize("fmt, magic", [("svg", b"<?xml"), ("pdf", b"%PDF"), ("png", b"\x89PNG")])
def test_figures_in_every_format_at_print_resolution(tmp_path, fmt, magic):
    from sitl.figures import PRINT_DPI, draw_all

    run = run_offline(OfflineConfig(builtin_scenario("line"), duration_s=1.0), tmp_path / "run.csv")
    paths = draw_all(read_run_log(run.log_path), tmp_path / "figures", fmt=fmt)
    assert paths and all(p.suffix == f".{fmt}" and p.read_bytes().startswith(magic) for p in paths)
    if fmt == "png":
        import matplotlib.image as mpimg
        h, w = mpimg.imread(paths[0]).shape[:2]
        assert (w, h) == (7 * PRINT_DPI, 6 * PRINT_DPI)  # trajectories_3d: 7 x 6 in
    with pytest.raises(ValueError, match="figure format"):
        draw_all(read_run_log(run.log_path), tmp_path / "x", fmt="gif")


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


# --- issue 12: formation speed, the ideal follower, collision avoidance ------------------------
@pytest.mark.parametrize("name, info, duration_s, within_s", [
    ("line", InfoPattern.FULL, 12.0, 6.5), ("line", InfoPattern.LIMITED, 12.0, 7.3),
    ("spiral", InfoPattern.FULL, 16.0, 8.5), ("spiral", InfoPattern.LIMITED, 16.0, 8.7),
])
def test_the_lag_aware_followers_form_within_the_reference_times(tmp_path, name, info, duration_s, within_s):
    m = simulate_to_dir(OfflineConfig(builtin_scenario(name), info, duration_s=duration_s), tmp_path, figures=False)
    assert m["follower_formulation"] == "lag-aware" and m["avoidance"] is True
    for f in m["followers"]:
        assert f["time_to_formation_s"] is not None and f["time_to_formation_s"] <= within_s, f
        assert f["rotor_min_rad_s"] >= 0.0 and f["rotor_max_rad_s"] <= 600.0
    assert m["constraint_violations"] == 0 and m["fallbacks"] == 0


def _rebounds(error_m: np.ndarray, above_m: float = 0.1) -> int:
    """How often the error rises again to a local maximum above ``above_m`` (ringing)."""
    e = error_m[int(np.argmax(error_m < 1.0)):]  # from the first approach on
    peaks = (e[1:-1] > e[:-2]) & (e[1:-1] >= e[2:]) & (e[1:-1] > above_m)
    return int(np.count_nonzero(peaks))


def test_the_paper_formulation_rings_where_the_lag_aware_one_does_not(tmp_path):
    """Example One, P2, follower 3: the double integrator's plan rings against the attitude lag."""
    sc = builtin_scenario("line")
    runs = {}
    for form in FollowerFormulation:
        cfg = OfflineConfig(sc, InfoPattern.FULL, duration_s=14.0,
                            follower=FollowerMpcConfig(formulation=form, separation=SeparationConfig(enabled=False)))
        runs[form] = read_run_log(run_offline(cfg, tmp_path / f"{form.value}.csv").log_path).vehicles[3]
    rel = {f: c["x_m"] - c["target_x_m"] for f, c in runs.items()}  # the slot's x error
    overshoot = {f: float(-r.min()) for f, r in rel.items()}
    assert overshoot[FollowerFormulation.PAPER] > 0.9 and overshoot[FollowerFormulation.LAG_AWARE] < 0.6
    assert _rebounds(runs[FollowerFormulation.PAPER]["error_m"]) >= 3
    assert _rebounds(runs[FollowerFormulation.LAG_AWARE]["error_m"]) <= 1


def test_the_ideal_follower_model_forms_like_the_paper(tmp_path):
    cfg = OfflineConfig(builtin_scenario("line"), InfoPattern.FULL, duration_s=10.0,
                        follower=FollowerMpcConfig(formulation=FollowerFormulation.PAPER),
                        follower_model=FollowerModel.IDEAL)
    m = simulate_to_dir(cfg, tmp_path, figures=False)
    assert m["follower_model"] == "ideal"
    for f in m["followers"]:
        assert f["time_to_formation_s"] is not None and f["time_to_formation_s"] <= 4.5, f
        assert f["rotor_min_rad_s"] >= 0.0 and 500.0 < f["rotor_max_rad_s"] <= 600.0
        assert f["lower_solve_ms"]["median"] is None  # no attitude loop runs
    assert m["constraint_violations"] == 0


@pytest.mark.parametrize("info", list(InfoPattern))
def test_swap_keeps_d_safe_with_avoidance_and_not_without(tmp_path, info):
    sc = builtin_scenario("swap")
    seps = {}
    for avoid in (True, False):
        cfg = OfflineConfig(sc, info, duration_s=10.0, follower=FollowerMpcConfig(
            separation=SeparationConfig(enabled=avoid)))
        m = simulate_to_dir(cfg, tmp_path / str(avoid), figures=False)
        seps[avoid] = m["min_separation_m"]
        assert m["min_separation_pair"] == [2, 3] and m["d_safe_m"] == pytest.approx(sc.d_safe_m)
        assert all(f["time_to_formation_s"] is not None for f in m["followers"])  # and they still get there
        assert m["constraint_violations"] == 0
    assert seps[True] >= sc.d_safe_m > seps[False], seps


TRACK_TOML = """
duration_s = 24.0
{reference}
[[vehicle]]
sysid = 1
position = [0.0, 0.0, 0.0]
[[vehicle]]
sysid = 2
position = [1.0, -1.0, 0.0]
[[vehicle]]
sysid = 3
position = [-1.0, -1.0, 0.0]
[[edge]]
follower = 2
neighbour = 1
offset = [2.0, 0.0, 2.0]
[[edge]]
follower = 3
neighbour = 1
offset = [-2.0, 0.0, 2.0]
"""


@pytest.mark.parametrize("reference", [
    '[reference]\nkind = "figure8"',
    '[reference]\nkind = "waypoints"\ntimes_s = [0.0, 6.0, 12.0, 18.0]\n'
    'points_enu_m = [[0.0, 0.0, 2.0], [4.0, 0.0, 3.0], [4.0, 4.0, 3.0], [0.0, 4.0, 2.0]]',
], ids=["figure8", "waypoints"])
def test_other_references_form_without_ringing(tmp_path, reference):
    """Formed early and never out of formation again (corners of the waypoints included)."""
    path = tmp_path / "s.toml"
    path.write_text(TRACK_TOML.format(reference=reference))
    m = simulate_to_dir(OfflineConfig(load_scenario(path), InfoPattern.FULL), tmp_path / "o", figures=False)
    for f in m["followers"]:
        assert f["time_to_formation_s"] is not None and f["time_to_formation_s"] <= 6.0, f
    assert m["constraint_violations"] == 0 and m["fallbacks"] == 0


def test_simulate_takes_the_follower_flags(tmp_path):
    out = tmp_path / "o"
    proc = subprocess.run([sys.executable, "-m", "mavswarm", "simulate", "--scenario", "swap", "--duration", "1.5",
                           "--follower-formulation", "paper", "--follower-qp", "osqp", "--no-avoidance",
                           "--follower-model", "ideal", "--out", str(out), "--no-figures", "--no-progress"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert (m["follower_formulation"], m["follower_qp"], m["avoidance"], m["follower_model"]) == \
        ("paper", "osqp", False, "ideal")
    assert {"min_separation_m", "min_separation_pair", "min_separation_t_s"} <= set(m)
