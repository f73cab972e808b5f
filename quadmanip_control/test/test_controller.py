"""The whole cycle (ImpedanceStage -> DObStage): hover equilibrium, NaN policy, explicit state."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_control.controller import Controller


@pytest.fixture
def ctrl(params, hover_q):
    c = Controller(params)
    c.reset(hover_q)
    return c


def _ref(c, q):
    chi = c.kin.end_effector(q)
    return chi, np.zeros(6), np.zeros(6)


def test_hover_equilibrium(ctrl, hover_q):
    ref = _ref(ctrl, hover_q)
    for _ in range(100):
        u = ctrl.step(hover_q, ref)
    np.testing.assert_allclose(u, ctrl.u_hover, atol=1e-9)
    np.testing.assert_allclose(ctrl.dob.tau[[2, 3, 4, 5, 6, 7]], [ctrl.params.robot.weight, 0, 0, 0, 0, 0], atol=1e-9)
    assert ctrl.faults == 0


@pytest.mark.parametrize('bad', [np.nan, np.inf, -np.inf])
def test_non_finite_measurement_never_gives_nan(ctrl, hover_q, bad):
    ref = _ref(ctrl, hover_q)
    rng = np.random.default_rng(3)
    for k in range(300):
        q = hover_q + rng.normal(0, 5e-3, 8)
        if 100 <= k < 110:
            q[k % 8] = bad
        if k == 150:
            q[:] = bad
        u = ctrl.step(q, ref)
        assert np.all(np.isfinite(u))
    assert ctrl.impedance.faults == 11 and ctrl.dob.faults == 11


def test_non_finite_reference_wrench_and_acceleration(ctrl, hover_q):
    ref = _ref(ctrl, hover_q)
    for _ in range(10):
        ctrl.step(hover_q, ref)
    u_safe = ctrl.dob.u_safe.copy()
    bad_ref = (np.full(6, np.nan), np.zeros(6), np.zeros(6))
    u = ctrl.step(hover_q, bad_ref)
    assert np.all(np.isfinite(u)) and ctrl.impedance.faults == 1
    u = ctrl.step(hover_q, ref, F_e_hat=np.array([np.inf, 0, 0, 0, 0, 0]))
    assert np.all(np.isfinite(u)) and ctrl.impedance.faults == 2
    # DOb stage alone: a NaN ddzeta_des holds the last safe u
    u = ctrl.dob.step(hover_q, np.full(6, np.nan))[0]
    np.testing.assert_allclose(u, u_safe, atol=1e-9)
    assert ctrl.dob.faults == 1 and ctrl.dob.last_fault == 'ddzeta_des not finite'
    u = ctrl.step(hover_q, ref)
    assert np.all(np.isfinite(u))


def test_wrong_shapes_are_faults_not_crashes(ctrl, hover_q):
    ref = _ref(ctrl, hover_q)
    ctrl.step(hover_q, ref)
    u = ctrl.step(np.zeros(3), ref)
    assert np.all(np.isfinite(u)) and ctrl.faults >= 2
    u = ctrl.dob.step(hover_q, np.zeros(4))[0]
    assert np.all(np.isfinite(u))


def test_state_vector_round_trip(ctrl, hover_q):
    ref = _ref(ctrl, hover_q)
    rng = np.random.default_rng(0)
    for _ in range(50):
        ctrl.step(hover_q + rng.normal(0, 1e-3, 8), ref)
    x = ctrl.state_vector().copy()
    qn = hover_q + rng.normal(0, 1e-3, 8)
    u1 = ctrl.step(qn, ref).copy()
    for _ in range(7):
        ctrl.step(hover_q, ref)
    ctrl.set_state_vector(x)
    u2 = ctrl.step(qn, ref).copy()
    np.testing.assert_allclose(u1, u2, atol=1e-12)


def test_outputs_for_the_estimator(ctrl, hover_q):
    """tau (8) = B(q) sat(u): the generalized force the actuators deliver."""
    ref = _ref(ctrl, hover_q)
    ctrl.step(hover_q, ref)
    tau = ctrl.dob.tau
    expected = ctrl.input_map.B(hover_q) @ np.clip(ctrl.dob.u, ctrl.dob.u_min, ctrl.dob.u_max)
    # to round-off of the largest component: the compiled stage sums B sat(u) in its own order, so a
    # component that is zero in exact arithmetic comes out as +-1e-17 either way
    np.testing.assert_allclose(tau, expected, rtol=1e-12, atol=1e-14 * np.abs(expected).max())
    assert ctrl.dob.tau_dis_hat.shape == (8,)
