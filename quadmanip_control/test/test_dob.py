"""DOb (eq:tau, eq:sys_dis, eq:sys_eq_new, eq:ch_eq, eq:gi_gv) on the nominal decoupled plant."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_control.dob import DOb, check_bandwidth_condition
from quadmanip_control.loop_analysis import AxisGains, axis_model, ch_eq_poles, linearize

DT = 1e-3


def simulate_axis(M, Mn, g, gv, S, D, d, r, n_steps):
    """M ddq = tau - d (exact ZOH), DOb + PD outer loop a_des = S (r - q) - D dq_hat."""
    dob = DOb([Mn], [g], gv, DT)
    dob.reset(np.zeros(1))
    q, v = 0.0, 0.0
    out = []
    for _ in range(n_steps):
        dqh = dob.observe(np.array([q]))
        a_des = S * (r - q) - D * dqh[0]
        tau = dob.command(np.array([a_des]))[0]
        out.append((tau, q, dob.tau_dis_hat[0]))       # q of the sample this tick answers
        acc = (tau - d) / M
        q, v = q + DT * v + 0.5 * DT * DT * acc, v + DT * acc
    return np.array(out)


def test_disturbance_estimate_converges_and_loop_tracks():
    """Nominal plant M = M_n with a constant disturbance d: tau_dis_hat -> d, q -> r."""
    Mn, g, gv, d, r = 0.5, 20.0, 100.0, 1.7, 0.3
    y = simulate_axis(Mn, Mn, g, gv, 30.0, 25.0, d, r, 8000)
    assert abs(y[-1, 2] - d) < 1e-6 * max(1, d)
    assert abs(y[-1, 1] - r) < 1e-4          # slow pole S/D = 1.2 1/s after 8 s
    # and with an inertia mismatch (alpha = 0.5) the estimate absorbs (M - M_n) ddq as well
    y2 = simulate_axis(2 * Mn, Mn, g, gv, 30.0, 25.0, d, r, 10000)
    assert abs(y2[-1, 2] - d) < 1e-4 and abs(y2[-1, 1] - r) < 1e-4


def test_axis_model_reproduces_the_dob_class():
    """The analysis model (loop_analysis.axis_model) is the code, sample for sample."""
    p = AxisGains(M=0.8, Mn=0.3, g=40.0, gv=100.0, S=30.0, D=25.0, dt=DT)
    y_code = simulate_axis(p.M, p.Mn, p.g, p.gv, p.S, p.D, 0.0, 1.0, 3000)
    tick, nx, nw = axis_model(p)
    x = np.zeros(nx)
    w = np.array([0.0, 0.0, 1.0, 0.0])
    y_model = []
    for _ in range(3000):
        x, y = tick(x, w)
        y_model.append(y[:2])
    np.testing.assert_allclose(np.array(y_model), y_code[:, :2], atol=1e-10, rtol=1e-9)


@pytest.mark.parametrize('M,Mn,g', [(1.197, 2.0, 29.9), (1.197, 0.12, 5.0), (0.0158, 0.0075, 5.0),
                                    (0.00158, 0.0016, 10.0), (0.02351, 0.05, 23.5)])
def test_closed_loop_poles_match_eq_ch_eq(M, Mn, g):
    """Discrete DOb loop (no outer loop) vs eq:ch_eq s^2 + g_v s + alpha g g_v, z = exp(s dt)."""
    gv = 100.0
    tick, nx, nw = axis_model(AxisGains(M, Mn, g, gv, 0.0, 0.0, DT))
    A, *_ = linearize(tick, nx, nw)
    z = np.linalg.eigvals(A)
    z = z[(np.abs(z) > 1e-9) & (np.abs(z - 1.0) > 1e-9)]   # drop deadbeat delays and free integrators
    zc = np.exp(ch_eq_poles(Mn / M, g, gv) * DT)
    assert len(z) == 2
    for zci in zc:
        err = np.min(np.abs(z - zci)) / abs(1.0 - zci)
        assert err < 0.03, (z, zc)


def test_identified_natural_frequency_matches_eq_ch_eq():
    """Identify the inner-loop poles from a simulated response of the DOb class (velocity step of
    the disturbance, outer loop open): a least-squares AR(2) fit of the decaying velocity error."""
    M, Mn, g, gv = 1.0, 1.6, 31.0, 100.0      # alpha g = 49.6: eq:ch_eq zeta = 0.71
    dob = DOb([Mn], [g], gv, DT)
    dob.reset(np.zeros(1))
    q, v = 0.0, 0.0
    vs = []
    for k in range(600):
        dob.observe(np.array([q]))
        tau = dob.command(np.zeros(1))[0]
        d = 1.0 if k >= 10 else 0.0
        acc = (tau - d) / M
        q, v = q + DT * v + 0.5 * DT * DT * acc, v + DT * acc
        vs.append(v)
    v = np.array(vs[12:400]) - vs[-1]
    # v_k = a1 v_{k-1} + a2 v_{k-2}
    X = np.c_[v[1:-1], v[:-2]]
    a1, a2 = np.linalg.lstsq(X, v[2:], rcond=None)[0]
    z = np.roots([1.0, -a1, -a2])
    s = np.log(z.astype(complex)) / DT
    sc = ch_eq_poles(Mn / M, g, gv)
    np.testing.assert_allclose(np.sort(np.abs(s)), np.sort(np.abs(sc)), rtol=0.05)


def test_eq_gi_gv_violation_names_the_axis():
    M = [1.197, 1.197, 1.197, 0.0235, 0.00158, 0.000272]
    Mn = [0.02, 0.02, 2.0, 0.05, 0.01, 0.01]
    names = ['x', 'y', 'z', 'psi', 'theta1', 'theta2']
    with pytest.raises(ValueError, match="axis 'z'.*29.9"):
        check_bandwidth_condition(Mn, [800, 800, 40, 20, 5, 1], 100.0, M, names)
    with pytest.raises(ValueError, match="axis 'theta2'"):
        DOb(Mn, [800, 800, 20, 20, 5, 2], 100.0, DT, plant_inertia=M, names=names)
    alpha = check_bandwidth_condition(Mn, [800, 800, 29.9, 23.5, 7.8, 1.36], 100.0, M, names)
    np.testing.assert_allclose(alpha, np.array(Mn) / np.array(M))


def test_controller_refuses_the_old_bandwidths(params):
    from quadmanip_control.controller import Controller
    with pytest.raises(ValueError, match="eq:gi_gv violated on axis 'z'"):
        Controller(params, Mn_zeta=[0.02, 0.02, 2.0, 0.05, 0.01, 0.01], g_zeta=[800, 800, 40, 60, 60, 60])


def test_reset_holds_the_initial_estimate():
    dob = DOb([1.0, 2.0], [10.0, 3.0], 100.0, DT)
    d0 = np.array([11.7, -0.3])
    dob.reset(np.zeros(2), None, d0)
    for _ in range(50):
        tau = dob.step(np.zeros(2), np.zeros(2))
    np.testing.assert_allclose(tau, d0, atol=1e-12)
    np.testing.assert_allclose(dob.tau_dis_hat, d0, atol=1e-12)


def test_state_vector_round_trip():
    dob = DOb([1.0], [10.0], 100.0, DT)
    dob.reset(np.zeros(1))
    for k in range(20):
        dob.step(np.array([0.01 * k]), np.array([1.0]))
    x = dob.state_vector()
    t1 = dob.step(np.array([0.3]), np.array([0.5])).copy()
    dob.set_state_vector(x)
    t2 = dob.step(np.array([0.3]), np.array([0.5])).copy()
    np.testing.assert_allclose(t1, t2, atol=1e-14)
