"""Timed setpoints (COM_OF_TIMED) and P4's absolute sample grid, on the real Autopilot + Plant.

The autopilot is stepped at the vehicle's 4 ms physics steps (``t = k * 4 ms``, the same
call order as ``vehicles/process.py``: ``update(t_k)`` then ``plant.step``); setpoints are
handled at the clock of the last step, as the vehicle process does. No mocks: the real
plant (paper model, whose rotor speeds are the command) and the real P4 (osqp).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicles import frames
from vehicles.autopilot import (
    Arm,
    AttitudeSetpoint,
    Autopilot,
    AutopilotConfig,
    CommandResult,
    Failsafe,
    FlightMode,
    RotorSetpoint,
    SetMode,
)
from vehicles.dynamics import DynamicsModel
from vehicles.param_table import ParamTable
from vehicles.params import PAPER_QUAD
from vehicles.plant import Plant
from vehicles.timebase import DT_S

HOVER = PAPER_QUAD.hover_omega_rad_s
OLD_W, NEW_W, OTHER_W = 560.0, 575.0, 590.0  # rotor speeds, rad/s; all within the limits
TIMED = AutopilotConfig(timed_setpoints=1)


class Sim:
    """Plant + autopilot at 250 Hz; ``t_s`` is the time of the next ``update``."""

    def __init__(self, config: AutopilotConfig = TIMED) -> None:
        self.plant = Plant.at_rest(PAPER_QUAD, DynamicsModel.PAPER, (0.0, 0.0, 0.0))
        self.ap = Autopilot(PAPER_QUAD, config)
        self.k = 0
        self.last_cmd: np.ndarray | None = None

    @property
    def t_s(self) -> float:
        return self.k * DT_S

    def handle(self, command):
        return self.ap.handle(self.t_s, command)

    def step(self) -> np.ndarray:
        """One physics step at ``t_s``; returns the rotor command that step applied."""
        self.last_cmd = self.ap.update(self.t_s, self.plant.view(), self.plant.on_ground, self.plant.rotor_rad_s)
        self.plant.step(self.last_cmd, DT_S)
        self.k += 1
        return self.last_cmd

    def run(self, steps: int, every=None) -> list[np.ndarray]:
        out = []
        for _ in range(steps):
            if every is not None:
                every(self)
            out.append(self.step())
        return out


def rotor(w: float, stamp_s: float | None = None) -> RotorSetpoint:
    return RotorSetpoint(np.full(4, w), stamp_s)


def level(thrust_n: float, stamp_s: float | None = None) -> AttitudeSetpoint:
    return AttitudeSetpoint(np.array(frames.euler_to_quat(0.0, 0.0, 0.0)), thrust_n, stamp_s)


def offboard(config: AutopilotConfig = TIMED) -> Sim:
    """Armed on the ground, flying rotor speeds OLD_W in OFFBOARD (setpoint untimed)."""
    sim = Sim(config)
    sim.step()
    assert sim.handle(Arm(True)).result is CommandResult.ACCEPTED
    assert sim.handle(rotor(OLD_W)).result is CommandResult.DENIED  # HOLD: remembered
    sim.run(5)
    assert sim.handle(SetMode(FlightMode.OFFBOARD)).result is CommandResult.ACCEPTED
    assert sim.ap.mode is FlightMode.OFFBOARD
    np.testing.assert_array_equal(sim.step(), np.full(4, OLD_W))
    return sim


def steps_until_new(sim: Sim, max_steps: int, w: float = NEW_W) -> float:
    """Step until the output is ``w``; returns the time of the step that first applied it."""
    for _ in range(max_steps):
        t = sim.t_s
        cmd = sim.step()
        if np.allclose(cmd, w):
            return t
        np.testing.assert_array_equal(cmd, np.full(4, OLD_W), err_msg=f"t = {t:.3f}")
    raise AssertionError(f"{w} rad/s never applied within {max_steps} steps")


# ---- timed off / on ----

def test_timed_off_ignores_the_stamp_and_applies_on_arrival():
    sim = offboard(AutopilotConfig())
    stamp = sim.t_s + 0.2
    assert sim.handle(rotor(NEW_W, stamp)).result is CommandResult.ACCEPTED
    np.testing.assert_array_equal(sim.step(), np.full(4, NEW_W))
    assert sim.ap.late_setpoints == 0


@pytest.mark.parametrize("ahead_s", [0.2, 0.0213, 0.1])  # on the 4 ms grid, between steps, ms stamp
def test_future_stamp_waits_and_applies_at_the_first_step_at_or_after_it(ahead_s):
    sim = offboard()
    stamp = round(sim.t_s + ahead_s, 3)  # ms resolution, as SET_ATTITUDE_TARGET.time_boot_ms
    reply = sim.handle(rotor(NEW_W, stamp))
    assert reply.result is CommandResult.ACCEPTED and "applied at" in reply.reason
    applied_t = steps_until_new(sim, 100)
    first_step = math.ceil(stamp / DT_S - 1e-6) * DT_S
    assert applied_t == pytest.approx(first_step, abs=1e-9)
    assert applied_t >= stamp - 1e-6 and applied_t - DT_S < stamp
    sim.run(3)
    np.testing.assert_array_equal(sim.last_cmd, np.full(4, NEW_W))
    assert sim.ap.late_setpoints == 0


def test_a_stamp_in_the_past_applies_at_once_and_counts_late_once():
    sim = offboard()
    stamp = sim.t_s - 0.01
    assert sim.handle(rotor(NEW_W, stamp)).result is CommandResult.ACCEPTED
    np.testing.assert_array_equal(sim.step(), np.full(4, NEW_W))
    assert sim.ap.late_setpoints == 1
    assert sim.handle(rotor(NEW_W, stamp)).result is CommandResult.ACCEPTED  # a re-send: not late again
    sim.step()
    assert sim.ap.late_setpoints == 1
    now = sim.t_s  # a new stamp exactly now: due, so late, and applied at once
    assert sim.handle(rotor(OTHER_W, now)).result is CommandResult.ACCEPTED
    np.testing.assert_array_equal(sim.step(), np.full(4, OTHER_W))
    assert sim.ap.late_setpoints == 2


def test_a_stamp_too_far_ahead_is_refused_and_changes_nothing():
    sim = offboard()
    stamp = sim.t_s + TIMED.offboard_timeout_s + 0.1
    reply = sim.handle(rotor(NEW_W, stamp))
    assert reply.result is CommandResult.DENIED and "ahead" in reply.reason
    np.testing.assert_array_equal(sim.step(), np.full(4, OLD_W))
    assert sim.ap.late_setpoints == 0


def test_two_pending_apply_in_stamp_order_whatever_the_arrival_order():
    sim = offboard()
    t0 = sim.t_s
    assert sim.handle(rotor(OTHER_W, t0 + 0.08)).result is CommandResult.ACCEPTED  # later one first
    assert sim.handle(rotor(NEW_W, t0 + 0.04)).result is CommandResult.ACCEPTED
    times, cmds = [], []
    for _ in range(30):
        times.append(sim.t_s)
        cmds.append(float(sim.step()[0]))
    for t, w in zip(times, cmds):
        want = OLD_W if t < t0 + 0.04 - 1e-6 else NEW_W if t < t0 + 0.08 - 1e-6 else OTHER_W
        assert w == want, f"t = {t:.3f}: {w} != {want}"
    assert cmds[-1] == OTHER_W and sim.ap.late_setpoints == 0


def test_a_newer_setpoint_for_the_same_stamp_replaces_the_pending_one():
    sim = offboard()
    stamp = sim.t_s + 0.04
    assert sim.handle(rotor(NEW_W, stamp)).result is CommandResult.ACCEPTED
    sim.step()
    assert sim.handle(rotor(OTHER_W, stamp)).result is CommandResult.ACCEPTED
    applied_t = steps_until_new(sim, 20, OTHER_W)
    assert applied_t == pytest.approx(stamp, abs=1e-9)
    sim.run(20)
    np.testing.assert_array_equal(sim.last_cmd, np.full(4, OTHER_W))  # NEW_W never shows


def test_disarm_clears_the_pending_setpoints():
    sim = offboard()
    stamp = sim.t_s + 0.1
    assert sim.handle(rotor(NEW_W, stamp)).result is CommandResult.ACCEPTED
    sim.step()
    assert sim.handle(Arm(False, force=True)).result is CommandResult.ACCEPTED
    assert not sim.ap.armed
    sim.run(5)
    assert sim.handle(Arm(True, force=True)).result is CommandResult.ACCEPTED
    # Past the stamp, armed again in HOLD: the old setpoint must not come back to life.
    for cmd in sim.run(int(0.2 / DT_S)):
        assert not np.allclose(cmd, NEW_W)
    assert sim.handle(SetMode(FlightMode.OFFBOARD)).result is CommandResult.DENIED  # nothing streamed


@pytest.mark.parametrize("lead_steps", [15, 5, 3])  # 60, 20, 12 ms ahead
def test_timed_stream_keeps_the_offboard_failsafe_quiet(lead_steps):
    """Every 20 ms a setpoint stamped lead_steps ahead, for 3 s (six offboard timeouts): it stays
    in OFFBOARD, and each step applies the setpoint stamped for it."""
    sim = offboard()

    def send(s: Sim) -> None:
        if s.k % 5 == 0:
            w = 560.0 + (s.k // 5) % 10  # a different speed per stamp, so we can see which is applied
            assert s.handle(rotor(w, (s.k + lead_steps) * DT_S)).result is CommandResult.ACCEPTED

    sent_k0 = sim.k  # the first send is at the next multiple of 5 steps
    cmds = []
    for _ in range(int(3.0 / DT_S)):
        send(sim)
        k = sim.k
        cmds.append((k, float(sim.step()[0])))
    assert sim.ap.mode is FlightMode.OFFBOARD and sim.ap.failsafe is Failsafe.NONE
    assert sim.ap.late_setpoints == 0
    first_send = -(-sent_k0 // 5) * 5
    checked = 0
    for k, w in cmds:
        sent_at = (k - lead_steps) - (k - lead_steps) % 5  # the latest send stamped for a step <= k
        if sent_at >= first_send:
            assert w == 560.0 + (sent_at // 5) % 10, f"step {k}"
            checked += 1
        else:
            assert w == OLD_W, f"step {k}: nothing stamped this early"
    assert checked > len(cmds) - 30


def test_timed_setpoint_in_hold_is_remembered_at_its_stamp_for_the_switch():
    sim = Sim()
    sim.step()
    assert sim.handle(Arm(True)).result is CommandResult.ACCEPTED
    stamp = sim.t_s + 0.04
    reply = sim.handle(rotor(NEW_W, stamp))
    assert reply.result is CommandResult.DENIED and "remembered" in reply.reason
    sim.run(15)
    assert sim.handle(SetMode(FlightMode.OFFBOARD)).result is CommandResult.ACCEPTED
    np.testing.assert_array_equal(sim.step(), np.full(4, NEW_W))


# ---- COM_OF_TIMED ----

def test_com_of_timed_is_runtime_writable_0_or_1_only():
    table = ParamTable(PAPER_QUAD, AutopilotConfig())
    assert table.value("COM_OF_TIMED") == 0.0
    table.set("COM_OF_TIMED", 1, running=True)
    assert table.config.timed_setpoints == 1 and table.value("COM_OF_TIMED") == 1.0
    table.set("COM_OF_TIMED", 1.0, running=True)  # REAL32 on the wire: 1.0 is 1
    assert table.config.timed_setpoints == 1
    before = table.config
    for bad, why in ((3, r"in \[0, 2\]"), (0.5, "integer"), (-1, "COM_OF_TIMED"), (math.nan, "finite")):
        with pytest.raises(ValueError, match=why):
            table.set("COM_OF_TIMED", bad, running=True)
        assert table.config is before and table.value("COM_OF_TIMED") == 1.0
    table.set("COM_OF_TIMED", 0, running=True)
    assert table.config.timed_setpoints == 0


def test_com_of_timed_switched_on_while_running_takes_effect_at_once():
    sim = offboard(AutopilotConfig())
    table = ParamTable(PAPER_QUAD, sim.ap.config)
    table.set("COM_OF_TIMED", 1, running=True)
    sim.ap.config = table.config  # what the vehicle process does after a PARAM_SET
    stamp = sim.t_s + 0.02
    assert sim.handle(rotor(NEW_W, stamp)).result is CommandResult.ACCEPTED
    assert steps_until_new(sim, 20) == pytest.approx(stamp, abs=1e-9)


# ---- P4 on the absolute grid ----

def test_p4_samples_on_multiples_of_its_sample_time_after_an_off_grid_entry():
    sample_s = TIMED.attitude_mpc.sample_s
    sim = Sim(AutopilotConfig())
    sim.step()
    assert sim.handle(Arm(True)).result is CommandResult.ACCEPTED
    hover = level(PAPER_QUAD.mass_kg * PAPER_QUAD.g_m_s2)
    assert sim.handle(hover).result is CommandResult.DENIED  # remembered
    sim.run(int(0.028 / DT_S))  # t = 0.032 s: 8 steps, off the sample grid
    assert abs(sim.t_s / sample_s - round(sim.t_s / sample_s)) > 0.1
    assert sim.handle(SetMode(FlightMode.OFFBOARD)).result is CommandResult.ACCEPTED
    solves = []
    last = sim.ap.last_attitude_result
    for _ in range(int(0.4 / DT_S)):
        if sim.k % 5 == 0:
            assert sim.handle(hover).result is CommandResult.ACCEPTED
        t = sim.t_s
        sim.step()
        if sim.ap.last_attitude_result is not last:
            last = sim.ap.last_attitude_result
            solves.append(t)
    assert solves[0] == pytest.approx(0.032, abs=1e-9)  # at once on entering OFFBOARD, off the grid
    grid = solves[1:]
    assert len(grid) >= int(0.3 / sample_s)
    for t in grid:
        assert abs(t / sample_s - round(t / sample_s)) < 1e-6, f"P4 solved off the grid at t = {t:.3f}"
    np.testing.assert_allclose(np.diff(grid), sample_s, atol=1e-9)
    assert grid[0] == pytest.approx(0.04, abs=1e-9)  # the next multiple, not 0.032 + 0.04


def test_a_stream_stamped_further_ahead_than_the_queue_still_applies():
    sim = offboard()

    def send(s: Sim) -> None:
        if s.k % 5 == 0:  # 50 Hz, each stamped 0.2 s (10 send periods) ahead
            assert s.handle(rotor(NEW_W, (s.k + 50) * DT_S)).result is CommandResult.ACCEPTED

    sim.run(int(1.0 / DT_S), every=send)
    assert sim.ap.mode is FlightMode.OFFBOARD  # the stream is alive ...
    np.testing.assert_array_equal(sim.last_cmd, np.full(4, NEW_W))  # ... but is it ever applied?


def test_offboard_entered_while_the_only_setpoint_is_still_pending():
    sim = Sim()
    sim.step()
    assert sim.handle(Arm(True)).result is CommandResult.ACCEPTED
    assert sim.handle(rotor(NEW_W, sim.t_s + 0.2)).result is CommandResult.DENIED  # pending, in HOLD
    reply = sim.handle(SetMode(FlightMode.OFFBOARD))
    cmd = sim.step()  # must not raise: either OFFBOARD was denied, or it flies something sane
    assert reply.result is CommandResult.DENIED or np.all(np.isfinite(cmd))


# ---- lockstep (COM_OF_TIMED = 2) ----
LOCKSTEP = AutopilotConfig(timed_setpoints=2)


def test_lockstep_waits_for_the_next_setpoint_of_a_regular_stream():
    sim = offboard(LOCKSTEP)
    assert sim.ap.lockstep_due() is None  # untimed so far: nothing to expect
    t0 = round(sim.t_s + 0.04, 3)
    sim.handle(rotor(NEW_W, t0))
    assert sim.ap.lockstep_due() is None  # one stamp: no period yet
    while sim.t_s < t0 + 0.1:
        sim.step()
    sim.handle(rotor(OTHER_W, t0 + 0.1))  # arrives late: applied at once; the period is now 0.1 s
    sim.step()
    assert sim.ap.lockstep_due() == pytest.approx(t0 + 0.2)
    sim.handle(rotor(NEW_W, t0 + 0.2))  # the expected one is waiting: nothing to hold for
    assert sim.ap.lockstep_due() is None
    while sim.t_s < t0 + 0.2 + 1e-9:
        sim.step()
    assert sim.ap.lockstep_due() == pytest.approx(t0 + 0.3)
    sim.ap.skip_lockstep(t0 + 0.3)  # the vehicle process gave up on it
    assert sim.ap.lockstep_due() is None


def test_lockstep_expects_nothing_outside_offboard_or_with_timed_setpoints_only():
    for config, mode in ((TIMED, FlightMode.OFFBOARD), (LOCKSTEP, FlightMode.HOLD)):
        sim = offboard(config)
        t0 = round(sim.t_s + 0.04, 3)
        for k in range(3):
            sim.handle(rotor(NEW_W, t0 + 0.04 * k))
        sim.run(40)
        if mode is FlightMode.HOLD:
            sim.handle(SetMode(FlightMode.HOLD))
        assert sim.ap.lockstep_due() is None
