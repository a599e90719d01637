"""Overload degrades gracefully: a vehicle host starved of CPU (here: stopped outright with
SIGSTOP for 3 s mid-run) slows the whole swarm down under lockstep, and nothing breaks.

Real processes: two vehicle hosts (the launcher), ``mavswarm formation`` on them; the
stopped host is resumed by PID, every process stopped by PID also on failure. Asserted:
no vehicle is lost or failsafed, no follower held, the run ends normally and writes
metrics.json (the pause shows as a late step; the real-time factor is reported), and the
followers form at the offline runner's times (lockstep: the pause costs real time, not
fidelity). A host that stays starved keeps the swarm below real time (RTF < 1); one that was
starved for a while catches up with the swarm's wall clock after.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from sitl.launcher import Swarm, SwarmConfig, free_base_port
from sitl.offline import OfflineConfig, simulate_to_dir
from sitl.ports import free_tcp_port
from sitl.scenarios import builtin_scenario
from tests.integration.test_service import Proc, poll, rows
from tests.procs import formation_windows

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

PAUSE_WALL_S = 3.0
DURATION_S = 12


def test_a_stopped_vehicle_host_slows_the_swarm_down_and_loses_nothing(tmp_path: Path) -> None:
    sc = builtin_scenario("line").with_followers(3)
    base = free_base_port(len(sc.starts))
    out = tmp_path / "run"
    with Swarm(SwarmConfig(starts=sc.starts, base_port=base, speedup=1.0, log_dir=tmp_path / "v",
                           vehicles_per_host=2)) as swarm:
        swarm.wait_ready(60)
        paused = next(pid for pid, ids in swarm.host_pids.items() if 3 in ids)
        svc = Proc(["formation", "--scenario=line", "--followers=3", f"--duration={DURATION_S}", "--speedup=1",
                    f"--base-port={base}", f"--zenoh-listen=tcp/127.0.0.1:{free_tcp_port()}", f"--log-dir={out}",
                    "--log-level=INFO", "--no-signing"], tmp_path / "service.log")  # the swarm runs open
        try:
            assert poll(lambda: rows(out / "run.csv") >= 4 * 10, 120, svc), svc.text()  # ~3 s flown
            os.kill(paused, signal.SIGSTOP)
            try:
                time.sleep(PAUSE_WALL_S)
            finally:
                os.kill(paused, signal.SIGCONT)
            rc = svc.p.wait(180)
        finally:
            svc.stop()
    text = svc.text()
    assert rc == 0, text
    assert " lost" not in text and "Failsafe" not in text, text
    m = json.loads((out / "metrics.json").read_text())
    assert m["offboard_reentries"] == 0 and m["held_followers"] == [] and m["follower_holds"] == 0, m
    assert m["control_step_late_ms"]["max"] >= 0.8 * PAUSE_WALL_S * 1e3, m["control_step_late_ms"]  # it was felt
    rtf = m["real_time_factor"]  # (a pause is caught up after: the hosts keep the swarm's wall clock)
    assert rtf["vehicles"] == 4 and 0.0 < rtf["min"] <= rtf["median"] < 1.05, rtf
    assert m["cpu"]["service"]["percent"] is not None
    off = simulate_to_dir(OfflineConfig(sc, duration_s=float(DURATION_S)), tmp_path / "offline", figures=False)
    off_t = {f["sysid"]: f["time_to_formation_s"] for f in off["followers"]}
    windows = formation_windows(tmp_path / "offline")  # (within 1 s, threshold-robust)
    for f in m["followers"]:
        assert (f["time_to_formation_s"] is None) == (off_t[f["sysid"]] is None), (f, off_t)
        if f["time_to_formation_s"] is not None:
            lo, hi = windows[f["sysid"]]
            assert lo <= f["time_to_formation_s"] <= hi, (f, windows)
