"""State-variable filter of the estimator (quadmanip_estimation.state_filter)."""

from __future__ import annotations

import numpy as np
import pytest

from quadmanip_estimation.state_filter import StateVariableFilter

DT = 1e-3


def test_states_are_derivatives_and_lag_compensation_is_exact_for_quadratics():
    g = np.array([5.0, 10.0])
    f = StateVariableFilter(g, DT, 2, order=3)
    c = np.array([[1.0, 0.5, 0.3], [-2.0, 1.0, -0.7]])       # u_i(t) = c0 + c1 t + c2 t^2
    qh, vh = np.empty(2), np.empty(2)
    f.reset(c[:, 0])
    for k in range(6000):
        t = k * DT
        u = c[:, 0] + c[:, 1] * t + c[:, 2] * t * t
        x = f.step(u)
    # after the transient the SVF states are (W u, s W u, s^2 W u); s^2 W u -> 2 c2 (W has unit DC gain)
    assert np.allclose(x[2], 2 * c[:, 2], rtol=1e-3)
    f.compensated(qh, vh)
    t_mid = 6000 * DT - 0.5 * DT     # ZOH: the state refers to the held input, half a sample late
    assert np.allclose(qh, c[:, 0] + c[:, 1] * t_mid + c[:, 2] * t_mid**2, atol=1e-5)
    assert np.allclose(vh, c[:, 1] + 2 * c[:, 2] * t_mid, atol=1e-3)

def test_noise_levels_match_the_continuous_formulas():
    """White noise sigma at 1 kHz: std(s W q) = sigma sqrt(dt g^3 / 16), std(s^2 W q) =
    sigma sqrt(3 dt g^5 / 16) for W = g^3/(s+g)^3 (paper-notes section 2 in numbers)."""
    rng = np.random.default_rng(0)
    g, sigma, n = 10.0, 5e-3, 100_000
    f = StateVariableFilter(g, DT, 1, 3)
    f.reset(np.zeros(1))
    X = np.empty((n, 3))
    u = np.empty(1)
    for k in range(n):
        u[0] = sigma * rng.standard_normal()
        X[k] = f.step(u)[:, 0]
    sd = X[2000:].std(axis=0)
    assert sd[1] == pytest.approx(sigma * np.sqrt(DT * g**3 / 16), rel=0.1)
    assert sd[2] == pytest.approx(sigma * np.sqrt(3 * DT * g**5 / 16), rel=0.1)


def test_rejects_bad_settings():
    with pytest.raises(ValueError, match='svf_bandwidth'):
        StateVariableFilter(-1.0, DT, 3)
    with pytest.raises(ValueError, match='svf_order'):
        StateVariableFilter(1.0, DT, 3, order=0)
