"""Timed setpoints (COM_OF_TIMED = 1) on a real ``mavswarm vehicle`` over real UDP, pymavlink client.

The vehicle's clock is read from its own telemetry (ATTITUDE.time_boot_ms); rotor speeds come
back on ACTUATOR_OUTPUT_STATUS (10 Hz, stamped time_usec, paper model: rotor speed = command).
A status stamped s reports the command the step at s - 4 ms applied, so a setpoint applied at
the first step at/after its stamp T shows on every status stamped after T + 4 ms, and on none
stamped before T. No wall-clock assertion: every check is on the vehicle's simulated stamps.
"""

from __future__ import annotations

import math
import time

import pytest

from tests.procs import VehicleProc, connect, mav, send_heartbeat, wait_msg
from vehicles import frames
from vehicles.params import PAPER_QUAD

pytestmark = pytest.mark.integration

SYSID = 7
OFFBOARD_MODE = 6 << 16  # PX4 custom main mode OFFBOARD
W_MAX = PAPER_QUAD.omega_max_rad_s
OLD_W, NEW_W = 565.0, 545.0  # rad/s: a gentle climb, then a gentle sink
TOL_W = 0.01  # REAL32 ratios on the wire


class Link:
    """A client that keeps a setpoint streaming (every ~40 ms wall) while it watches telemetry."""

    def __init__(self, conn) -> None:
        self.conn = conn
        self.t_s = 0.0  # the vehicle's simulated time, from its latest ATTITUDE
        self.mode = None
        self.outputs: list[tuple[float, list[float]]] = []  # (time_usec as s, rotor speeds)
        self.texts: list[str] = []

    def pump(self, send, until, timeout_s: float = 30.0):
        """Call ``send()`` every ~40 ms and read everything until ``until(msg)`` holds for a message."""
        deadline = time.monotonic() + timeout_s
        next_send = next_hb = 0.0
        while time.monotonic() < deadline:
            now = time.monotonic()
            if now >= next_send:
                send()
                next_send = now + 0.04
            if now >= next_hb:
                send_heartbeat(self.conn)
                next_hb = now + 0.2
            m = self.conn.recv_match(blocking=True, timeout=0.02)
            if m is None:
                continue
            kind = m.get_type()
            if kind == "ATTITUDE":
                self.t_s = max(self.t_s, m.time_boot_ms * 1e-3)
            elif kind == "HEARTBEAT" and m.get_srcSystem() == SYSID:
                self.mode = m.custom_mode
            elif kind == "ACTUATOR_OUTPUT_STATUS":
                self.outputs.append((m.time_usec * 1e-6, list(m.actuator[:4])))
            elif kind == "STATUSTEXT":
                self.texts.append(m.text)
            if until(m):
                return m
        raise AssertionError(f"condition not met within {timeout_s} s (vehicle t = {self.t_s:.3f} s)")


def rotors(conn, w: float, stamp_s: float) -> None:
    conn.mav.set_actuator_control_target_send(int(round(stamp_s * 1e6)), 0, SYSID, 1, [w / W_MAX] * 4 + [0.0] * 4)


def is_all(speeds: list[float], w: float) -> bool:
    return all(abs(v - w) <= TOL_W for v in speeds)


@pytest.mark.parametrize("neighbours", [0, 2], ids=["alone", "in-a-host"])
def test_a_stamped_rotor_setpoint_acts_at_its_stamp_and_an_unstamped_attitude_on_arrival(neighbours):
    with VehicleProc(SYSID, speedup=2, neighbours=neighbours) as v:  # stopped by PID on exit, also on failure
        conn = connect(v.port)
        try:
            _fly(v, conn)
        finally:
            conn.close()
        assert v.stop() == 0, v.logs()
        assert "Traceback" not in v.logs(), v.logs()


def _fly(v: VehicleProc, conn) -> None:
    v.wait_ready(conn)
    conn.mav.param_set_send(SYSID, 1, b"COM_OF_TIMED", 1.0, mav.MAV_PARAM_TYPE_REAL32)
    assert wait_msg(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_TIMED").param_value == 1.0
    conn.mav.command_long_send(SYSID, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert wait_msg(conn, "COMMAND_ACK", cond=lambda m: m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM).result \
        == mav.MAV_RESULT_ACCEPTED
    link = Link(conn)
    link.pump(lambda: None, lambda m: m.get_type() == "ATTITUDE")

    # In HOLD: a stream stamped 0.2 s ahead (remembered at each stamp), until the first stamp is past.
    first_stamp = link.t_s + 0.2
    link.pump(lambda: rotors(conn, OLD_W, link.t_s + 0.2),
              lambda m: m.get_type() == "ATTITUDE" and link.t_s > first_stamp + 0.1)
    acked = []

    def send_and_switch():
        rotors(conn, OLD_W, link.t_s + 0.2)
        if not acked:
            conn.mav.command_long_send(SYSID, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                       mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0)
            acked.append(True)

    ack = link.pump(send_and_switch, lambda m: m.get_type() == "COMMAND_ACK"
                    and m.command == mav.MAV_CMD_DO_SET_MODE)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    link.pump(lambda: rotors(conn, OLD_W, link.t_s + 0.2),
              lambda m: m.get_type() == "ACTUATOR_OUTPUT_STATUS" and is_all(m.actuator[:4], OLD_W))
    link.pump(lambda: rotors(conn, OLD_W, link.t_s + 0.2),
              lambda m: m.get_type() == "HEARTBEAT" and link.mode == OFFBOARD_MODE)

    # One new setpoint, stamped T between two 10 Hz status stamps, 0.3-0.4 s ahead; re-sent
    # (same stamp) to keep the stream alive until well past T.
    sent_t = link.t_s
    stamp = (math.ceil((sent_t + 0.25) / 0.1) + 0.5) * 0.1
    assert 0.3 <= stamp - sent_t <= 0.45 < 0.5  # within COM_OF_LOSS_T: it waits
    link.outputs.clear()
    link.pump(lambda: rotors(conn, NEW_W, stamp),
              lambda m: m.get_type() == "ACTUATOR_OUTPUT_STATUS" and m.time_usec * 1e-6 > stamp + 0.25)
    before = [(t, w) for t, w in link.outputs if sent_t < t < stamp]
    after = [(t, w) for t, w in link.outputs if t > stamp + 0.004]
    assert len(before) >= 2 and len(after) >= 2, link.outputs
    assert all(is_all(w, OLD_W) for _, w in before), f"applied before its stamp {stamp:.3f}: {before}"
    assert all(is_all(w, NEW_W) for _, w in after), f"not applied at its stamp {stamp:.3f}: {after}"
    assert link.mode == OFFBOARD_MODE and not any("failsafe" in t.lower() for t in link.texts), link.texts

    # SET_ATTITUDE_TARGET with time_boot_ms = 0 (no stamp): applied on arrival, timed or not.
    # P4 then flies it: the rotors leave NEW_W and stay off it while it streams.
    q_ned = frames.quat_enu_flu_to_ned_frd(frames.euler_to_quat(0.0, 0.0, 0.0))
    hover = PAPER_QUAD.mass_kg * PAPER_QUAD.g_m_s2 / PAPER_QUAD.thrust_max_n

    def attitude():
        conn.mav.set_attitude_target_send(0, SYSID, 1, 7, list(q_ned), 0, 0, 0, hover)

    changed = link.pump(attitude, lambda m: m.get_type() == "ACTUATOR_OUTPUT_STATUS"
                        and not is_all(m.actuator[:4], NEW_W))
    t_changed = changed.time_usec * 1e-6
    link.outputs.clear()
    link.pump(attitude, lambda m: m.get_type() == "ACTUATOR_OUTPUT_STATUS" and m.time_usec * 1e-6 > t_changed + 0.3)
    assert link.outputs and all(not is_all(w, NEW_W) for _, w in link.outputs), link.outputs
    assert link.mode == OFFBOARD_MODE and not any("failsafe" in t.lower() for t in link.texts), link.texts
