"""The onboard attitude MPC's (P4) solve time over MAVLink: NAMED_VALUE_FLOAT "P4_MS".

One real ``mavswarm vehicle`` process, watched by a pymavlink client and by the service's
``MavlinkLink`` at once (the vehicle serves every peer). Disarmed, P4 does not run, so the
value is NaN; after a takeoff (TAKEOFF and HOLD fly the position cascade into P4) it is
finite and > 0, and the link's ``telemetry().p4_solve_ms`` carries it. SET_MESSAGE_INTERVAL
changes its rate like any stream. Stamps are simulated time, so intervals are checked exactly;
nothing is asserted about speed. The vehicle is stopped by PID (VehicleProc) also on failure.
"""

from __future__ import annotations

import math
import time

import pytest

from gcs.links.mavlink.link import MavlinkLink
from tests.procs import VehicleProc, connect, mav, wait_msg

pytestmark = pytest.mark.integration

SYSID = 6
READY_S = 60.0  # a vehicle process on a shared 2-core machine can take a while to start
WAIT_S = 60.0  # deadline of any poll (a bound against hanging, never a speed claim)


def _p4(conn, cond=None, timeout_s: float = WAIT_S):
    return wait_msg(conn, "NAMED_VALUE_FLOAT", timeout_s,
                    lambda m: m.name == "P4_MS" and (cond is None or cond(m)))


def _command(conn, cmd: int, *params: float):
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(SYSID, 1, cmd, 0, *p)
    return wait_msg(conn, "COMMAND_ACK", WAIT_S, lambda m: m.command == cmd)


def test_p4_solve_time_streams_and_reaches_the_link_telemetry():
    with VehicleProc(SYSID, speedup=4) as v, MavlinkLink(SYSID, v.port) as link:
        conn = connect(v.port)
        try:
            v.wait_ready(conn)
            link.wait_connected(READY_S)
            first = _p4(conn)
            assert math.isnan(first.value)  # disarmed on the ground: no P4 sample
            assert first.time_boot_ms % 100 == 0  # 10 Hz on the absolute grid of sim time

            link.arm()
            link.takeoff(2.0)
            m = _p4(conn, lambda m: math.isfinite(m.value))
            assert m.value > 0.0
            deadline = time.monotonic() + WAIT_S
            while not ((tel := link.telemetry()) is not None and tel.p4_solve_ms is not None
                       and math.isfinite(tel.p4_solve_ms)):
                assert time.monotonic() < deadline, f"link telemetry p4_solve_ms stays {tel and tel.p4_solve_ms}"
                link.wait_telemetry_after(tel.t_sim_s if tel is not None else -math.inf, WAIT_S)
            assert tel.p4_solve_ms > 0.0

            # A stream like the others: 2 Hz on request, then off.
            msg_id = mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT
            ack = _command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 500_000)
            assert ack.result == mav.MAV_RESULT_ACCEPTED
            t_ack_ms = wait_msg(conn, "LOCAL_POSITION_NED").time_boot_ms  # sim time after the change
            a = _p4(conn, lambda m: m.time_boot_ms > t_ack_ms)
            b = _p4(conn)
            assert b.time_boot_ms - a.time_boot_ms == 500
            assert math.isfinite(b.value) and b.value > 0.0  # HOLD keeps running P4
            assert _command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1).result == mav.MAV_RESULT_ACCEPTED
            _command(conn, mav.MAV_CMD_GET_MESSAGE_INTERVAL, msg_id)
            interval = wait_msg(conn, "MESSAGE_INTERVAL", WAIT_S, lambda m: m.message_id == msg_id)
            assert interval.interval_us == -1
        finally:
            conn.close()
        assert v.stop() == 0, v.logs()

