"""ContactEstimator on data generated from the model (quadmanip_model): tau = M ddq + C dq + G + tau_l
+ tau_w along a smooth helix-like trajectory (test/synthetic.py), with a known h."""

from __future__ import annotations

import importlib.util
import math
import pathlib
import sys

import numpy as np
import pytest

pytest.importorskip('quadmanip_model.regressor')

from quadmanip_model.kinematics import Kinematics  # noqa: E402
from quadmanip_model.params import ParameterError, Params  # noqa: E402
from quadmanip_model.regressor import Regressor  # noqa: E402

from quadmanip_estimation.estimator import ContactEstimator  # noqa: E402


def _load_synthetic():
    # pytest.ini uses --import-mode=importlib: test/ is not on sys.path, load the helper by path
    name = 'quadmanip_estimation_test_synthetic'
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, pathlib.Path(__file__).with_name('synthetic.py'))
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


generate = _load_synthetic().generate

PAPER_BOUNDS = np.array([0.03, 0.03, 0.005, 0.0015, 0.007, 0.007])   # x y z psi theta phi, after 3 s


@pytest.fixture(scope='module')
def model():
    p = Params.load()
    return p, Regressor(p.robot), Kinematics(p.robot)


def _data(model, S, D, T):
    p, reg, kin = model
    h = reg.h_true(None, S, D, p.wind.coefficients)
    return h, list(generate(reg, kin, lambda t: h, T))


@pytest.fixture(scope='module')
def wind_only(model):
    return _data(model, np.zeros(6), np.zeros(6), 15.0)


@pytest.fixture(scope='module')
def contact(model):
    return _data(model, np.full(6, 0.1), np.full(6, 0.01), 20.0)


def _run(model, data, noise_seed=None, **overrides):
    p, reg, kin = model
    est = ContactEstimator(p, regressor=reg, kinematics=kin, **overrides)
    rng = None if noise_seed is None else np.random.default_rng(noise_seed)
    F, E = [], []
    for s in data:
        q = s.q if rng is None else s.q + rng.normal(p.sensors.noise_mean, p.sensors.noise_std, 8)
        Fh = est.step(q, s.tau)
        F.append(Fh.copy())
        E.append(Fh - s.F_e)
    return est, np.abs(np.array(F)), np.abs(np.array(E))


@pytest.mark.parametrize('inertial, torque_tol', [('none', 2e-3), ('all', 2e-2)])
def test_wind_is_not_mistaken_for_contact(model, wind_only, inertial, torque_tol, capsys):
    """No contact (S_c = D_c = 0), wind on, no noise: F_e_hat -> 0 and the wind parameters -> truth.
    Estimating the 24 rigid-body parameters too ('all') leaves larger tilt-torque errors at 10..15 s
    (slow identification of 40 parameters with a 1 s memory)."""
    p, reg, _ = model
    h, data = wind_only
    # input_effectiveness needs known rigid-body parameters (with 'all', c is the overall scale of h)
    est, F, _ = _run(model, data, inertial_parameters=inertial, input_effectiveness=(inertial == 'none'))
    late = F[10000:].max(axis=0)
    with capsys.disabled():
        print(f'\n[{inertial}] max |F_e_hat| over 10..15 s, wind only: {np.array2string(late, precision=5)}'
              f'; wind {np.array2string(est.wind, precision=4)} (true {np.array2string(h[reg.sl_w], precision=4)})')
    assert np.all(late[:3] < 5e-3) and np.all(late[3:] < torque_tol)
    assert np.allclose(est.wind, h[reg.sl_w], rtol=0.05, atol=2e-3)
    assert est.skipped == 0


def test_without_wind_columns_the_wind_appears_as_contact(model, wind_only):
    """The counter-check: if the wind is not in the regression, it is mistaken for contact."""
    _, data = wind_only
    _, F, _ = _run(model, data, estimate_wind=False)
    assert F[10000:, :2].max() > 0.02


def test_contact_parameters_identified_without_noise(model, contact):
    p, reg, _ = model
    h, data = contact
    est, _, E = _run(model, data)
    hl = est.h[reg.sl_l]
    assert np.allclose(hl[:6], 0.1, rtol=0.02)
    assert np.allclose(hl[6:], 0.01, rtol=0.2)       # damping: weakly excited (dchi_e ~ 0.1)
    assert np.all(E[15000:].max(axis=0) < 0.1 * PAPER_BOUNDS)


@pytest.mark.parametrize('input_effectiveness', [False, True])
def test_noisy_measurements_against_the_paper_bounds(model, contact, input_effectiveness, capsys):
    """q + N(1e-3, 5e-3): max |F_e_hat - F_e| after 8 s. Without the input-effectiveness column x, y,
    tilt, yaw meet the paper's bounds on this trajectory; z does not (about 1.6x, damping D_z poorly
    excited in a 1 s memory). With it (the default, for the actuator loss) z pays for the c-S_z
    trade: measured 0.044 N (8.8x), asserted below 10x; see docs/deviations.md "End to end"."""
    _, data = contact
    est, _, E = _run(model, data, noise_seed=0, input_effectiveness=input_effectiveness)
    after3 = E[3000:].max(axis=0)
    after8 = E[8000:].max(axis=0)
    with capsys.disabled():
        print(f'\nnoisy q (input_effectiveness {input_effectiveness}): max |F_e error| after 3 s '
              f'{np.array2string(after3, precision=4)}, after 8 s {np.array2string(after8, precision=4)}; '
              f'paper {PAPER_BOUNDS}')
    assert np.all(after8[[0, 1, 3, 4, 5]] < PAPER_BOUNDS[[0, 1, 3, 4, 5]])
    assert after8[2] < (10 if input_effectiveness else 3) * PAPER_BOUNDS[2]
    assert est.skipped == 0


def test_naive_differentiation_fails_under_noise(model, contact):
    """Baseline: q raw, first-order velocity filter at g_v = 100 rad/s, tau raw -> unusable."""
    _, data = contact
    _, _, E = _run(model, data[:8000], noise_seed=0, regression_filter='naive')
    assert E[5000:].max() > 10 * PAPER_BOUNDS.max()


def test_dob_target_equals_applied_target_for_an_ideal_dob(model, contact):
    """target "dob": W[tau_dis_hat] + M_n a_bar equals W[tau] when tau_dis_hat = tau - M_n ddq."""
    p, reg, kin = model
    _, data = contact
    a = ContactEstimator(p, regressor=reg, kinematics=kin)
    b = ContactEstimator(p, regressor=reg, kinematics=kin, target='dob')
    Mn = np.zeros(8)
    Mn[[0, 1, 2, 3, 6, 7]] = p.control.dob.zeta_nominal_inertia
    Mn[[4, 5]] = p.control.dob.sigma_nominal_inertia
    for s in data[:4000]:
        Fa = a.step(s.q, s.tau)
        Fb = b.step(s.q, s.tau, s.tau - Mn * s.ddq)
    assert np.allclose(Fa, Fb, atol=2e-3)


def test_non_finite_measurement_is_skipped_and_recovers(model, contact):
    p, reg, kin = model
    _, data = contact
    est = ContactEstimator(p, regressor=reg, kinematics=kin)
    for s in data[:3000]:
        est.step(s.q, s.tau)
    h_before = est.h.copy()
    q_bad = data[3000].q.copy()
    q_bad[4] = np.nan
    est.step(q_bad, data[3000].tau)
    est.step(data[3001].q, np.full(8, np.inf))
    assert est.skipped == 2 and not est.accepted
    assert np.array_equal(est.h, h_before)
    for s in data[3002:6000]:
        est.step(s.q, s.tau)
    assert est.accepted and np.all(np.isfinite(est.F_e_hat)) and est.skipped == 2


def test_bad_settings_name_the_key(model):
    p, reg, kin = model
    with pytest.raises(ParameterError, match='estimation.svf_bandwidth'):
        ContactEstimator(p, regressor=reg, kinematics=kin, svf_bandwidth=-1.0)
    with pytest.raises(ParameterError, match='estimation.regression_filter'):
        ContactEstimator(p, regressor=reg, kinematics=kin, regression_filter='kalman')
    with pytest.raises(ParameterError, match='estimation.svf_order'):
        ContactEstimator(p, regressor=reg, kinematics=kin, svf_order=2)


def _run_input_loss(model, data, kappa, t_step, **overrides):
    """The actuators deliver kappa x the nominal input from t_step on: the estimator's target B u
    (nominal) is then tau_true / kappa."""
    p, reg, kin = model
    est = ContactEstimator(p, regressor=reg, kinematics=kin, **overrides)
    E, c = [], []
    for s in data:
        scale = 1.0 / kappa if s.t >= t_step else 1.0
        E.append(est.step(s.q, s.tau * scale) - s.F_e)
        c.append(est.h[-1] if est.n_h > reg.n_h else 0.0)
    return est, np.abs(np.array(E)), np.array(c)


@pytest.fixture(scope='module')
def contact_30s(model):
    return _data(model, np.full(6, 0.1), np.full(6, 0.01), 30.0)


def test_input_effectiveness_column_absorbs_an_actuator_loss(model, contact_30s, capsys):
    """A 10 % actuator loss at 10 s (the paper's uncertainty step, input side): with nominal rigid-body
    parameters and no input-effectiveness column the FTRLS can only explain the missing 0.1 B u as
    contact; with the column (estimation.input_effectiveness) c -> 1 - kappa and the contact estimate
    comes back to the paper's accuracy. Noise-free data; c overshoots first (0.34) and settles in ~8 s,
    the trade of c against S_z being weakly excited on this trajectory."""
    p, reg, _ = model
    _, data = contact_30s
    est, E_c, c = _run_input_loss(model, data, 0.9, 10.0, input_effectiveness=True)
    _, E_0, _ = _run_input_loss(model, data, 0.9, 10.0, input_effectiveness=False)
    late = slice(21000, None)                     # 11 s after the step
    with capsys.disabled():
        print(f"\nactuator loss 10 %: c(30 s) {c[-1]:.5f}; max |F_e error| 21-30 s with c "
              f"{np.array2string(E_c[late].max(axis=0), precision=5)}, without {np.array2string(E_0[late].max(axis=0), precision=4)}")
    assert est.n_h == reg.n_h + 1
    assert abs(c[-1] - 0.1) < 1e-3, c[-1]
    assert np.all(E_c[late].max(axis=0) < PAPER_BOUNDS), E_c[late].max(axis=0)
    assert E_0[late, 2].max() > 10 * PAPER_BOUNDS[2]   # without it z is wrong (the paper-scenario failure)
    # The cost, before the step: c is not exactly 0 (measured 1.07e-3, the SVF's commutator error,
    # below 2 % of the loss to detect) and it trades against S_z: z is 7.5e-3 N at 8-10 s (without the
    # column < 5e-4 N), the other axes stay inside the paper's bounds.
    assert np.abs(c[5000:10000]).max() < 0.02 * 0.1
    pre = E_c[8000:10000].max(axis=0)
    assert np.all(pre[[0, 1, 3, 4, 5]] < PAPER_BOUNDS[[0, 1, 3, 4, 5]]), pre
    assert pre[2] < 2 * PAPER_BOUNDS[2], pre


def test_input_effectiveness_with_estimated_inertia_is_refused(model):
    p, reg, kin = model
    with pytest.raises(ParameterError, match="estimation.input_effectiveness.*inertial_parameters.*'all'"):
        ContactEstimator(p, regressor=reg, kinematics=kin, inertial_parameters='all')
    est = ContactEstimator(p, regressor=reg, kinematics=kin, inertial_parameters='all', input_effectiveness=False)
    assert est.n_h == reg.n_h


def test_block_forgetting_scale_sets_the_rate_of_each_parameter_block(model):
    """estimation.block_forgetting_scale = [contact, wind, c] (docs/deviations.md "End to end"): the
    multipliers reach the FTRLS per estimated parameter; [1, 1, 1] (the default) is the paper's single
    rate, bit for bit."""
    p, reg, kin = model
    np.testing.assert_array_equal(p.estimation.block_forgetting_scale, [1.0, 1.0, 1.0])
    assert ContactEstimator(p, regressor=reg, kinematics=kin).ftrls.rate_scale is None
    # estimated (inertial_parameters 'none'): contact S (6), D (6), wind (4), c
    est = ContactEstimator(p, regressor=reg, kinematics=kin, block_forgetting_scale=[0.1, 1.0, 5.0])
    np.testing.assert_array_equal(est.ftrls.rate_scale, [0.1] * 12 + [1.0] * 4 + [5.0])
    est = ContactEstimator(p, regressor=reg, kinematics=kin, block_forgetting_scale=[0.5, 2.0, 3.0],
                           input_effectiveness=False)
    np.testing.assert_array_equal(est.ftrls.rate_scale, [0.5] * 12 + [2.0] * 4)
    q = p.with_overrides({'estimation.block_forgetting_scale': [0.1, 1.0, 5.0]})
    est = ContactEstimator(q, regressor=reg, kinematics=kin)
    np.testing.assert_array_equal(est.ftrls.rate_scale, [0.1] * 12 + [1.0] * 4 + [5.0])
    for bad in ([1.0, 1.0], [1.0, -0.1, 1.0], 'fast', [1.0, math.inf, 1.0]):
        with pytest.raises(ParameterError, match='estimation.block_forgetting_scale'):
            ContactEstimator(p, regressor=reg, kinematics=kin, block_forgetting_scale=bad)


def test_block_forgetting_against_the_single_rate_on_an_actuator_loss(model, contact_30s, capsys):
    """The synthetic 10 % actuator loss at 10 s (as above) with a slow contact block and a fast c
    ([0.1, 1, 5]) against the paper's single rate ([1, 1, 1], default). What it buys: right after the
    step (10-13 s) the z contact estimate is closer to the truth and c overshoots less. What it costs
    (why it is not the default): the near-constant z contact force is read as input loss, so c ends
    biased and late z is worse than with the single rate."""
    _, data = contact_30s
    _, E_b, c_b = _run_input_loss(model, data, 0.9, 10.0, block_forgetting_scale=[0.1, 1.0, 5.0])
    _, E_u, c_u = _run_input_loss(model, data, 0.9, 10.0)
    w, late = slice(10000, 13000), slice(21000, None)
    with capsys.disabled():
        print(f"\nactuator loss 10 %, 10-13 s: max |F_z error| {E_b[w, 2].max():.4f} N (per-block) vs "
              f"{E_u[w, 2].max():.4f} N (single rate); max c {c_b[w].max():.4f} vs {c_u[w].max():.4f}; "
              f"21-30 s: max |F_z error| {E_b[late, 2].max():.4f} vs {E_u[late, 2].max():.4f} N, "
              f"c(30 s) {c_b[-1]:.5f} vs {c_u[-1]:.5f}")
    assert E_b[w, 2].max() < E_u[w, 2].max()
    assert c_b[w].max() < c_u[w].max()
    assert abs(c_b[-1] - 0.1) > abs(c_u[-1] - 0.1)
    assert E_b[late, 2].max() > E_u[late, 2].max()


def test_catch_up_keeps_the_filters_time_base(model):
    """Realtime: an estimator that computes every third tick and catches up over the two it missed
    has the state-variable filter outputs of one that computed every tick (a ramp in x, the target
    constant: the interpolation is then exact); one that does not catch up sees the ramp three
    times too fast."""
    p = Params.load()
    every, gapped, plain = ContactEstimator(p), ContactEstimator(p), ContactEstimator(p)
    dt = every.dt
    q0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0, 1.7])
    v = np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    tau = np.array([0.0, 0.0, 12.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    gap = 3
    for k in range(0, 601):
        q = q0 + v * (k * dt)
        every.step(q, tau, tau)
        if k % gap == 0:
            if k:
                assert gapped.catch_up(q, gap) == gap - 1
            gapped.step(q, tau, tau)
            plain.step(q, tau, tau)
    assert gapped.ticks == every.ticks
    np.testing.assert_allclose(gapped.chi_hat, every.chi_hat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(gapped.dchi_hat, every.dchi_hat, rtol=1e-6, atol=1e-9)
    assert plain.dchi_hat[0] > 0.8 * gap * every.dchi_hat[0]
    assert gapped.catch_up(q0 * np.nan, 5) == 0


def test_catch_up_to_fills_the_ticks_between_given_ticks():
    e = ContactEstimator(Params.load())
    q = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0, 1.7])
    tau = np.zeros(8)
    assert e.catch_up_to(0, q) == 0
    e.step(q, tau, tau)
    assert e.catch_up_to(1, q) == 0
    e.step(q, tau, tau)
    assert e.catch_up_to(4, q) == 2 and e.ticks == 4


def test_catch_up_leaves_a_gap_longer_than_the_plants_command_timeout_alone():
    from quadmanip_estimation.estimator import CATCH_UP_MAX_GAP
    e = ContactEstimator(Params.load())
    q = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0, 1.7])
    tau = np.zeros(8)
    e.step(q, tau, tau)
    ticks = e.ticks
    assert e.catch_up(q + 1e-3, CATCH_UP_MAX_GAP + 1) == 0 and e.ticks == ticks
    assert e.catch_up(q + 1e-3, CATCH_UP_MAX_GAP) == CATCH_UP_MAX_GAP - 1
    assert e.ticks == ticks + CATCH_UP_MAX_GAP - 1
