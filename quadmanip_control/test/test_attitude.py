"""eq:sigmad (sign convention against the real input map), eq:K_sig, the prefilter, and the
bandwidth hierarchy "attitude faster than position"."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_model.input_map import InputMap, hover_input
from quadmanip_control.attitude import AttitudePD, ReferenceFilter, SigmaReference, sigma_reference
from quadmanip_control.loop_analysis import (XChannelGains, attitude_model, bandwidth_3db, linearize,
                                             summarize, x_channel_model)

DT = 1e-3


def test_positive_pitch_accelerates_plus_x_and_roll_minus_y(params):
    imap = InputMap(params.robot)
    u = hover_input(params, imap)
    q = np.zeros(8)
    q[4] = 0.1
    assert (imap.B(q) @ u)[0] > 0          # +theta -> +x force
    q[4], q[5] = 0.0, 0.1
    assert (imap.B(q) @ u)[1] < 0          # +phi -> -y force


@pytest.mark.parametrize('psi', [0.0, 0.7, -2.3])
def test_sigmad_inverts_input_map(params, psi):
    """d(world x, y force)/d(theta, phi) at level hover = tau_z [[c, s], [s, -c]]; eq:sigmad applied to
    that force returns (theta, phi) exactly (the matrix is its own inverse)."""
    imap = InputMap(params.robot)
    u = hover_input(params, imap)
    q = np.zeros(8)
    q[3] = psi
    tau_z = (imap.B(q) @ u)[2]
    h = 1e-6
    J = np.zeros((2, 2))
    for j, i in enumerate((4, 5)):
        qp, qm = q.copy(), q.copy()
        qp[i] += h
        qm[i] -= h
        J[:, j] = ((imap.B(qp) @ u)[0:2] - (imap.B(qm) @ u)[0:2]) / (2 * h)
    c, s = math.cos(psi), math.sin(psi)
    np.testing.assert_allclose(J, tau_z * np.array([[c, s], [s, -c]]), atol=1e-6)
    sig = np.array([0.02, -0.03])
    F = J @ sig
    tz = np.array([F[0], F[1], tau_z, 0, 0, 0])
    np.testing.assert_allclose(sigma_reference(tz, psi), sig, atol=1e-9)


def test_sigma_reference_floor_and_tilt_limit():
    sr = SigmaReference(min_thrust=0.5, max_tilt=0.3)
    out = sr.step(np.array([1.0, 0.0, 0.0, 0, 0, 0]), 0.0)
    assert np.all(np.isfinite(out)) and sr.thrust_floor_count == 1
    assert abs(out[0]) <= 0.3 and sr.tilt_limit_count == 1


def test_attitude_pd_formula():
    pd = AttitudePD([800.0, 400.0], [40.0, 20.0])
    out = pd.step(np.array([0.1, -0.2]), np.array([0.05, 0.0]), np.array([0.5, -1.0]))
    np.testing.assert_allclose(out, [800 * 0.05 - 40 * 0.5, 400 * -0.2 + 20 * 1.0])
    np.testing.assert_allclose(pd.damping_ratio(), [40 / (2 * math.sqrt(800)), 20 / (2 * math.sqrt(400))])


def test_reference_filter_step_response():
    f = ReferenceFilter(40.0, DT, 1)
    f.reset(np.zeros(1))
    y = np.array([f.step(np.ones(1))[0] for _ in range(400)])
    t = np.arange(400) * DT
    exact = 1 - np.exp(-40 * t) * (1 + 40 * t)       # w^2/(s+w)^2 step response, sampled
    np.testing.assert_allclose(y, exact, atol=1e-12)
    off = ReferenceFilter(0.0, DT, 2)
    np.testing.assert_allclose(off.step(np.array([1.0, 2.0])), [1.0, 2.0])


def _bandwidths(params, kp, kd, Mn_th=None, g_th=None, wr=None):
    from quadmanip_control.controller import ControllerConfig
    from quadmanip_model.dynamics import Dynamics
    cfg = ControllerConfig.from_params(params)
    q0 = np.zeros(8)
    M = np.diag(Dynamics(params.robot).mass_matrix(q0))
    Mn_th = cfg.Mn_sigma[0] if Mn_th is None else Mn_th
    g_th = cfg.g_sigma[0] if g_th is None else g_th
    wr = cfg.reference_bandwidth if wr is None else wr
    t, nx, nw = attitude_model(M[4], Mn_th, g_th, kp, kd, 0.196, cfg.gv, DT)
    A, B, C, D = linearize(t, nx, nw)
    bw_att = bandwidth_3db(A, B[:, 2], C[1], D[1, 2], DT) if summarize(A, DT).stable else float('nan')
    p = XChannelGains(M[0], cfg.Mn_zeta[0], cfg.g_zeta[0], M[4], Mn_th, g_th, kp, kd, cfg.S[0], cfg.D[0],
                      M[0] * params.robot.gravity, 0.196, cfg.gv, DT, wr)
    t, nx, nw = x_channel_model(p)
    A, B, C, D = linearize(t, nx, nw)
    s = summarize(A, DT)
    bw_x = bandwidth_3db(A, B[:, 3], C[1], D[1, 3], DT) if s.stable else float('nan')
    return bw_att, bw_x, s


def test_attitude_loop_faster_than_position_loop(params):
    """Chosen gains: closed-loop -3 dB bandwidth of theta_r -> theta (PD + sigma DOb) is more than 5x
    that of x_r -> x through the whole x channel (which is stable)."""
    kp, kd = params.control.attitude.kp[0], params.control.attitude.kd[0]
    bw_att, bw_x, s = _bandwidths(params, kp, kd)
    assert s.stable
    assert bw_att > 5.0 * bw_x, (bw_att, bw_x)
    assert kp / kd == pytest.approx(20.0)          # the Table's "K_p / K_d = 20" as a ratio


def test_literal_table_attitude_gains_are_slower_than_position(params):
    """Kp = Kd = 20 (the Table read literally): attitude bandwidth ~1 rad/s, below the x impedance
    (S = 20, D = 15: poles 1.5 and 13.5 rad/s) -- and the x channel is unstable."""
    bw_att, _, s = _bandwidths(params, 20.0, 20.0, Mn_th=0.05, g_th=7.5, wr=0.0)
    assert bw_att < 1.5
    assert not s.stable
