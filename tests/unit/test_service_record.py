"""What the live service records (gcs.service.record), on real files.

The rows' formation errors need vehicles' telemetry at t_k and are covered by the
integration tests (tests/integration/test_service.py: the live log matches the offline
one); here the files themselves: their headers, a latency line, and metrics.json of a
follower-only process (a spread swarm's), with the live extras in their order.
"""

import csv
import json

import numpy as np
import pytest

from gcs.runlog import COLUMNS, RunLogWriter, make_row
from gcs.service.record import LATENCY_COLUMNS, RunRecorder
from gcs.service.timing import StepTiming
from vehicles.dynamics import DynamicsModel, initial_state, view


def test_files_headers_and_a_latency_line(tmp_path):
    noted = []
    rec = RunRecorder(tmp_path, "-3", 1, DynamicsModel.PAPER, lambda s, e, t: noted.append((s, e)))
    assert not rec.recording and rec.due_t_s is None
    rec.open()
    assert rec.recording
    rec.latency(0.6, 3, 0.58, 0.585, 0.02)
    rec.due(0.6, 0.0, {})
    assert rec.due_t_s == 0.6
    rec.write_due({}, None, {})  # no rows this step: nothing noted, nothing pending
    assert rec.due_t_s is None and noted == []
    rec.close()
    with open(tmp_path / "run-3.csv", newline="") as f:
        assert tuple(next(csv.reader(f))) == COLUMNS
    lines = (tmp_path / "latency-3.csv").read_text().splitlines()
    assert lines[0] == "t_sim_s,sysid,transport_ms,latency_ms,offset_from_t_k_ms"
    assert tuple(lines[0].split(",")) == LATENCY_COLUMNS
    t, s, transport, latency, offset = lines[1].split(",")
    assert (float(t), int(s)) == (0.6, 3)
    assert float(transport) == pytest.approx(5.0) and float(latency) == pytest.approx(20.0)
    assert float(offset) == pytest.approx(-15.0)


def test_a_new_run_keeps_the_run_before_beside_it(tmp_path):
    rec = RunRecorder(tmp_path, "", 1, DynamicsModel.PAPER, lambda s, e, t: None)
    rec.open()
    rec.latency(0.6, 1, 0.58, 0.585, 0.02)
    rec.roll(1)  # START again: run 1's files move aside, fresh ones (headers only) take their place
    assert rec.recording
    rec.latency(0.3, 1, 0.28, 0.285, 0.02)
    rec.close()
    first, now = (tmp_path / "latency.1.csv").read_text().splitlines(), (tmp_path / "latency.csv").read_text()
    assert len(first) == 2 and first[1].startswith("0.6,1,")
    assert now.splitlines()[1].startswith("0.3,1,") and "0.6,1," not in now
    assert (tmp_path / "run.1.csv").is_file() and (tmp_path / "run.csv").is_file()
    RunRecorder(None, "", 1, DynamicsModel.PAPER, lambda s, e, t: None).roll(1)  # no log dir: nothing


def test_without_a_log_dir_nothing_is_written(tmp_path):
    rec = RunRecorder(None, "", 1, DynamicsModel.PAPER, lambda s, e, t: None)
    rec.open()
    rec.latency(0.6, 1, 0.58, 0.585, 0.02)
    rec.close()
    assert not rec.recording and rec.run_log_path is None


def test_metrics_of_a_follower_only_process(tmp_path):
    rec = RunRecorder(tmp_path, "-2", 1, DynamicsModel.PAPER, lambda s, e, t: None)
    v = view(DynamicsModel.PAPER, initial_state(DynamicsModel.PAPER, np.zeros(3), 0.0))
    with RunLogWriter(tmp_path / "run-2.csv") as out:  # follower 2 closes from 2 m to its slot
        for k in range(40):
            t = 0.3 * k
            out.write(make_row(t, 2, "follower", v, np.full(4, 550.0), 550.0, 550.0, np.zeros(3), np.zeros(3),
                               max(0.0, 2.0 - 0.5 * t), 0.0, 1e-4, 0.3, "SOLVED", None, 120))
    tm = StepTiming(0.3)
    for k in range(5):
        tm.begin_step()
        tm.note(0.3 * k, 0.3 * k - 0.02, 0.3 * k - 0.015, timed=True)
        tm.end_step()
    rec.write_metrics(scenario="line", info="full", duration_s=12.0, omega_limits_rad_s=(0.0, 900.0),
                      timing=tm, control_steps=5, timed={2: True}, counters={"stale_events": 0, "lockstep": True})
    m = json.loads((tmp_path / "metrics-2.json").read_text())
    assert m["leader"] is None and [f["sysid"] for f in m["followers"]] == [2]
    assert m["followers"][0]["time_to_formation_s"] is not None
    assert m["control_steps"] == 5 and m["timed_setpoints"] == [2]
    assert m["transport_ms"]["median"] == pytest.approx(5.0)
    keys = list(m)
    assert keys[keys.index("live"):] == ["live", "control_steps", "latency_ms", "transport_ms", "timed_setpoints",
                                         "setpoint_offset_from_t_k_ms", "control_step_late_ms",
                                         "control_steps_late_fraction", "stale_events", "lockstep"]
