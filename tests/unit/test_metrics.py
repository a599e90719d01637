"""metrics.json from a run log: the docs/metrics.md keys and meanings."""

import json
import math

import numpy as np
import pytest

from gcs.metrics import compute_metrics, min_separation, time_to_converge, write_metrics
from gcs.runlog import COLUMNS, RunLogWriter, read_run_log


def test_time_to_converge_is_the_last_crossing_below_threshold():
    t = np.arange(10.0)
    err = np.array([1.0, 0.5, 0.05, 0.2, 0.09, 0.08, 0.07, 0.06, 0.05, 0.01])
    assert time_to_converge(t, err) == 4.0
    assert time_to_converge(t, np.full(10, 0.01)) == 0.0
    assert time_to_converge(t, np.append(np.zeros(9), 0.2)) is None


def _row(t, sysid, role, err, omega=550.0, z=1.0):
    row = {c: 0.0 for c in COLUMNS}
    row.update(t_s=t, sysid=sysid, role=role, error_m=err, z_m=z, status="SOLVED", fallback="",
               omega1_rad_s=omega, omega2_rad_s=omega, omega3_rad_s=omega, omega4_rad_s=omega,
               omega_min_rad_s=omega, omega_max_rad_s=omega, solve_ms=1.0, lower_solve_ms=0.05,
               neighbour_bytes=100)
    return row


def test_metrics_from_a_written_log(tmp_path):
    path = tmp_path / "run.csv"
    with RunLogWriter(path) as log:
        for k in range(11):
            t = 0.3 * k
            log.write(_row(t, 1, "leader", 1.0 / (k + 1) ** 2))
            log.write(_row(t, 2, "follower", 1.0 / (k + 1), omega=610.0 if k == 3 else 550.0))
            log.flush_step()
    m = compute_metrics(read_run_log(path), scenario="line", info="full", duration_s=3.0)
    assert m["leader"]["time_to_track_s"] == pytest.approx(0.9)
    assert m["followers"][0]["sysid"] == 2
    assert m["followers"][0]["time_to_formation_s"] == pytest.approx(3.0)
    assert m["followers"][0]["rotor_max_rad_s"] == 610.0
    assert m["constraint_violations"] == 1
    assert m["neighbour_bytes_per_s"] == pytest.approx(2200 / 3.0)
    write_metrics(tmp_path / "metrics.json", m)
    again = json.loads((tmp_path / "metrics.json").read_text())
    assert again["leader"]["solve_ms"]["median"] == 1.0


def test_an_interrupted_log_keeps_its_complete_rows(tmp_path):
    path = tmp_path / "run.csv"
    log = RunLogWriter(path)
    log.write(_row(0.0, 1, "leader", 0.5))
    log.flush_step()
    with open(path, "a") as f:
        f.write("0.3,1,lea")  # a torn line, as a crash would leave
    back = read_run_log(path)
    assert len(back.vehicles[1]["t_s"]) == 1 and not math.isnan(back.vehicles[1]["error_m"][0])
    log.close()


def test_a_row_missing_columns_is_refused(tmp_path):
    with RunLogWriter(tmp_path / "r.csv") as log, pytest.raises(ValueError, match="lacks"):
        log.write({"t_s": 0.0})


def test_min_separation_names_the_pair_and_finds_a_pass_between_samples(tmp_path):
    """Two vehicles cross at 2 m/s each, 0.2 m apart, half-way between two logged rows."""
    path = tmp_path / "run.csv"
    with RunLogWriter(path) as log:
        for k in range(6):
            t = 0.3 * k
            log.write(_row(t, 1, "leader", 0.0) | {"x_m": 10.0, "y_m": 10.0})
            for sysid, x0, vx, y in ((2, -2.7, 2.0, 0.1), (3, 2.7, -2.0, -0.1)):
                log.write(_row(t, sysid, "follower", 0.0) | {"x_m": x0 + vx * t, "vx_m_s": vx, "y_m": y})
            log.flush_step()
    m = compute_metrics(read_run_log(path), scenario="x", info="full", duration_s=1.5)
    assert m["min_separation_pair"] == [2, 3]
    assert m["min_separation_m"] == pytest.approx(0.2, abs=0.01)  # the rows alone say 0.63 m
    assert m["min_separation_t_s"] == pytest.approx(1.35, abs=0.02)
    assert min_separation(read_run_log(path))["min_separation_m"] == m["min_separation_m"]


def test_min_separation_pruning_gives_the_exhaustive_answer(tmp_path, monkeypatch):
    """A swarm of random walkers: the pairs skipped by their lower bound never held the
    closest approach (the same result as evaluating every pair), and a log with a missing
    row takes the pairwise path."""
    from gcs import metrics

    rng = np.random.default_rng(5)
    n, steps = 12, 30
    p = rng.uniform(-6, 6, size=(n, 3))
    v = rng.normal(scale=1.5, size=(n, 3))
    for case in ("aligned", "gap"):
        path = tmp_path / f"{case}.csv"
        with RunLogWriter(path) as log:
            for k in range(steps):
                t = 0.3 * k
                for i in range(n):
                    if case == "gap" and i == 4 and k == 7:
                        continue
                    q = p[i] + v[i] * t
                    log.write(_row(t, i + 1, "leader" if i == 0 else "follower", 0.0)
                              | {"x_m": q[0], "y_m": q[1], "z_m": q[2], "vx_m_s": v[i][0], "vy_m_s": v[i][1],
                                 "vz_m_s": v[i][2]})
                log.flush_step()
        pruned = min_separation(read_run_log(path))
        with monkeypatch.context() as mp:
            mp.setattr(metrics, "_lower_bounds", lambda t, pos, vel, a: np.full(len(pos) - a - 1, -np.inf))
            exhaustive = min_separation(read_run_log(path))
        assert pruned == exhaustive and pruned["min_separation_m"] is not None
