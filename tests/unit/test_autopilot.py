"""The onboard autopilot in closed loop with the real plant (250 Hz) and the real P4 (osqp).

No mocks: every flight test steps `vehicles.plant.Plant` with what `Autopilot.update` returns.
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
    Land,
    LandedState,
    RotorSetpoint,
    SetMode,
    Severity,
    Takeoff,
)
from vehicles.dynamics import DynamicsModel
from vehicles.params import PAPER_QUAD
from vehicles.plant import Plant

DT_S = 0.004
HOVER = PAPER_QUAD.hover_omega_rad_s
MODELS = list(DynamicsModel)


class Sim:
    """Plant + autopilot in lock-step; ``t_s`` is the simulated clock both see."""

    def __init__(self, model: DynamicsModel, p_enu_m=(0.0, 0.0, 0.0), config: AutopilotConfig = AutopilotConfig()):
        self.plant = Plant.at_rest(PAPER_QUAD, model, p_enu_m)
        if p_enu_m[2] > 0.0 and model is DynamicsModel.RIGID_BODY:
            self.plant.x[13:17] = HOVER  # spawned in the air with spinning rotors
        self.ap = Autopilot(PAPER_QUAD, config)
        self.t_s = 0.0
        self.k = 0
        self.last_cmd = self.ap.update(0.0, self.plant.view(), self.plant.on_ground, self.plant.rotor_rad_s)

    def handle(self, command):
        return self.ap.handle(self.t_s, command)

    def run(self, duration_s: float, every=None, until=None) -> None:
        """Step for ``duration_s``; ``every(sim)`` runs before each step, ``until(sim)`` stops early."""
        for _ in range(int(round(duration_s / DT_S))):
            if every is not None:
                every(self)
            self.k += 1
            self.t_s = self.k * DT_S
            self.last_cmd = self.ap.update(self.t_s, self.plant.view(), self.plant.on_ground,
                                           self.plant.rotor_rad_s)
            self.plant.step(self.last_cmd, DT_S)
            if until is not None and until(self):
                return

    @property
    def p(self) -> np.ndarray:
        return self.plant.view().p_enu_m

    @property
    def v(self) -> np.ndarray:
        return self.plant.view().v_enu_m_s


def stream(setpoint, period_steps: int = 5):
    """An `every` callback sending ``setpoint`` at 50 Hz, asserting each is accepted."""
    def send(sim: Sim) -> None:
        if sim.k % period_steps == 0:
            reply = sim.handle(setpoint)
            assert reply.result is CommandResult.ACCEPTED, reply
    return send


def take_off(sim: Sim, duration_s: float = 6.0) -> None:
    assert sim.handle(Arm(True)).result is CommandResult.ACCEPTED
    assert sim.handle(Takeoff()).result is CommandResult.ACCEPTED
    sim.run(duration_s)


def enter_offboard(sim: Sim, setpoint) -> None:
    """PX4's ritual: stream setpoints first (remembered while in HOLD), then switch."""
    reply = sim.handle(setpoint)
    assert reply.result is CommandResult.DENIED and "remembered" in reply.reason
    sim.run(0.1)
    assert sim.handle(SetMode(FlightMode.OFFBOARD)).result is CommandResult.ACCEPTED
    assert sim.ap.mode is FlightMode.OFFBOARD


# ---- flights ----

@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.value)
def test_takeoff_reaches_two_metres_and_holds(model):
    sim = Sim(model)
    assert sim.handle(Arm(True)).result is CommandResult.ACCEPTED
    assert sim.handle(Takeoff()).result is CommandResult.ACCEPTED
    assert sim.ap.mode is FlightMode.TAKEOFF and sim.ap.landed_state is LandedState.TAKING_OFF
    sim.run(5.0)
    assert sim.ap.mode is FlightMode.HOLD and sim.ap.landed_state is LandedState.IN_AIR
    np.testing.assert_allclose(sim.ap.hold_target_enu_m, [0.0, 0.0, 2.0])
    worst = 0.0

    def watch(s: Sim) -> None:
        nonlocal worst
        worst = max(worst, float(np.linalg.norm(s.p - [0.0, 0.0, 2.0])))
    sim.run(3.0, every=watch)
    assert worst < 0.05, f"hold error up to {worst:.3f} m"
    assert sim.ap.last_attitude_result is not None
    assert np.all(sim.last_cmd > 0.0) and np.all(sim.last_cmd <= PAPER_QUAD.omega_max_rad_s)
    texts = [text for _, text in sim.ap.drain_events()]
    assert "Takeoff complete: HOLD" in texts and sim.ap.drain_events() == []


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.value)
def test_land_touches_down_and_disarms(model):
    sim = Sim(model)
    take_off(sim)
    assert sim.handle(Land()).result is CommandResult.ACCEPTED
    assert sim.ap.mode is FlightMode.LAND and sim.ap.landed_state is LandedState.LANDING
    sim.run(10.0, until=lambda s: s.ap.landed_state is LandedState.ON_GROUND)
    assert sim.plant.on_ground and sim.ap.armed
    touchdown_t = sim.t_s
    sim.run(3.0, until=lambda s: not s.ap.armed)
    assert not sim.ap.armed
    assert sim.t_s - touchdown_t == pytest.approx(AutopilotConfig().land_disarm_delay_s, abs=0.05)
    assert sim.ap.mode is FlightMode.HOLD and sim.ap.landed_state is LandedState.ON_GROUND
    sim.run(0.1)
    np.testing.assert_array_equal(sim.last_cmd, np.zeros(4))
    assert abs(sim.p[0]) < 0.05 and abs(sim.p[1]) < 0.05


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.value)
def test_offboard_rotor_setpoints_at_hover_keep_it_hovering(model):
    sim = Sim(model)
    take_off(sim)
    z0 = sim.p[2]
    hover = RotorSetpoint(np.full(4, HOVER))
    enter_offboard(sim, hover)
    sim.run(2.0, every=stream(hover))
    assert sim.ap.mode is FlightMode.OFFBOARD and sim.ap.failsafe is Failsafe.NONE
    np.testing.assert_allclose(sim.last_cmd, np.full(4, HOVER))
    assert abs(sim.p[2] - z0) < 0.05 and np.linalg.norm(sim.v) < 0.05


def test_attitude_setpoint_with_positive_pitch_accelerates_toward_plus_x():
    sim = Sim(DynamicsModel.RIGID_BODY)
    take_off(sim)
    pitch = math.radians(10.0)
    hover_n = PAPER_QUAD.mass_kg * PAPER_QUAD.g_m_s2
    sp = AttitudeSetpoint(frames.euler_to_quat(0.0, pitch, 0.0), hover_n / math.cos(pitch))
    enter_offboard(sim, sp)
    sim.run(2.0, every=stream(sp))
    assert sim.ap.mode is FlightMode.OFFBOARD
    assert sim.v[0] > 1.0, sim.v
    assert abs(sim.v[1]) < 0.1 and abs(sim.v[2]) < 0.3
    assert sim.plant.view().euler_rad[1] == pytest.approx(pitch, abs=math.radians(1.5))


# ---- failsafes ----

@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.value)
def test_offboard_timeout_holds_where_it_is(model):
    sim = Sim(model)
    take_off(sim)
    hover = RotorSetpoint(np.full(4, HOVER))
    enter_offboard(sim, hover)
    sim.run(0.5, every=stream(hover))
    assert sim.handle(hover).result is CommandResult.ACCEPTED
    last_sp_t = sim.t_s
    sim.ap.drain_events()
    sim.run(2.0, until=lambda s: s.ap.mode is not FlightMode.OFFBOARD)
    assert sim.ap.mode is FlightMode.HOLD and sim.ap.failsafe is Failsafe.OFFBOARD_LOST
    timeout = AutopilotConfig().offboard_timeout_s
    assert timeout < sim.t_s - last_sp_t <= timeout + DT_S + 1e-9
    target = sim.ap.hold_target_enu_m.copy()
    np.testing.assert_allclose(target, sim.p, atol=0.01)
    events = sim.ap.drain_events()
    assert any(sev == Severity.CRITICAL and "offboard" in text.lower() for sev, text in events), events
    sim.run(3.0)
    assert np.linalg.norm(sim.p - target) < 0.05
    # A late setpoint no longer flies it, and OFFBOARD needs a fresh stream.
    reply = sim.handle(hover)
    assert reply.result is CommandResult.DENIED
    assert sim.handle(SetMode(FlightMode.HOLD)).result is CommandResult.ACCEPTED
    assert sim.ap.failsafe is Failsafe.NONE


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.value)
def test_gcs_timeout_lands_and_disarms(model):
    sim = Sim(model)
    sim.ap.gcs_heartbeat(0.0)
    take_off(sim, duration_s=0.0)
    sim.run(5.0, until=lambda s: s.ap.mode is FlightMode.LAND)
    assert sim.ap.mode is FlightMode.LAND and sim.ap.failsafe is Failsafe.GCS_LOST
    timeout = AutopilotConfig().gcs_timeout_s
    assert timeout < sim.t_s <= timeout + DT_S + 1e-9 and sim.p[2] > 1.0  # it was flying
    assert any(sev == Severity.CRITICAL and "GCS" in text for sev, text in sim.ap.drain_events())
    sim.run(10.0, until=lambda s: not s.ap.armed)
    assert not sim.ap.armed and sim.plant.on_ground


def test_gcs_heartbeats_keep_it_flying_and_no_heartbeat_ever_means_no_gcs_failsafe():
    sim = Sim(DynamicsModel.PAPER)
    sim.ap.gcs_heartbeat(0.0)
    take_off(sim, duration_s=0.0)
    sim.run(5.0, every=lambda s: s.ap.gcs_heartbeat(s.t_s) if s.k % 250 == 0 else None)
    assert sim.ap.mode is FlightMode.HOLD and sim.ap.failsafe is Failsafe.NONE
    silent = Sim(DynamicsModel.PAPER)
    take_off(silent, duration_s=5.0)
    assert silent.ap.mode is FlightMode.HOLD and silent.ap.failsafe is Failsafe.NONE


def test_gcs_loss_before_takeoff_lands_once_airborne():
    """Silence while on the ground is harmless; once flying, the timeout already ran out."""
    sim = Sim(DynamicsModel.PAPER)
    sim.ap.gcs_heartbeat(0.0)
    sim.handle(Arm(True))
    sim.run(4.0)
    assert sim.ap.armed and sim.ap.mode is FlightMode.HOLD  # idle on the ground, no failsafe
    sim.handle(Takeoff())
    sim.run(0.1)
    assert sim.ap.mode is FlightMode.LAND and sim.ap.failsafe is Failsafe.GCS_LOST


# ---- refusals ----

def test_setpoints_denied_when_disarmed_or_in_the_wrong_mode_and_not_applied():
    sim = Sim(DynamicsModel.PAPER)
    spin = RotorSetpoint(np.full(4, 590.0))
    reply = sim.handle(spin)
    assert reply.result is CommandResult.DENIED and "disarmed" in reply.reason
    sim.run(0.1)
    np.testing.assert_array_equal(sim.last_cmd, np.zeros(4))
    assert sim.handle(SetMode(FlightMode.OFFBOARD)).result is CommandResult.DENIED  # disarmed
    sim.handle(Arm(True))
    assert sim.handle(SetMode(FlightMode.OFFBOARD)).reason.startswith("OFFBOARD denied: no setpoint")
    sim.handle(Takeoff())
    reply = sim.handle(spin)
    assert reply.result is CommandResult.DENIED and "TAKEOFF" in reply.reason
    sim.run(0.5)
    assert sim.ap.mode is FlightMode.TAKEOFF and not np.allclose(sim.last_cmd, 590.0)
    assert sim.handle(SetMode(FlightMode.OFFBOARD)).result is CommandResult.DENIED  # not remembered
    # In HOLD, setpoints are refused but remembered so OFFBOARD can be entered.
    sim.handle(SetMode(FlightMode.HOLD))
    reply = sim.handle(spin)
    assert reply.result is CommandResult.DENIED and "remembered" in reply.reason
    sim.run(0.1)
    assert not np.allclose(sim.last_cmd, 590.0)
    assert sim.handle(SetMode(FlightMode.OFFBOARD)).result is CommandResult.ACCEPTED
    sim.run(0.01)
    np.testing.assert_allclose(sim.last_cmd, 590.0)


@pytest.mark.parametrize("bad, why", [
    (RotorSetpoint(np.array([HOVER, HOVER, math.nan, HOVER])), "non-finite"),
    (RotorSetpoint(np.array([HOVER, HOVER, math.inf, HOVER])), "non-finite"),
    (RotorSetpoint(np.array([HOVER, HOVER, 601.0, HOVER])), "outside"),
    (RotorSetpoint(np.array([HOVER, -1.0, HOVER, HOVER])), "outside"),
    (RotorSetpoint(np.array([HOVER, HOVER, HOVER])), "4 numbers"),
    (AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), math.nan), "non-finite"),
    (AttitudeSetpoint(np.array([math.nan, 0.0, 0.0, 0.0]), 13.0), "non-finite"),
    (AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), -1.0), "thrust"),
    (AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 16.0), "thrust"),
    (AttitudeSetpoint(np.array([2.0, 0.0, 0.0, 0.0]), 13.0), "unit quaternion"),
    (AttitudeSetpoint(frames.euler_to_quat(math.radians(60), 0.0, 0.0), 13.0), "tilt"),
], ids=lambda v: v if isinstance(v, str) else "")
def test_bad_setpoints_are_denied_and_never_applied(bad, why):
    sim = Sim(DynamicsModel.PAPER)
    take_off(sim, duration_s=4.0)
    good = RotorSetpoint(np.full(4, HOVER))
    enter_offboard(sim, good)
    sim.ap.drain_events()
    reply = sim.handle(bad)
    assert reply.result is CommandResult.DENIED and why in reply.reason, reply
    sim.run(0.1)
    np.testing.assert_allclose(sim.last_cmd, np.full(4, HOVER))  # still the last good one
    events = sim.ap.drain_events()
    assert events and events[0][0] == Severity.ERROR
    for _ in range(20):  # a stream of bad setpoints is reported once a second, not 50 times
        assert sim.handle(bad).result is CommandResult.DENIED
    assert sim.ap.drain_events() == []


def test_arming_is_refused_in_the_air_unless_forced():
    sim = Sim(DynamicsModel.RIGID_BODY, p_enu_m=(1.0, 2.0, 5.0))
    assert not sim.plant.on_ground
    reply = sim.handle(Arm(True))
    assert reply.result is CommandResult.DENIED and "not on the ground" in reply.reason
    assert not sim.ap.armed
    sim.run(0.1)
    np.testing.assert_array_equal(sim.last_cmd, np.zeros(4))
    assert sim.handle(Arm(True, force=True)).result is CommandResult.ACCEPTED
    assert sim.ap.armed and sim.ap.landed_state is LandedState.IN_AIR
    target = sim.ap.hold_target_enu_m.copy()
    sim.run(4.0)
    assert np.linalg.norm(sim.p - target) < 0.15  # caught itself after a short fall
    reply = sim.handle(Arm(False))
    assert reply.result is CommandResult.DENIED and "in the air" in reply.reason and sim.ap.armed
    assert sim.handle(Takeoff()).result is CommandResult.DENIED  # already flying
    assert sim.handle(Arm(False, force=True)).result is CommandResult.ACCEPTED
    assert not sim.ap.armed


def test_armed_on_the_ground_idles_and_stays_armed():
    sim = Sim(DynamicsModel.PAPER)
    assert sim.handle(Takeoff()).result is CommandResult.DENIED  # disarmed
    sim.handle(Arm(True))
    sim.run(12.0)
    assert sim.ap.armed and sim.plant.on_ground and sim.ap.landed_state is LandedState.ON_GROUND
    np.testing.assert_allclose(sim.last_cmd, AutopilotConfig().idle_omega_rad_s)
    assert sim.handle(Takeoff(altitude_m=-1.0)).result is CommandResult.DENIED
    assert sim.handle(Takeoff(altitude_m=math.nan)).result is CommandResult.DENIED
    assert sim.handle(Arm(False)).result is CommandResult.ACCEPTED
    assert sim.handle("fly!").result is CommandResult.UNSUPPORTED


def test_land_on_the_ground_disarms_and_time_must_be_finite():
    sim = Sim(DynamicsModel.PAPER)
    assert sim.handle(Land()).result is CommandResult.DENIED  # disarmed: nothing to land
    sim.handle(Arm(True))
    assert sim.handle(Land()).result is CommandResult.ACCEPTED
    sim.run(1.5)
    assert not sim.ap.armed
    with pytest.raises(ValueError, match="t_s"):
        sim.ap.handle(math.nan, Arm(True))
    with pytest.raises(ValueError, match="t_s"):
        sim.ap.gcs_heartbeat(math.inf)


@pytest.mark.parametrize("changes", [
    {"offboard_timeout_s": 0.0}, {"gcs_timeout_s": -1.0}, {"kp_xy": math.nan}, {"kv_z": 0.0},
    {"takeoff_altitude_m": 200.0}, {"land_speed_m_s": 5.0}, {"max_tilt_rad": 2.0}, {"kd_xy": -0.1},
])
def test_config_rejects_bad_values(changes):
    with pytest.raises(ValueError):
        AutopilotConfig(**changes)


def test_hold_during_takeoff_stops_the_climb_where_it_is():
    sim = Sim(DynamicsModel.PAPER)
    sim.handle(Arm(True))
    sim.handle(Takeoff(altitude_m=5.0))
    sim.run(3.0)
    assert sim.ap.mode is FlightMode.TAKEOFF and 0.5 < sim.p[2] < 4.0
    assert sim.handle(SetMode(FlightMode.HOLD)).result is CommandResult.ACCEPTED
    assert sim.ap.landed_state is LandedState.IN_AIR
    target = sim.ap.hold_target_enu_m.copy()
    sim.run(5.0)
    assert np.linalg.norm(sim.p - target) < 0.5 and abs(sim.p[2] - target[2]) < 0.5
    sim.run(3.0)
    assert np.linalg.norm(sim.p - target) < 0.05 and np.linalg.norm(sim.v) < 0.05


def test_a_setpoint_is_copied_so_the_sender_cannot_change_it_afterwards():
    sim = Sim(DynamicsModel.PAPER)
    take_off(sim, duration_s=4.0)
    w = np.full(4, HOVER)
    enter_offboard(sim, RotorSetpoint(w))
    assert sim.handle(RotorSetpoint(w)).result is CommandResult.ACCEPTED
    w[:] = 0.0
    sim.run(0.02)
    np.testing.assert_allclose(sim.last_cmd, HOVER)
