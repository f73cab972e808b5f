"""The 8-DOF linearisation (real model + real controller code) that decided the gains."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_control.controller import Controller
from quadmanip_control.loop_analysis import (ClosedLoopLinearization, XChannelGains, linearize,
                                             step_response, x_channel_model)


def test_linearisation_predicts_the_nonlinear_response(params, hover_q):
    """A small initial pitch offset: the linear model and the nonlinear closed loop (controller code
    + Pinocchio plant integrated with RK4) agree."""
    pytest.importorskip('quadmanip_sim')
    from quadmanip_sim.plant import Plant
    quiet = params.with_overrides({'wind.enabled': False, 'environment.kind': 'none'})
    c = Controller(quiet)
    L = ClosedLoopLinearization(c, hover_q)
    x = np.zeros(L.n)
    x[4] = 1e-3                                   # theta offset of the plant
    q0 = hover_q.copy()
    q0[4] = 1e-3
    plant = Plant(quiet, {'noise': False})
    plant.reset(q0, np.zeros(8))
    c.set_state_vector(L.xc0)
    chi0 = c.kin.end_effector(hover_q)
    ref = (chi0, np.zeros(6), np.zeros(6))
    worst = 0.0
    for _ in range(600):
        u = c.step(plant.measure(), ref)
        plant.step(u)
        x = L.A @ x
        worst = max(worst, np.max(np.abs(plant.truth().q - hover_q - x[:8])))
    assert worst < 5e-5                           # vs a 1e-3 rad excitation


def test_chosen_gains_stable_with_margins_and_feasible_noise(params, hover_q):
    L = ClosedLoopLinearization(Controller(params), hover_q)
    s = L.summary()
    assert s.stable and s.max_re < -0.3
    m = L.input_margins(600)
    for j in range(4):
        assert m[j].gain_margin_db > 20 and m[j].phase_margin_deg > 45
    for j in (4, 5):
        assert m[j].gain_margin_db > 15 and m[j].phase_margin_deg > 25
    std = L.noise_std(5e-3)
    assert std[:4].max() < 1.2                    # rotor thrust noise [N] (hover 2.7-3.1 N, 0..6 N)
    assert std[4] < 0.2 and std[5] < 0.1          # servo torques [N m] (limits 0.7, 0.4)


@pytest.mark.parametrize('override', [
    dict(inversion='full'),                       # eq:qdd_des with the full J_zeta inverse
    dict(sigma_mode='measured'),                  # measured sigma in eq:xedot / eq:qdd_des
    dict(Mn_zeta=[0.02, 0.02, 2.0, 0.05, 0.01, 0.01], g_zeta=[1496, 1496, 15, 11.8, 3.9, 0.68],
         Mn_sigma=[0.05, 0.05], g_sigma=[7.5, 7.9], kp=[20, 20], kd=[20, 20], reference_bandwidth=0.0,
         sigma_mode='measured', inversion='full'),   # the paper read literally
])
def test_structural_alternatives_are_unstable(params, hover_q, override):
    L = ClosedLoopLinearization(Controller(params, **override), hover_q)
    assert not L.summary().stable


def test_x_channel_model_matches_paper_notes_instability():
    """paper-notes section 1, redone discretely with the real M: Kp = Kd = 20 is unstable."""
    p = XChannelGains(1.197, 0.02, 800.0, 0.0151, 0.05, 7.5, 20.0, 20.0, 20.0, 15.0, 11.74, 0.196)
    t, nx, nw = x_channel_model(p)
    A, *_ = linearize(t, nx, nw)
    assert np.max(np.abs(np.linalg.eigvals(A))) > 1.0
    y = step_response(t, nx, nw, 3, 100)
    assert y.shape == (100, 6)
