"""FTRLS core (eq:SPRLS_eh .. eq:SPRLS_lyapd4) on synthetic linear data tau = Y h (no noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_estimation.ftrls import FTRLS, adaptive_forgetting_factor

DT = 1e-3


def _is_spd(P: np.ndarray) -> bool:
    return np.array_equal(P, P.T) and bool(np.linalg.eigvalsh(P).min() > 0.0)


def test_forgetting_factor_eq_SPRLS_Rg():
    # eta = eta_min + (1 - eta_min) 2^-NINT(gamma ||e||^2)
    assert adaptive_forgetting_factor(0.0, 0.8, 5.0) == 1.0
    assert adaptive_forgetting_factor(0.099, 0.8, 5.0) == 1.0          # NINT(0.495) = 0
    assert adaptive_forgetting_factor(0.1, 0.8, 5.0) == pytest.approx(0.9)   # NINT(0.5) = 1
    assert adaptive_forgetting_factor(0.3, 0.8, 5.0) == pytest.approx(0.85)  # NINT(1.5) = 2
    assert adaptive_forgetting_factor(1e9, 0.8, 5.0) == 0.8
    assert adaptive_forgetting_factor(math.inf, 0.8, 5.0) == 0.8


@pytest.mark.parametrize('mode', ['rate', 'factor'])
@pytest.mark.parametrize('floor', [0.0, 1e-6])
def test_converges_and_lyapunov_decreases(mode, floor):
    """h_hat -> h and V = h~^T R^-1 h~ (eq:SPRLS_lyap) never increases (discrete eq:SPRLS_lyapd4)."""
    rng = np.random.default_rng(1)
    n = 40
    h = rng.standard_normal(n)
    f = FTRLS(n, 0.8, 5.0, DT, R0_inv=1e-2, mode=mode, floor=floor)
    V_prev = f.lyapunov(h)
    V0 = V_prev
    for _ in range(3000):
        Y = rng.standard_normal((8, n))
        assert f.update(Y, Y @ h)
        V = f.lyapunov(h)
        # eq:SPRLS_lyapd4: dV/dt = -h~^T [Y^T Y + eta R^-1] h~ <= 0
        assert V <= V_prev * (1.0 + 1e-9) + 1e-300
        V_prev = V
    assert np.max(np.abs(f.h - h)) < 1e-3     # what is left is the (forgotten) prior
    assert V < 1e-4 * V0
    assert _is_spd(f.R_inv)


def test_lyapunov_contracts_by_forgetting_without_floor():
    """Without the floor the discrete law gives V_{k+1} <= exp(-beta dt) V_k."""
    rng = np.random.default_rng(2)
    n = 12
    h = rng.standard_normal(n)
    f = FTRLS(n, 0.8, 5.0, DT, R0_inv=1.0, mode='rate', floor=0.0)
    for _ in range(500):
        Y = rng.standard_normal((8, n)) * 0.1
        V0 = f.lyapunov(h)
        f.update(Y, Y @ h)
        assert f.lyapunov(h) <= math.exp(-f.forgetting_rate * DT) * V0 * (1 + 1e-9)


def _tracking_time(mode: str, fixed_eta, step_at: float = 5.0, T: float = 15.0,
                   period: float = DT) -> float:
    """Time after a step of one parameter (a stiffness, 0.1 -> 0.3) until |h_hat - h| < 5 % of the new
    value for good (a contact-like regressor: the stiffness column is chi_e ~ 1)."""
    rng = np.random.default_rng(3)
    n = 16
    h = rng.uniform(0.05, 0.5, n)
    k_s = 2
    h[k_s] = 0.1
    f = FTRLS(n, 0.8, 5.0, DT, R0_inv=1e-2, mode=mode, fixed_eta=fixed_eta, forgetting_period=period,
              floor=1e-6)
    n_steps = int(T / DT)
    last_bad = None
    for k in range(n_steps):
        t = k * DT
        if t >= step_at:
            h[k_s] = 0.3
        Y = rng.standard_normal((8, n))
        f.update(Y, Y @ h)
        if t >= step_at and abs(f.h[k_s] - h[k_s]) > 0.05 * h[k_s]:
            last_bad = t
    if last_bad is not None and last_bad > T - 1.0:
        return math.inf                          # not settled within the run
    return (last_bad or step_at) - step_at + DT


def test_adaptive_forgetting_tracks_faster_than_fixed_slow_forgetting(capsys):
    """A stiffness step 0.1 -> 0.3 (residual ~ 1 N >> 1/sqrt(gamma_g)): time to within 5 %.

    mode "factor" (eta = fraction kept per sample): adaptive vs fixed eta = 1 (no forgetting: the
    classic slow case) and fixed eta = eta_min. mode "rate" (eq:SPRLS_R literal, eta in 1/s):
    adaptive vs fixed eta = eta_min (slowest forgetting rate) and 1.0.
    """
    t = {
        'factor adaptive': _tracking_time('factor', None),
        'factor fixed 0.999': _tracking_time('factor', 0.999),
        'factor fixed 1.0': _tracking_time('factor', 1.0),
        'factor fixed 0.8': _tracking_time('factor', 0.8),
        'rate adaptive': _tracking_time('rate', None),
        'rate fixed 0.8': _tracking_time('rate', 0.8),
        'rate fixed 1.0': _tracking_time('rate', 1.0),
    }
    with capsys.disabled():
        print('\n5 % tracking time after a stiffness step [s]: '
              + ', '.join(f'{k} {v:.3f}' for k, v in t.items()))
    assert t['factor adaptive'] < 1.0 and math.isinf(t['factor fixed 1.0'])
    assert t['factor adaptive'] < t['factor fixed 0.999']
    assert t['rate adaptive'] < t['rate fixed 0.8']
    # the literal reading: a large residual *lowers* the forgetting rate, so fixed 1/s is faster
    assert t['rate fixed 1.0'] <= t['rate adaptive']


def test_mask_and_known_parameters():
    rng = np.random.default_rng(4)
    n = 10
    h = rng.standard_normal(n)
    mask = np.ones(n, dtype=bool)
    mask[[1, 5]] = False
    h0 = np.zeros(n)
    h0[[1, 5]] = h[[1, 5]]                       # known parameters, held
    f = FTRLS(n, R0_inv=1e-2, h0=h0, mask=mask)
    g = FTRLS(n, R0_inv=1e-2, h0=np.where(mask, 0.0, 0.0), mask=mask)   # known part via tau_known
    assert f.R_inv.shape == (8, 8)
    for _ in range(2000):
        Y = rng.standard_normal((8, n))
        tau = Y @ h
        f.update(Y, tau)
        g.update(Y, tau, tau_known=Y[:, [1, 5]] @ h[[1, 5]])
    assert np.array_equal(f.h[[1, 5]], h[[1, 5]])
    assert np.max(np.abs(f.h - h)) < 1e-3
    assert np.max(np.abs(g.h[mask] - f.h[mask])) < 1e-12    # the two ways agree
    assert np.all(g.h[~mask] == 0.0)


@pytest.mark.filterwarnings('ignore::RuntimeWarning')
@pytest.mark.parametrize('bad', ['nan_Y', 'inf_tau', 'nan_known', 'overflow', 'ill_conditioned'])
def test_bad_input_is_skipped_counted_and_recovered(bad):
    rng = np.random.default_rng(5)
    n = 20
    h = rng.standard_normal(n)
    f = FTRLS(n, R0_inv=1e-2, floor=1e-6, max_condition=1e12)
    for _ in range(300):
        Y = rng.standard_normal((8, n))
        assert f.update(Y, Y @ h)
    h_before, P_before = f.h.copy(), f.R_inv.copy()
    Y = rng.standard_normal((8, n))
    tau = Y @ h
    known = None
    if bad == 'nan_Y':
        Y[3, 7] = np.nan
    elif bad == 'inf_tau':
        tau[2] = np.inf
    elif bad == 'nan_known':
        known = np.zeros(8)
        known[0] = np.nan
    elif bad == 'overflow':
        Y *= 1e200
        tau = Y @ h
    elif bad == 'ill_conditioned':
        Y[:] = 0.0
        Y[0, 0] = 1e9                            # one direction 1e15 times the others
    for _ in range(5):
        assert f.update(Y, tau, tau_known=known) is False
    assert f.skipped == 5 and f.last_skip_reason
    assert np.array_equal(f.h, h_before)
    assert np.array_equal(f.R_inv, P_before)
    assert _is_spd(f.R_inv)
    # recovery: the estimate keeps converging on good data
    for _ in range(1000):
        Y = rng.standard_normal((8, n))
        assert f.update(Y, Y @ h)
    assert np.max(np.abs(f.h - h)) < 1e-3 and f.skipped == 5


def test_no_excitation_keeps_information_floor():
    """Forgetting towards eps I: with Y = 0 for a long time R^-1 stays SPD with lambda_min >= eps."""
    n = 8
    f = FTRLS(n, R0_inv=1.0, floor=1e-3, mode='rate')
    Y = np.zeros((8, n))
    for _ in range(20000):                       # 20 s of nothing
        assert f.update(Y, np.zeros(8))
    lam = np.linalg.eigvalsh(f.R_inv)
    assert lam.min() >= 1e-3 * (1 - 1e-9) and lam.max() < 1e-3 + 1e-7 + math.exp(-0.8 * 20)
    assert np.all(f.h == 0.0)


def test_input_validation():
    with pytest.raises(ValueError, match='min_forgetting_factor'):
        FTRLS(4, eta_min=0.0)
    with pytest.raises(ValueError, match='positive definite'):
        FTRLS(3, R0_inv=-np.eye(3))
    with pytest.raises(ValueError, match='forgetting_mode'):
        FTRLS(3, mode='bogus')
    f = FTRLS(3)
    with pytest.raises(ValueError):
        f.update(np.zeros((8, 4)), np.zeros(8))


# ------------------------------------------------------------------ per-parameter forgetting (rate_scale)

def test_rate_scale_of_ones_is_the_uniform_law_bit_for_bit():
    rng = np.random.default_rng(5)
    n = 6
    h = rng.standard_normal(n)
    a = FTRLS(n, R0_inv=1e-2, floor=1e-6)
    b = FTRLS(n, R0_inv=1e-2, floor=1e-6, rate_scale=np.ones(n))
    for _ in range(500):
        Y = rng.standard_normal((8, n))
        tau = Y @ h + 0.01 * rng.standard_normal(8)
        a.update(Y, tau)
        b.update(Y, tau)
    assert np.array_equal(a.h, b.h) and np.array_equal(a.R_inv, b.R_inv)


def test_rate_scale_gives_each_parameter_its_own_memory():
    """No excitation: R^-1_ii decays as exp(-s_i beta t) towards the floor, R^-1_ij as
    exp(-(s_i + s_j) beta t / 2); s_i = 0 keeps parameter i's information for ever."""
    n = 3
    f = FTRLS(n, R0_inv=np.full((n, n), 0.5) + 0.5 * np.eye(n), floor=0.0, mode='rate', fixed_eta=1.0,
              rate_scale=[0.0, 1.0, 4.0])
    for _ in range(1000):                         # 1 s, beta = 1/s
        assert f.update(np.zeros((8, n)), np.zeros(8))
    P = f.R_inv
    s = np.array([0.0, 1.0, 4.0])
    expected = (np.full((n, n), 0.5) + 0.5 * np.eye(n)) * np.exp(-0.5 * np.add.outer(s, s))
    assert np.allclose(P, expected, rtol=1e-9, atol=0.0)
    assert P[0, 0] == 1.0
    assert _is_spd(P)


def test_rate_scale_slow_weak_parameter_is_not_dragged_by_a_step_of_a_fast_one(capsys):
    """The paper-scenario failure in two parameters: tau = x_w h_w + x_c h_c, x_c ~ 1 (strongly
    excited, the parameter that steps: c), x_w small (weakly excited, constant: the contact damping).
    With one forgetting rate the weak parameter has the larger gain and absorbs the step of h_c;
    with a slow rate for h_w and a fast one for h_c it stays put and h_c tracks faster."""
    t = np.arange(0.0, 10.0, DT)
    x_w = 0.02 * np.sin(3.0 * t)
    x_c = 1.0 + 0.02 * np.sin(1.3 * t)
    h_w, h_c = 0.01 + 0.0 * t, np.where(t >= 5.0, 0.2, 0.0)

    def run(rate_scale):
        f = FTRLS(2, R0_inv=1e-2, floor=1e-6, mode='rate', rate_scale=rate_scale)
        H = np.empty((t.size, 2))
        for k in range(t.size):
            Y = np.array([[x_w[k], x_c[k]]])
            f.update(Y, Y[0] @ np.array([h_w[k], h_c[k]]) * np.ones(1))
            H[k] = f.h
        post = t >= 5.0
        dev_w = np.abs(H[post, 0] - 0.01).max()
        within = np.abs(H[post, 1] - 0.2) < 0.01
        settle = next(t[post][i] - 5.0 for i in range(within.size) if within[i:].all())
        return dev_w, settle

    dev_u, settle_u = run(None)
    dev_b, settle_b = run([0.1, 10.0])
    with capsys.disabled():
        print(f"\nstep of the fast parameter: weak one off by {dev_u:.3g} (uniform) vs {dev_b:.3g} "
              f"(rate_scale [0.1, 10]); fast one within 5 % after {settle_u:.3f} s vs {settle_b:.3f} s")
    assert dev_b < 0.5 * dev_u
    assert settle_b < settle_u


def test_rate_scale_validation():
    with pytest.raises(ValueError, match='rate_scale'):
        FTRLS(3, rate_scale=[1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match='rate_scale'):
        FTRLS(3, rate_scale=[1.0, 1.0])
    with pytest.raises(ValueError, match='rate_scale'):
        FTRLS(3, rate_scale=[1.0, math.nan, 1.0])
    f = FTRLS(4, mask=[True, False, True, True], rate_scale=[2.0, 9.0, 0.0, 1.0])   # n_h entries
    assert np.array_equal(f.rate_scale, [2.0, 0.0, 1.0])
