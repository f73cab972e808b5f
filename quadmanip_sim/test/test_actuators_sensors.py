"""Actuator saturation (counted) and the position sensor's noise (paper "Simulation Environment")."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_sim.actuators import Actuators
from quadmanip_sim.sensors import PositionSensor


def test_saturation_clips_and_counts(make_plant) -> None:
    plant = make_plant()
    u = np.array([7.0, 3.0, -1.0, 3.0, 1.0, -0.5])
    plant.step(u)
    tr = plant.truth()
    np.testing.assert_array_equal(tr.u_command, u)
    np.testing.assert_array_equal(tr.u_applied, [6.0, 3.0, 0.0, 3.0, 0.7, -0.4])
    np.testing.assert_array_equal(tr.clip_high, [1, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(tr.clip_low, [0, 0, 1, 0, 0, 1])
    plant.step(u)
    np.testing.assert_array_equal(plant.clip_counts, [2, 0, 2, 0, 2, 2])
    plant.step(np.array([6.0, 0.0, 0.0, 0.0, 0.7, -0.4]))        # at the limits: not clipped
    np.testing.assert_array_equal(plant.clip_counts, [2, 0, 2, 0, 2, 2])
    plant.reset()
    np.testing.assert_array_equal(plant.clip_counts, np.zeros(6))


def test_bad_commands_raise() -> None:
    act = Actuators(np.zeros(6), np.full(6, 6.0))
    with pytest.raises(ValueError):
        act.apply(np.array([1.0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(ValueError):
        act.apply(np.zeros(5))


def test_noise_statistics() -> None:
    """1e5 samples per component: mean 1e-3 and std 5e-3 within 3 standard errors."""
    n = 100_000
    mean, std = 1e-3, 5e-3
    sensor = PositionSensor(mean, std, np.random.default_rng(12345))
    samples = np.empty((n, 8))
    zero = np.zeros(8)
    for i in range(n):
        sensor.draw()
        samples[i] = sensor.measure(zero)
    se_mean = std / np.sqrt(n)
    se_std = std / np.sqrt(2.0 * (n - 1))
    assert np.all(np.abs(samples.mean(axis=0) - mean) < 3 * se_mean)
    assert np.all(np.abs(samples.std(axis=0, ddof=1) - std) < 3 * se_std)
    # components and ticks uncorrelated
    c = np.corrcoef(samples.T)
    assert np.max(np.abs(c - np.eye(8))) < 4 / np.sqrt(n)
    lag = np.corrcoef(samples[:-1, 0], samples[1:, 0])[0, 1]
    assert abs(lag) < 4 / np.sqrt(n)


def test_plant_noise_is_the_handed_in_stream(make_plant, params) -> None:
    """y_k - q_k is mean + std * z_k with z_k the k-th (8,) standard-normal draw of the generator."""
    plant = make_plant(params=params.with_overrides({'wind.enabled': False, 'environment.kind': 'none'}),
                       seed=7)
    ref = np.random.default_rng(7)
    u = plant.hover_input()
    for _ in range(200):
        y = plant.measure()
        np.testing.assert_array_equal(y, plant.measure())        # one sample per tick
        expected = plant.truth().q + (1e-3 + 5e-3 * ref.standard_normal(8))
        np.testing.assert_allclose(y, expected, rtol=0, atol=1e-15)
        plant.step(u)


def test_same_seed_same_samples_other_seed_differs(make_plant) -> None:
    def run(seed: int) -> np.ndarray:
        plant = make_plant(seed=seed)
        u = plant.hover_input()
        ys = []
        for _ in range(50):
            ys.append(plant.measure())
            plant.step(u)
        return np.array(ys)

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert np.all(a != c)


def test_noise_off_is_exact(make_plant) -> None:
    plant = make_plant()          # noise: false
    np.testing.assert_array_equal(plant.measure(), plant.truth().q)
    with pytest.raises(ValueError):
        PositionSensor(1e-3, 5e-3, None)     # noise on requires a generator
