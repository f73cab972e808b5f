"""filters.py: Q(s) = g/(s+g) (ZOH) and the velocity filter g_v s/(s+g_v)."""
import numpy as np
import pytest

from quadmanip_model.filters import LowPass, VelocityFilter
from quadmanip_model.params import ParameterError

DT = 1e-3


def test_lowpass_step_response_is_exact_at_sample_times():
    g = np.array([5.0, 60.0, 800.0])
    lp = LowPass(g, DT)
    x = np.ones(3)
    for k in range(1, 2001):
        y = lp.step(x)
        np.testing.assert_allclose(y, 1.0 - np.exp(-g * k * DT), rtol=0, atol=1e-13)


def test_lowpass_reset_and_scalar_bandwidth():
    lp = LowPass(10.0, DT, n=2)
    lp.reset([1.0, -1.0])
    y = lp.step(np.zeros(2))
    np.testing.assert_allclose(y, np.exp(-10 * DT) * np.array([1.0, -1.0]))
    assert lp.step(np.zeros(2)) is lp.output         # preallocated state array


def test_velocity_filter_recovers_ramp_slope():
    g = np.array([100.0, 20.0])
    vf = VelocityFilter(g, DT)
    slope = np.array([0.7, -2.0])
    q0 = np.array([0.3, 1.0])
    for k in range(4000):
        v = vf.step(q0 + slope * k * DT)
    np.testing.assert_allclose(v, slope, atol=1e-12)
    # exact from the first sample when reset with the slope
    vf.reset(q0, slope)
    for k in range(1, 50):
        np.testing.assert_allclose(vf.step(q0 + slope * k * DT), slope, atol=1e-12)


def test_velocity_filter_transient_matches_first_order_lag():
    """From rest, a ramp: v_k = slope (1 - a^k) (the ZOH-exact response to D_k = slope)."""
    g = 100.0
    vf = VelocityFilter(g, DT, n=1)
    vf.reset(np.zeros(1), 0.0)
    for k in range(1, 200):
        v = vf.step(np.array([2.0 * k * DT]))
        assert v[0] == pytest.approx(2.0 * (1 - np.exp(-g * DT * k)), abs=1e-12)


def test_velocity_filter_constant_input_no_jump():
    vf = VelocityFilter(50.0, DT, n=3)
    for _ in range(3):
        np.testing.assert_array_equal(vf.step(np.array([1.0, 2.0, 3.0])), np.zeros(3))


def test_filter_argument_validation():
    with pytest.raises(ParameterError):
        LowPass([1.0, -1.0], DT)
    with pytest.raises(ParameterError):
        LowPass([1.0, 2.0], DT, n=3)
    with pytest.raises(ParameterError):
        VelocityFilter(1.0, 0.0)
