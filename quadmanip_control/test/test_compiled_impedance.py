"""The compiled impedance stage tick (compiled_impedance.tick) against ImpedanceStage's Python path."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_model import compiled

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason='numba not importable')

Q0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.2, 0.3])


def _observable(st):
    """Everything an ImpedanceStage tick writes that anything reads, and its counters."""
    vec = np.concatenate([st.ddzeta_des, st.ddchi_des, st.chi_e, st.dchi_e, st.dq_hat, st.dq_quad, st.q_fb,
                          st.dq_fb, st.dq_quad_fb, st.sigma_s, st.ddsigma, st.state_vector(), st.law.error,
                          st.law.derror, st.t2j.ddzeta_des, st.t2j.J_used.ravel(), [st.t2j.s_min],
                          st.smoother.out, st.smoother.dout])
    counts = (st.faults, st.last_fault, st.status, st.t2j.singular, st.t2j.singular_count)
    return vec, counts


@pytest.mark.parametrize('sigma_mode', ['smoothed', 'measured'])
@pytest.mark.parametrize('inversion', ['decoupled', 'full'])
def test_compiled_tick_equals_python_tick(controller_pair, sigma_mode, inversion) -> None:
    """From the same state, each tick gives the same outputs, state and counters (to round-off),
    over random measurements, references (angle errors that wrap) and wrench estimates, with a
    damping threshold that makes some ticks take the damped inverse; the stale and non-finite
    inputs in between are chosen in Python for both, and the stale-measurement ticks hold."""
    py, cc = controller_pair(Q0, 'impedance', sigma_mode=sigma_mode, inversion=inversion,
                             jacobian_damping_threshold=0.3)
    rng = np.random.default_rng(8)
    chi0 = py.kin.end_effector(Q0)
    worst = 0.0
    for k in range(600):
        cc.impedance.set_state_vector(py.impedance.state_vector())   # one tick from the same state
        q = Q0 + rng.normal(0, [0.05, 0.05, 0.05, 0.3, 0.1, 0.1, 0.4, 0.4])
        chi_r = chi0 + rng.normal(0, 0.1, 6)
        chi_r[3] += math.pi * (k % 3 == 0)             # yaw errors near +-pi: the wrap
        ref = (chi_r, rng.normal(0, 0.2, 6), rng.normal(0, 0.5, 6))
        F = rng.normal(0, 2.0, 6)
        dds = rng.normal(0, 5.0, 2)
        stale = k % 37 == 5
        if k % 41 == 7:
            ref = None                                  # reference stale
        elif k % 41 == 8:
            ref = (np.full(6, math.nan), ref[1], ref[2])
        if k % 43 == 9:
            F = np.full(6, math.inf)
        q_in = None if k % 47 == 10 else q
        if k % 53 == 11:
            q_in = q.copy()
            q_in[2] = math.nan                          # predicted from q_last and dq_hat
        for c in (py, cc):
            c.impedance.step(q_in, ref, F, dds, estimate_stale=stale)
        a, ca = _observable(py.impedance)
        b, cb = _observable(cc.impedance)
        assert ca == cb, k
        worst = max(worst, float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(a)))))
    assert worst < 1e-11
    s = py.impedance
    assert 0 < s.t2j.singular_count < 600          # both branches of the damped inverse
    assert s.faults > 0


def test_compiled_euler_singular_tick_holds(controller_pair) -> None:
    """At the end-effector pitch theta_e = 90 deg (base pitch 90 deg, arm straight) both paths hold
    the last ddzeta_des, count the fault and write the same chi_e."""
    py, cc = controller_pair(Q0, 'impedance')
    q = np.zeros(8)
    q[4] = math.pi / 2
    ref = (py.kin.end_effector(Q0), np.zeros(6), np.zeros(6))
    for c in (py, cc):
        c.impedance.reset(q, ref)              # the sigma smoother starts at q's sigma: q_fb = q
        c.impedance.ddzeta_des[:] = 1.5        # what must be held
        c.impedance.step(q, ref, np.zeros(6))
    a, ca = _observable(py.impedance)
    b, cb = _observable(cc.impedance)
    assert ca == cb
    assert py.impedance.last_fault == 'end-effector Euler angles singular'
    assert np.all(cc.impedance.ddzeta_des == 1.5)
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
