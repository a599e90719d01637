"""Skipping autopilot updates until ``Autopilot.wake_s`` changes nothing, bit for bit.

One scripted flight is run twice on the real plant: once updating the autopilot at every
4 ms step (the reference), once only at the steps where ``t >= wake_s`` or the ground
contact changed. The script covers every mode and deadline: arming on the ground (idle),
a takeoff, hold, an offboard rotor stream that stops (offboard-loss failsafe), timed
attitude setpoints (COM_OF_TIMED = 1) with P4, a landing with touch-down and disarm, and a
lost ground station (GCS-loss failsafe lands). Every step's rotor command, mode, landed
state, armed flag, failsafe and event must be the same.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from vehicles import frames
from vehicles.autopilot import (
    Arm,
    AttitudeSetpoint,
    Autopilot,
    AutopilotConfig,
    FlightMode,
    Land,
    RotorSetpoint,
    SetMode,
    Takeoff,
)
from vehicles.dynamics import DynamicsModel
from vehicles.params import PAPER_QUAD as P
from vehicles.plant import Plant
from vehicles.timebase import DT_S, steps_in

Action = Callable[[Autopilot, float], object]


def _script() -> dict[int, list[Action]]:
    s: dict[int, list[Action]] = {}

    def at(t_s: float, action: Action) -> None:
        s.setdefault(steps_in(t_s), []).append(action)

    hover = P.hover_omega_rad_s
    for t in np.arange(0.0, 21.0, 1.0):  # ground-station heartbeats until 20 s
        at(t, lambda ap, t: ap.gcs_heartbeat(t))
    at(0.1, lambda ap, t: ap.handle(t, Arm(True)))
    at(0.5, lambda ap, t: ap.handle(t, Takeoff(2.0)))
    for t in np.arange(6.0, 8.0, 0.052):  # rotor setpoints, then silence: failsafe HOLD at ~8.5 s
        at(t, lambda ap, t: ap.handle(t, RotorSetpoint(np.full(4, hover + 3.0))))
    at(6.1, lambda ap, t: ap.handle(t, SetMode(FlightMode.OFFBOARD)))
    at(9.0, lambda ap, t: setattr(ap, "config", replace(ap.config, timed_setpoints=1)))
    q = frames.euler_to_quat(0.05, -0.04, 0.3)
    for t in np.arange(10.0, 12.0, 0.04):  # attitude setpoints stamped 0.1 s ahead
        at(t, lambda ap, t: ap.handle(t, AttitudeSetpoint(q, P.mass_kg * P.g_m_s2, round(t + 0.1, 3))))
    at(10.0, lambda ap, t: ap.handle(t, AttitudeSetpoint(q, P.mass_kg * P.g_m_s2)))  # one in force now
    at(10.1, lambda ap, t: ap.handle(t, SetMode(FlightMode.OFFBOARD)))
    at(13.0, lambda ap, t: ap.handle(t, Land()))
    at(17.0, lambda ap, t: ap.handle(t, Arm(True)))
    at(17.1, lambda ap, t: ap.handle(t, Takeoff(1.0)))  # then the GCS falls silent after 20 s
    return s


def _fly(model: DynamicsModel, skip: bool) -> tuple[list[tuple], list, int]:
    plant = Plant.at_rest(P, model, (1.0, 2.0, 0.0), 0.3)
    ap = Autopilot(P, AutopilotConfig())
    script = _script()
    cmd = np.zeros(4)
    seen_ground: bool | None = None
    rows, events, updates = [], [], 0
    for k in range(steps_in(28.0)):
        t = k * DT_S
        view = plant.view()
        for action in script.get(k, []):
            ap.observe(t, view, plant.on_ground)
            action(ap, t)
        if not skip or t >= ap.wake_s or plant.on_ground != seen_ground:
            cmd = ap.update(t, view, plant.on_ground, plant.rotor_rad_s)
            seen_ground = plant.on_ground
            updates += 1
        plant.step(cmd, DT_S)
        rows.append((k, tuple(cmd), ap.mode, ap.landed_state, ap.armed, ap.failsafe))
        events += [(k, e) for e in ap.drain_events()]
    return rows, events, updates


@pytest.mark.parametrize("model", list(DynamicsModel))
def test_skipping_updates_until_wake_changes_nothing(model):
    ref_rows, ref_events, ref_updates = _fly(model, skip=False)
    rows, events, updates = _fly(model, skip=True)
    for a, b in zip(ref_rows, rows):
        assert a == b, (a, b)
    assert events == ref_events
    texts = " | ".join(t for _, (_, t) in ref_events)
    for needle in ("Takeoff complete", "Mode OFFBOARD", "offboard setpoints lost", "Touch-down",
                   "Landing complete", "no GCS heartbeat"):
        assert needle in texts, texts
    assert updates < 0.5 * ref_updates, (updates, ref_updates)


def test_wake_is_far_when_disarmed_and_now_after_an_input():
    ap = Autopilot(P, AutopilotConfig())
    plant = Plant.at_rest(P, DynamicsModel.PAPER)
    assert ap.wake_s == -math.inf
    ap.update(0.0, plant.view(), True, plant.rotor_rad_s)
    assert ap.wake_s == math.inf
    ap.handle(0.004, Arm(True))
    assert ap.wake_s == -math.inf
    ap.update(0.004, plant.view(), True, plant.rotor_rad_s)
    assert ap.wake_s == math.inf  # armed, idling on the ground in HOLD, no ground station
