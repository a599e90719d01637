"""Failsafe timers count only time the vehicle could hear (deaf time left out), and offboard
control that stops takes timed setpoints with it (COM_OF_TIMED back to 0)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.unit.test_autopilot import HOVER, Sim, enter_offboard, stream, take_off
from vehicles.autopilot_config import AutopilotConfig
from vehicles.commands import Arm, CommandResult, Failsafe, FlightMode, Land, RotorSetpoint, SetMode
from vehicles.dynamics import DynamicsModel
from vehicles.fleet import Fleet, FleetVehicle


def test_deaf_time_does_not_fire_the_failsafes_but_a_real_silence_still_does():
    sim = Sim(DynamicsModel.PAPER)
    sim.ap.gcs_heartbeat(0.0)
    take_off(sim, duration_s=0.0)
    hover = RotorSetpoint(np.full(4, HOVER))
    sim.run(5.0, every=lambda s: s.ap.gcs_heartbeat(s.t_s) if s.k % 100 == 0 else None)
    enter_offboard(sim, hover)
    sim.ap.gcs_heartbeat(sim.t_s)
    sim.run(0.2, every=stream(hover))
    # 10 s replayed while deaf (a stalled host catching up): no setpoint and no heartbeat can come.

    def deaf(s: Sim) -> None:
        s.ap.deaf_s += 0.004
    sim.run(10.0, every=deaf)
    assert sim.ap.mode is FlightMode.OFFBOARD and sim.ap.failsafe is Failsafe.NONE
    # Listening again, and the ground station and the controller are really gone: both fire.
    sim.run(0.6)
    assert sim.ap.failsafe is Failsafe.OFFBOARD_LOST
    sim.run(3.0)
    assert sim.ap.mode is FlightMode.LAND and sim.ap.failsafe is Failsafe.GCS_LOST


def test_fleet_passes_its_deaf_time_to_every_autopilot():
    fleet = Fleet([FleetVehicle((0.0, 0.0, 0.0)), FleetVehicle((2.0, 0.0, 0.0))])
    fleet.deaf_s = 1.5
    fleet.gcs_heartbeat(0)
    fleet.handle(1, Arm(True))
    fleet.step()
    assert [ap.deaf_s for ap in fleet.autopilots] == [1.5, 1.5]


def timed_offboard(timed: int = 2) -> Sim:
    sim = Sim(DynamicsModel.PAPER, config=replace(AutopilotConfig(), timed_setpoints=timed))
    take_off(sim)
    enter_offboard(sim, RotorSetpoint(np.full(4, HOVER)))
    assert sim.ap.config.timed_setpoints == timed
    return sim


@pytest.mark.parametrize("how", ["hold", "land", "failsafe", "disarm"])
def test_com_of_timed_is_reset_when_offboard_control_stops(how):
    sim = timed_offboard()
    sim.ap.drain_events()
    if how == "hold":
        assert sim.handle(SetMode(FlightMode.HOLD)).result is CommandResult.ACCEPTED
    elif how == "land":
        assert sim.handle(Land()).result is CommandResult.ACCEPTED
    elif how == "failsafe":
        sim.run(1.0)  # no setpoints: offboard lost -> HOLD
        assert sim.ap.failsafe is Failsafe.OFFBOARD_LOST
    else:
        assert sim.handle(Arm(False, force=True)).result is CommandResult.ACCEPTED
    assert sim.ap.config.timed_setpoints == 0 and sim.ap.lockstep_due() is None
    assert any("COM_OF_TIMED" in text for _, text in sim.ap.drain_events())


def test_com_of_timed_set_in_hold_survives_until_offboard_is_left():
    sim = Sim(DynamicsModel.PAPER)
    take_off(sim)
    sim.ap.config = replace(sim.ap.config, timed_setpoints=1)  # the service sets it before OFFBOARD
    sim.run(0.5)
    enter_offboard(sim, RotorSetpoint(np.full(4, HOVER)))
    assert sim.ap.config.timed_setpoints == 1
