"""eq:ufinal: u = B6^-1 [tau_zeta(3,4); tau_sigma; tau_zeta(5,6)], saturation reported, not clipped."""
from __future__ import annotations

import numpy as np

from quadmanip_model.input_map import InputMap, hover_input
from quadmanip_control.allocation import Allocator, allocate, stack_b6_rhs


def test_allocation_solves_b6(params):
    imap = InputMap(params.robot)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(0, 0.2, 8)
        tz = rng.normal(0, 1, 6)
        tz[2] += 12.0
        ts = rng.normal(0, 0.1, 2)
        u = allocate(imap, q, tz, ts)
        np.testing.assert_allclose(imap.B6(q) @ u, stack_b6_rhs(tz, ts), atol=1e-10)
        tau = imap.B(q) @ u
        np.testing.assert_allclose(tau[[2, 3, 6, 7]], tz[2:6], atol=1e-10)
        np.testing.assert_allclose(tau[[4, 5]], ts, atol=1e-10)


def test_hover(params):
    imap = InputMap(params.robot)
    W = params.robot.total_mass * params.robot.gravity
    u = allocate(imap, np.zeros(8), np.array([0, 0, W, 0, 0, 0.0]), np.zeros(2))
    np.testing.assert_allclose(u, hover_input(params, imap), atol=1e-12)


def test_would_be_saturation_is_counted_not_clipped(params):
    imap = InputMap(params.robot)
    al = Allocator(imap, np.r_[np.zeros(4), -0.7, -0.4], np.r_[np.full(4, 6.0), 0.7, 0.4])
    u = al.step(np.zeros(8), np.array([0, 0, 40.0, 0, 0, 1.0]), np.zeros(2)).copy()
    assert np.all(u[:4] > 6.0) and u[5] == 1.0           # nothing clipped
    assert al.saturated[:4].all() and al.saturated[5]
    assert al.would_clip_high.tolist() == [1, 1, 1, 1, 0, 1]
    al.step(np.zeros(8), np.array([0, 0, 11.7, 0, 0, 0.0]), np.zeros(2))
    assert not al.saturated.any() and al.would_clip_high.sum() == 5
