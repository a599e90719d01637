"""The batched plant (one compiled RK4 over an (N, n) array) against N single-vehicle plants.

Each vehicle gets its own rotor-speed profile over 10 s of simulated time: on the ground at
idle, a climb, tilting manoeuvres (different per vehicle) and a fall back to the ground, so
the ground contact (resting, lifting off, touching down) is exercised as well as flight.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicles.batch import BatchPlant
from vehicles.dynamics import DynamicsModel
from vehicles.params import PAPER_QUAD
from vehicles.plant import Plant
from vehicles.timebase import DT_S, steps_in

N = 7


def _profile(i: int, k: int) -> np.ndarray:
    """Rotor speeds of vehicle ``i`` at step ``k``: idle, climb, manoeuvre, cut (fall), idle."""
    t = k * DT_S
    hover = PAPER_QUAD.hover_omega_rad_s
    if t < 1.0:
        return np.full(4, 100.0 + 10.0 * i)
    if t < 3.0:
        return np.full(4, hover + 15.0 + i)
    if t < 7.0:
        a = 3.0 * math.sin(2.0 * math.pi * (0.3 + 0.1 * i) * t)
        b = 2.0 * math.cos(2.0 * math.pi * 0.2 * t + i)
        return np.array([hover + a, hover - b, hover - a, hover + b + 0.5 * i]) + 2.0
    if t < 8.0:
        return np.full(4, 700.0 if i % 2 else -5.0)  # outside the limits: clipped
    return np.full(4, 0.6 * hover)  # sinks back to the ground


@pytest.mark.parametrize("model", list(DynamicsModel))
def test_batched_physics_equals_the_single_vehicle_plant_over_10_s(model):
    poses = [((2.0 * i, -1.0 * i, 0.0 if i % 3 else 1.5), 0.4 * i - 1.0) for i in range(N)]
    singles = [Plant.at_rest(PAPER_QUAD, model, p, yaw) for p, yaw in poses]
    batch = BatchPlant.at_rest(PAPER_QUAD, model, poses)
    assert np.array_equal(batch.x, np.array([s.x for s in singles]))
    worst = 0.0
    grounded_steps = 0
    for k in range(steps_in(10.0)):
        cmd = np.array([_profile(i, k) for i in range(N)])
        for i, s in enumerate(singles):
            s.step(cmd[i], DT_S)
        batch.step(cmd)
        ref = np.array([s.x for s in singles])
        worst = max(worst, float(np.max(np.abs(batch.x - ref))))
        assert np.array_equal(batch.on_ground, [s.on_ground for s in singles]), k
        assert np.array_equal(batch.rotor_rad_s, np.array([s.rotor_rad_s for s in singles])), k
        grounded_steps += int(batch.on_ground.sum())
    assert worst <= 1e-9, worst
    if model is DynamicsModel.PAPER:
        assert worst == 0.0  # the same operations in the same order: bit for bit
    assert grounded_steps > N * 250  # the contact was exercised (the first second on the ground)
    assert np.any(ref[:, 2] > 1.0) or np.all(batch.on_ground)
    for i, s in enumerate(singles):
        a, b = batch.view(i), s.view()
        assert np.allclose(a.p_enu_m, b.p_enu_m, atol=1e-9) and np.allclose(a.q_wxyz, b.q_wxyz, atol=1e-9)


def test_a_batch_of_one_and_bad_input():
    batch = BatchPlant.at_rest(PAPER_QUAD, DynamicsModel.PAPER, [((0.0, 0.0, 0.0), 0.0)])
    single = Plant.at_rest(PAPER_QUAD, DynamicsModel.PAPER)
    for _ in range(100):
        batch.step(np.full((1, 4), 580.0))
        single.step(np.full(4, 580.0), DT_S)
    assert np.array_equal(batch.x[0], single.x) and single.x[2] > 0.0
    with pytest.raises(ValueError, match="finite"):
        BatchPlant(PAPER_QUAD, DynamicsModel.PAPER, np.full((2, 12), np.nan))
    with pytest.raises(ValueError, match="12"):
        BatchPlant(PAPER_QUAD, DynamicsModel.PAPER, np.zeros((2, 17)))
