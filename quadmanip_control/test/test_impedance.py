"""eq:xe_des and eq:qdd_des (against finite differences of the real kinematics), damped inverse."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_model.kinematics import SIGMA_IDX, ZETA_IDX, Kinematics
from quadmanip_control.impedance import ImpedanceLaw, TaskToJoint, damped_solve, wrap_angle


def test_impedance_law_formula_and_angle_wrap():
    S = np.array([20, 20, 30, 50, 100, 500.0])
    D = np.array([15, 15, 25, 100, 100, 100.0])
    law = ImpedanceLaw(S, D)
    chi_r = np.array([0.1, 0, 1, math.pi - 0.01, 0, 0])
    chi = np.array([0.0, 0, 1, -math.pi + 0.01, 0, 0.02])
    dchi_r = np.zeros(6)
    dchi = np.array([0.1, 0, 0, 0, 0, 0])
    dd_r = np.array([0, 0, 0.5, 0, 0, 0])
    F = np.array([0, 0, 0.08, 0, 0, 0])
    out = law.step(chi_r, dchi_r, dd_r, chi, dchi, F)
    e = np.array([0.1, 0, 0, -0.02, 0, -0.02])
    np.testing.assert_allclose(out, dd_r + S * e + D * (dchi_r - dchi) - F, atol=1e-12)
    np.testing.assert_allclose(wrap_angle(np.array([3.5, -3.5, 0.1])), [3.5 - 2 * math.pi, 2 * math.pi - 3.5, 0.1])


def _chi_traj(kin, q, dq, ddq, t):
    return kin.end_effector(q + dq * t + 0.5 * ddq * t * t)


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_qdd_des_full_inverse_realises_the_task_acceleration(params, seed):
    """With the full inverse, the zeta acceleration of eq:qdd_des (and the given ddsigma) makes the
    end-effector accelerate by ddchi_des: checked on q(t) = q0 + dq t + ddq t^2/2 by central
    differences of the forward kinematics."""
    kin = Kinematics(params.robot)
    rng = np.random.default_rng(seed)
    q = np.r_[rng.normal(0, 0.3, 3), rng.normal(0, 0.3, 5)]
    dq = rng.normal(0, 0.3, 8)
    dchi = kin.ee_rate(q, dq)
    ddchi_des = rng.normal(0, 1.0, 6)
    ddsigma = rng.normal(0, 1.0, 2)
    t2j = TaskToJoint(kin, 1e-3, 'full')
    ddzeta = t2j.step(q, dq, ddchi_des, dchi, ddsigma)
    assert not t2j.singular
    ddq = np.zeros(8)
    ddq[ZETA_IDX] = ddzeta
    ddq[SIGMA_IDX] = ddsigma
    h = 1e-4
    ddchi_fd = (_chi_traj(kin, q, dq, ddq, h) - 2 * _chi_traj(kin, q, dq, ddq, 0.0)
                + _chi_traj(kin, q, dq, ddq, -h)) / (h * h)
    np.testing.assert_allclose(ddchi_fd, ddchi_des, atol=2e-4)


def test_decoupled_inverse_only_drops_the_arm_position_block(params, hover_q):
    kin = Kinematics(params.robot)
    q = hover_q.copy()
    q[6:8] = [0.2, -0.3]
    dq = np.zeros(8)
    dd = np.array([0.1, -0.2, 0.3, 0.05, 0.4, -0.6])
    full = TaskToJoint(kin, 1e-3, 'full').step(q, dq, dd, np.zeros(6), np.zeros(2)).copy()
    dec = TaskToJoint(kin, 1e-3, 'decoupled').step(q, dq, dd, np.zeros(6), np.zeros(2)).copy()
    np.testing.assert_allclose(dec[3:6], full[3:6], atol=1e-12)     # psi and joints: orientation rows
    J, _ = kin.jacobians(q)
    # the full solution moves the base to cancel the arm's end-effector displacement; the decoupled one doesn't
    np.testing.assert_allclose(dec[0:3] + J[0:3, 3] * dec[3], dd[0:3], atol=1e-12)
    assert np.linalg.norm(full[0:3] - dec[0:3]) > 1e-3


@pytest.mark.parametrize('delta', [1e-2, 1e-5, 0.0])
def test_damped_inverse_near_singularity_is_finite(params, hover_q, delta):
    """theta1 = pi/2: the joint-2 axis is the world z axis (parallel to yaw) -> J_zeta singular."""
    kin = Kinematics(params.robot)
    q = hover_q.copy()
    q[6] = math.pi / 2 - delta
    J, _ = kin.jacobians(q)
    smin = np.linalg.svd(J, compute_uv=False)[-1]
    t2j = TaskToJoint(kin, 1e-3, 'full')
    out = t2j.step(q, np.zeros(8), np.ones(6), np.zeros(6), np.zeros(2))
    assert np.all(np.isfinite(out))
    if smin < 1e-3:
        assert t2j.singular and t2j.singular_count == 1
        assert np.linalg.norm(out) < 1e4
    else:
        assert not t2j.singular


def test_damped_solve_continuous_and_exact_above_threshold():
    J = np.diag([1.0, 0.5, 2e-3])
    b = np.ones(3)
    x, sing, smin = damped_solve(J, b, 1e-3)
    assert not sing
    np.testing.assert_allclose(x, [1, 2, 500])
    x2, sing2, _ = damped_solve(np.diag([1.0, 0.5, 0.0]), b, 1e-3)
    assert sing2 and np.all(np.isfinite(x2)) and x2[2] == 0.0
    x3, sing3, _ = damped_solve(np.full((3, 3), np.nan), b, 1e-3)
    assert sing3 and np.all(x3 == 0)


def test_eq_eve_ss_task_error_dynamics():
    """eq:eve / eq:eve_ss: with an ideal inner loop (eq:sys_eq_decoupled_acc, ddchi = ddchi_des) the
    task error obeys dX_e = A_e X_e, A_e = [[0, I], [-S_c,d, -D_c,d]]: Hurwitz for the Table's gains, and
    the impedance law reproduces it (error decays at the slowest pole)."""
    S = np.array([20, 20, 30, 50, 100, 500.0])
    D = np.array([15, 15, 25, 100, 100, 100.0])
    A_e = np.block([[np.zeros((6, 6)), np.eye(6)], [-np.diag(S), -np.diag(D)]])
    lam = np.linalg.eigvals(A_e)
    assert np.all(lam.real < 0)
    slowest = -np.max(lam.real)
    law = ImpedanceLaw(S, D)
    dt = 1e-4
    chi, dchi = np.full(6, 0.1), np.zeros(6)
    zero = np.zeros(6)
    for _ in range(int(3.0 / dt)):
        dd = law.step(zero, zero, zero, chi, dchi, zero)
        chi, dchi = chi + dt * dchi + 0.5 * dt * dt * dd, dchi + dt * dd
    assert np.all(np.abs(chi) < 0.1 * np.exp(-slowest * 3.0) * 2.5)
