"""Tests of quadmanip_model.regressor (eq:reg_tot, eq:Tl, eq:Fwxy, eq:SPRLS_thl)."""
from __future__ import annotations

import importlib

import numpy as np
import pytest

from quadmanip_model.dynamics import NQ, Dynamics
from quadmanip_model.params import Params
from quadmanip_model.regressor import Regressor, ee_task_jacobian, grouping_matrix


@pytest.fixture(scope='module')
def params() -> Params:
    return Params.load()


@pytest.fixture(scope='module')
def dyn(params: Params) -> Dynamics:
    return Dynamics(params.robot)


@pytest.fixture(scope='module', params=['base', 'bodies'])
def reg(request, params: Params) -> Regressor:
    return Regressor(params.robot, reduction=request.param)


def _optional(name: str):
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def random_state(rng: np.random.Generator):
    q = np.r_[rng.uniform(-2, 2, 3), rng.uniform(-np.pi, np.pi), rng.uniform(-1.2, 1.2),
              rng.uniform(-np.pi, np.pi, 3)]
    dq, ddq = rng.normal(size=(2, NQ))
    chi, dchi = rng.normal(size=(2, 6))
    return q, dq, ddq, chi, dchi


def wind_coefficients(params: Params) -> np.ndarray:
    """[f_wx1, f_wx2, f_wy1, f_wy2] straight from the text under eq:Fwxy."""
    w = params.wind
    k = 0.61 * (w.reference_speed / w.reference_altitude) ** 2
    c, s = np.cos(w.direction), np.sin(w.direction)
    return np.array([k * w.effective_area_1 * c, k * w.effective_area_2 * c,
                     k * w.effective_area_1 * s, k * w.effective_area_2 * s])


def chi_of(dyn: Dynamics, q: np.ndarray) -> np.ndarray:
    oMe = dyn.ee_placement(q)
    R = oMe.rotation
    return np.r_[oMe.translation, np.arctan2(R[1, 0], R[0, 0]), -np.arcsin(R[2, 0]), np.arctan2(R[2, 1], R[2, 2])]


def test_layout(reg: Regressor) -> None:
    assert reg.n_i == (24 if reg.reduction == 'base' else 30)
    assert reg.n_h == reg.n_i + 16 and (reg.n_l, reg.n_w) == (12, 4)
    assert len(reg.column_names) == reg.n_h == len(set(reg.column_names))
    assert reg.sl_i.stop == reg.sl_l.start and reg.sl_l.stop == reg.sl_w.start == reg.n_h - 4
    assert reg.column_names[reg.sl_w] == ('f_wx1', 'f_wx2', 'f_wy1', 'f_wy2')
    if reg.reduction == 'base':  # eq:reg_tot: Y in R^{8x40}
        assert reg.n_h == 40


def test_Y_h_reproduces_dynamics(params: Params, dyn: Dynamics, reg: Regressor) -> None:
    """Y h = M ddq + C dq + G + tau_l + tau_w (eq:reg_tot) with the true h, 1e-9 relative."""
    rng = np.random.default_rng(11)
    S, D = params.environment.stiffness, params.environment.damping
    fw = wind_coefficients(params)
    h = reg.h_true(params.robot, S, D, fw)
    np.testing.assert_allclose(reg.h_true(None, S, D, fw), h)
    out = np.full((NQ, reg.n_h), np.nan)
    for _ in range(50):
        q, dq, ddq, chi, dchi = random_state(rng)
        M, C, G = dyn.mass_matrix(q), dyn.coriolis_matrix(q, dq), dyn.gravity(q)
        J = ee_task_jacobian(dyn, q)[0]
        tau_l = J.T @ (S * chi + D * dchi)                          # eq:Tl
        z2 = q[2] ** 2
        F_wx = fw[0] * z2 * np.sin(q[4]) + fw[1] * z2 * np.cos(q[4])  # eq:Fwxy
        F_wy = fw[2] * z2 * np.sin(q[5]) + fw[3] * z2 * np.cos(q[5])
        tau_w = -np.r_[F_wx, F_wy, np.zeros(6)]
        tau = M @ ddq + C @ dq + G + tau_l + tau_w
        Y = reg.Y(q, dq, ddq, chi, dchi)
        np.testing.assert_allclose(Y @ h, tau, rtol=0, atol=1e-9 * np.abs(tau).max())
        # blocks agree with the full regressor, and out= writes in place; Y_i is Pinocchio's
        # regressor and Y by default the compiled kernel (quadmanip_model.compiled), so equal to
        # round-off rather than bit for bit
        Yi = reg.Y_i(q, dq, ddq)
        np.testing.assert_allclose(Y[:, reg.sl_i], Yi, rtol=0, atol=1e-13 * max(1.0, np.abs(Yi).max()))
        np.testing.assert_allclose(Y[:, reg.sl_l], reg.Y_l(q, chi, dchi), rtol=0, atol=1e-15)
        np.testing.assert_array_equal(Y[:, reg.sl_w], reg.Y_w(q))
        assert reg.Y(q, dq, ddq, chi, dchi, out=out) is out
        np.testing.assert_array_equal(out, Y)
        # the rigid-body block alone is inverse dynamics
        np.testing.assert_allclose(Y[:, reg.sl_i] @ h[reg.sl_i], dyn.inverse(q, dq, ddq), rtol=0,
                                   atol=1e-10 * np.abs(tau).max())


def test_wind_block_matches_environment(params: Params, reg: Regressor) -> None:
    env = _optional('quadmanip_model.environment')
    if env is None or not hasattr(env, 'Wind'):
        pytest.skip('quadmanip_model.environment not available yet')
    wind = env.Wind(params.wind)
    np.testing.assert_allclose(wind.coefficients(), wind_coefficients(params), rtol=1e-14)
    rng = np.random.default_rng(12)
    for _ in range(10):
        q = random_state(rng)[0]
        np.testing.assert_allclose(reg.Y_w(q) @ np.asarray(wind.coefficients()), wind.generalized(q),
                                   rtol=1e-12, atol=1e-14)


def test_Y_e(params: Params, reg: Regressor) -> None:
    """F_e = Y_e h_l = S_c chi_e + D_c dchi_e (eq:Tl, eq:SPRLS_thl)."""
    rng = np.random.default_rng(13)
    S, D = rng.uniform(0, 2, 6), rng.uniform(0, 2, 6)
    chi, dchi = rng.normal(size=(2, 6))
    h_l = np.r_[S, D]
    np.testing.assert_allclose(reg.Y_e(chi, dchi) @ h_l, S * chi + D * dchi, rtol=1e-15)
    env = _optional('quadmanip_model.environment')
    if env is not None and hasattr(env, 'LinearContact'):
        np.testing.assert_allclose(env.LinearContact(S, D).wrench(chi, dchi), reg.Y_e(chi, dchi) @ h_l,
                                   rtol=1e-14)


def test_task_jacobian(params: Params, dyn: Dynamics) -> None:
    """J_chi from Pinocchio + ZYX rate map: finite differences of chi_e(q), and kinematics.py."""
    rng = np.random.default_rng(14)
    kin_mod = _optional('quadmanip_model.kinematics')
    kin = kin_mod.Kinematics(params.robot) if kin_mod is not None and hasattr(kin_mod, 'Kinematics') else None
    eps = 1e-6
    for _ in range(20):
        q = random_state(rng)[0]
        J = ee_task_jacobian(dyn, q)[0]
        J_fd = np.column_stack([(chi_of(dyn, q + eps * e) - chi_of(dyn, q - eps * e)) / (2 * eps)
                                for e in np.eye(NQ)])
        assert np.abs(J - J_fd).max() < 1e-7
        if kin is not None:
            np.testing.assert_allclose(kin.task_jacobian(q), J, rtol=0, atol=1e-12)


def test_base_parameters_identifiable(params: Params) -> None:
    """Stacked over random motions, the 24 base columns have full rank and the 30 body columns rank 24
    (so exactly 6 body parameters are not identifiable); the closed-form grouping reproduces the full
    regressor for arbitrary (even non-physical) body parameters."""
    base, bodies = Regressor(params.robot, 'base'), Regressor(params.robot, 'bodies')
    rng = np.random.default_rng(15)
    Yb, Yf = [], []
    for _ in range(40):
        q, dq, ddq, _, _ = random_state(rng)
        Yb.append(base.Y_i(q, dq, ddq))
        Yf.append(bodies.Y_i(q, dq, ddq))
    Yb, Yf = np.vstack(Yb), np.vstack(Yf)
    assert np.linalg.matrix_rank(Yb) == 24
    assert np.linalg.matrix_rank(Yf) == 24
    sv = np.linalg.svd(Yb, compute_uv=False)
    assert sv[-1] / sv[0] > 1e-4
    K, keep = grouping_matrix(params.robot.arm.link_lengths)
    np.testing.assert_array_equal(K[:, keep], np.eye(24))
    for _ in range(5):
        h30 = rng.normal(size=30)
        np.testing.assert_allclose(Yb @ (K @ h30), Yf @ h30, rtol=0, atol=1e-11 * np.abs(Yf @ h30).max())


def test_h_true_scaled(params: Params) -> None:
    reg = Regressor(params.robot)
    S, D, w = np.ones(6), np.ones(6), np.ones(4)
    h1, h11 = reg.h_true(None, S, D, w), reg.h_true(None, S, D, w, inertia_scale=1.1)
    np.testing.assert_allclose(h11[reg.sl_i], 1.1 * h1[reg.sl_i], rtol=1e-14)
    i_m = reg.column_names.index('base.m_R')
    assert h1[i_m] == pytest.approx(1.0 + float(np.sum(params.robot.arm.link_masses)))
    with pytest.raises(ValueError):
        Regressor(params.robot, reduction='qr')
