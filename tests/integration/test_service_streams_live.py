"""Lean streams against a real vehicle host: asked over the link (SET_MESSAGE_INTERVAL), the
position/attitude samples come every 60 ms of simulated time and ATTITUDE stops. Rates are
judged on the vehicles' own stamps, never on wall time."""

from __future__ import annotations

import itertools

import pytest

from gcs.links.mavlink.link import MavlinkLink
from gcs.service.streams import lean_period_s, request_lean
from tests.procs import VehicleProc

pytestmark = pytest.mark.integration


def test_a_vehicle_asked_for_lean_streams_samples_on_the_lean_grid():
    period = lean_period_s(0.3)
    with VehicleProc(4, speedup=4, neighbours=1) as v, MavlinkLink(4, v.port) as link:
        link.wait_connected(60.0)
        first = link.wait_telemetry_after(-1.0, 30.0)
        assert request_lean({4: link}, period, 30.0) == {}
        t = link.wait_telemetry_after(first.t_sim_s + 0.2, 30.0).t_sim_s  # past the switch
        skipped = dict(link.skipped_counts)
        stamps = [t]
        for _ in range(15):
            stamps.append(link.wait_telemetry_after(stamps[-1], 30.0).t_sim_s)
        assert {round(b - a, 6) for a, b in itertools.pairwise(stamps)} == {period}
        assert all(round(s / period, 6) == round(s / period) for s in stamps)  # on the absolute grid
        assert link.skipped_counts.get("ATTITUDE", 0) == skipped.get("ATTITUDE", 0)  # off
