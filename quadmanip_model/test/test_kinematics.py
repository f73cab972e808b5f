"""Kinematics (eq:Rb, eq:Tb, eq:pe, eq:Re_cpct, eq:vbeb, eq:ve, eq:vediv, eq:xedot) against
central finite differences and independent constructions."""
import math

import numpy as np
import pytest

from quadmanip_model.kinematics import (SIGMA_IDX, ZETA_IDX, Kinematics, euler_rate_matrix,
                                        euler_rate_matrix_dot, euler_rate_matrix_inv, rot_x,
                                        rot_y, rot_z, rot_zyx, skew, zyx_from_rot)
from quadmanip_model.params import Params

H = 1e-6        # finite-difference step
TOL = 1e-6


@pytest.fixture(scope='module')
def kin():
    return Kinematics(Params.load().robot)


def random_states(n=20, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = np.concatenate([rng.uniform(-2, 2, 3), [rng.uniform(-math.pi, math.pi)],
                            rng.uniform(-1.2, 1.2, 2), rng.uniform(-1.5, 1.5, 2)])
        dq = rng.uniform(-2, 2, 8)
        yield q, dq


def unwrap(d):
    """Wrap angle differences of a chi_e difference into (-pi, pi]."""
    d = d.copy()
    d[3:6] = (d[3:6] + math.pi) % (2 * math.pi) - math.pi
    return d


def fd(f, x, h=H):
    """Central finite-difference Jacobian of f at x."""
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def fd_time(f, q, dq, h=H):
    """d/dt f(q(t)) along q(t) = q + t dq, central difference."""
    return (f(q + h * dq) - f(q - h * dq)) / (2 * h)


def test_rot_zyx_is_rz_ry_rx_and_orthonormal():
    rng = np.random.default_rng(1)
    for _ in range(50):
        psi, th, ph = rng.uniform(-3, 3, 3)
        R = rot_zyx(psi, th, ph)
        np.testing.assert_allclose(R, rot_z(psi) @ rot_y(th) @ rot_x(ph), atol=1e-14)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)


def test_zyx_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(200):
        ang = np.array([rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.5),
                        rng.uniform(-math.pi, math.pi)])
        np.testing.assert_allclose(zyx_from_rot(rot_zyx(*ang)), ang, atol=1e-12)
    # gimbal lock: the rotation is still reproduced
    R = rot_zyx(0.3, math.pi / 2, -0.4)
    np.testing.assert_allclose(rot_zyx(*zyx_from_rot(R)), R, atol=1e-12)


def test_euler_rate_matrix_maps_euler_rates_to_world_omega():
    rng = np.random.default_rng(3)
    for _ in range(20):
        ang = rng.uniform(-1.2, 1.2, 3)
        dang = rng.uniform(-1, 1, 3)
        R = rot_zyx(*ang)
        dR = (rot_zyx(*(ang + H * dang)) - rot_zyx(*(ang - H * dang))) / (2 * H)
        W = dR @ R.T                      # Skew(omega_world)
        omega = np.array([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(euler_rate_matrix(ang[0], ang[1]) @ dang, omega, atol=TOL)
        np.testing.assert_allclose(euler_rate_matrix_inv(ang[0], ang[1]) @ euler_rate_matrix(ang[0], ang[1]),
                                   np.eye(3), atol=1e-12)
        dT_fd = fd_time(lambda a: euler_rate_matrix(a[0], a[1]), ang, dang)
        np.testing.assert_allclose(euler_rate_matrix_dot(ang[0], ang[1], dang[0], dang[1]), dT_fd, atol=TOL)


def test_euler_rate_inverse_raises_at_singularity():
    with pytest.raises(ValueError):
        euler_rate_matrix_inv(0.1, math.pi / 2)


def test_arm_geometry_by_hand(kin):
    L0, L1, L2 = kin.L0, kin.L1, kin.L2
    np.testing.assert_allclose(kin.p_eb(np.zeros(2)), [0, 0, -(L0 + L1 + L2)], atol=1e-15)
    np.testing.assert_allclose(kin.R_eb(np.zeros(2)), np.eye(3), atol=1e-15)
    # theta1 = +90 deg: the arm swings about x_b towards +y_b
    np.testing.assert_allclose(kin.p_eb(np.array([math.pi / 2, 0.0])), [0, L1 + L2, -L0], atol=1e-15)
    # theta2 = +90 deg: link 2 swings about y towards -x_b
    np.testing.assert_allclose(kin.p_eb(np.array([0.0, math.pi / 2])), [-L2, 0, -(L0 + L1)], atol=1e-15)
    # independent chain construction
    rng = np.random.default_rng(4)
    for _ in range(20):
        t = rng.uniform(-3, 3, 2)
        R1 = rot_x(t[0])
        p = np.array([0, 0, -L0]) + R1 @ [0, 0, -L1] + R1 @ rot_y(t[1]) @ [0, 0, -L2]
        np.testing.assert_allclose(kin.p_eb(t), p, atol=1e-15)
        np.testing.assert_allclose(kin.R_eb(t), rot_x(t[0]) @ rot_y(t[1]), atol=1e-15)
        p1, p2 = kin.joint_positions_body(t)
        np.testing.assert_allclose(p2, p1 + R1 @ [0, 0, -L1], atol=1e-15)


def test_phi_e_equals_phi_b_at_zero_joint_angles(kin):
    q = np.array([0.1, -0.2, 1.0, 0.4, 0.2, -0.3, 0.0, 0.0])
    np.testing.assert_allclose(kin.end_effector(q)[3:6], q[3:6], atol=1e-12)


def test_end_effector_matches_eq_pe(kin):
    for q, _ in random_states(10):
        R_b = rot_zyx(*q[3:6])
        p_e, R_e = kin.base_to_ee(q)
        np.testing.assert_allclose(p_e, q[:3] + R_b @ kin.p_eb(q[6:8]), atol=1e-14)
        np.testing.assert_allclose(R_e, R_b @ kin.R_eb(q[6:8]), atol=1e-14)
        np.testing.assert_allclose(R_e.T @ R_e, np.eye(3), atol=1e-13)
        chi = kin.end_effector(q)
        np.testing.assert_allclose(rot_zyx(*chi[3:6]), R_e, atol=1e-12)


def test_arm_jacobian_body_matches_fd(kin):
    for q, dq in random_states(10):
        t, dt = q[6:8], dq[6:8]
        J = kin.arm_jacobian_body(t)
        np.testing.assert_allclose(J[0:3], fd(kin.p_eb, t), atol=TOL)
        # angular part: Skew(omega^b_eb) = dR^b_e R^b_e^T
        for i in range(2):
            e = np.zeros(2)
            e[i] = 1.0
            W = fd_time(kin.R_eb, t, e) @ kin.R_eb(t).T
            np.testing.assert_allclose(J[3:6, i], [W[2, 1], W[0, 2], W[1, 0]], atol=TOL)
        np.testing.assert_allclose(kin.arm_jacobian_body_dot(t, dt),
                                   fd_time(kin.arm_jacobian_body, t, dt), atol=TOL)


def test_velocity_jacobian_matches_fd(kin):
    for q, dq in random_states():
        J = kin.velocity_jacobian(q)
        # linear part: derivative of p_e
        np.testing.assert_allclose(J[0:3], fd(lambda x: kin.base_to_ee(x)[0], q), atol=TOL)
        # angular part: Skew(omega_e) = dR_e R_e^T along dq
        R_e = kin.base_to_ee(q)[1]
        W = fd_time(lambda x: kin.base_to_ee(x)[1], q, dq) @ R_e.T
        np.testing.assert_allclose(J[3:6] @ dq, [W[2, 1], W[0, 2], W[1, 0]], atol=TOL)
        np.testing.assert_allclose(kin.ee_velocity(q, dq), J @ dq, atol=1e-14)


def test_jacobians_split_zeta_sigma(kin):
    for q, dq in random_states(5):
        J_zeta, J_sigma = kin.jacobians(q)
        assert J_zeta.shape == (6, 6) and J_sigma.shape == (6, 2)
        np.testing.assert_allclose(J_zeta @ dq[ZETA_IDX] + J_sigma @ dq[SIGMA_IDX],
                                   kin.ee_velocity(q, dq), atol=1e-14)


def test_eq_ve_structure(kin):
    """v_e = J_b Q_b dchi_b + J_eb dTheta with J_b, J_eb exactly as printed under eq:ve."""
    for q, dq in random_states(5):
        R_b = rot_zyx(*q[3:6])
        r = R_b @ kin.p_eb(q[6:8])
        J_b = np.block([[np.eye(3), -skew(r)], [np.zeros((3, 3)), np.eye(3)]])
        Q_b = np.block([[np.eye(3), np.zeros((3, 3))],
                        [np.zeros((3, 3)), euler_rate_matrix(q[3], q[4])]])
        J_eb = np.block([[R_b, np.zeros((3, 3))], [np.zeros((3, 3)), R_b]]) @ kin.arm_jacobian_body(q[6:8])
        np.testing.assert_allclose(kin.ee_velocity(q, dq), J_b @ Q_b @ dq[:6] + J_eb @ dq[6:8], atol=1e-13)


def test_task_jacobian_matches_fd_of_chi(kin):
    for q, _ in random_states():
        J_chi = kin.task_jacobian(q)
        assert J_chi.shape == (6, 8)
        f = lambda x: unwrap(kin.end_effector(x) - kin.end_effector(q))  # noqa: E731
        np.testing.assert_allclose(J_chi, fd(f, q), atol=TOL)


def test_Q_e_consistency(kin):
    for q, dq in random_states(10):
        chi = kin.end_effector(q)
        dchi = kin.ee_rate(q, dq)
        Q = kin.Q_e(chi)
        np.testing.assert_allclose(Q @ dchi, kin.ee_velocity(q, dq), atol=1e-12)      # eq:xedot
        np.testing.assert_allclose(kin.Q_e_inv(chi) @ Q, np.eye(6), atol=1e-12)
        np.testing.assert_allclose(Q[3:6, 3:6], euler_rate_matrix(chi[3], chi[4]), atol=0)


def test_jacobian_time_derivatives_match_fd(kin):
    for q, dq in random_states():
        dJ_zeta, dJ_sigma, dQ_e = kin.jacobian_derivatives(q, dq)
        np.testing.assert_allclose(dJ_zeta, fd_time(lambda x: kin.jacobians(x)[0], q, dq), atol=TOL)
        np.testing.assert_allclose(dJ_sigma, fd_time(lambda x: kin.jacobians(x)[1], q, dq), atol=TOL)
        np.testing.assert_allclose(dQ_e, fd_time(lambda x: kin.Q_e(kin.end_effector(x)), q, dq), atol=TOL)
        np.testing.assert_allclose(kin.velocity_jacobian_dot(q, dq),
                                   fd_time(kin.velocity_jacobian, q, dq), atol=TOL)


def test_qdd_des_identity(kin):
    """Differentiating eq:xedot: Q_e ddchi + dQ_e dchi = J_zeta ddzeta + dJ_zeta dzeta
    + J_sigma ddsigma + dJ_sigma dsigma (the relation eq:qdd_des inverts)."""
    rng = np.random.default_rng(7)
    for q, dq in random_states(5):
        ddq = rng.uniform(-1, 1, 8)
        h = 1e-5
        traj = lambda t: q + t * dq + 0.5 * t * t * ddq           # noqa: E731
        dtraj = lambda t: dq + t * ddq                              # noqa: E731
        rate = lambda t: kin.ee_rate(traj(t), dtraj(t))             # noqa: E731
        ddchi = (rate(h) - rate(-h)) / (2 * h)
        chi, dchi = kin.end_effector(q), kin.ee_rate(q, dq)
        J_zeta, J_sigma = kin.jacobians(q)
        dJ_zeta, dJ_sigma, dQ_e = kin.jacobian_derivatives(q, dq)
        lhs = kin.Q_e(chi) @ ddchi + dQ_e @ dchi
        rhs = (J_zeta @ ddq[ZETA_IDX] + dJ_zeta @ dq[ZETA_IDX]
               + J_sigma @ ddq[SIGMA_IDX] + dJ_sigma @ dq[SIGMA_IDX])
        np.testing.assert_allclose(lhs, rhs, atol=1e-6)


def test_body_point_jacobian_matches_fd(kin):
    p_B = np.array([0.223, -0.1, 0.05])
    for q, _ in random_states(5):
        J = kin.body_point_jacobian(q, p_B)
        np.testing.assert_allclose(J, fd(lambda x: x[:3] + rot_zyx(*x[3:6]) @ p_B, q), atol=TOL)


def test_com_on_body_z_axis_when_extended(kin):
    c = kin.com_body(np.zeros(2))
    assert abs(c[0]) < 1e-15 and abs(c[1]) < 1e-15 and c[2] < 0
    com = kin.link_com_positions_body(np.array([0.3, -0.5]))
    p1, p2 = kin.joint_positions_body(np.array([0.3, -0.5]))
    np.testing.assert_allclose(com[1], 0.5 * (p1 + p2), atol=1e-15)
    np.testing.assert_allclose(com[2], 0.5 * (p2 + kin.p_eb(np.array([0.3, -0.5]))), atol=1e-15)


def test_evaluate_matches_individual_methods(kin):
    from quadmanip_model.kinematics import KinematicState
    st = KinematicState()
    for q, dq in random_states(10):
        s = kin.evaluate(q, dq, st)
        assert s is st and s.has_rates
        np.testing.assert_allclose(s.chi_e, kin.end_effector(q), atol=1e-14)
        np.testing.assert_allclose(s.J_v, kin.velocity_jacobian(q), atol=1e-14)
        J_zeta, J_sigma = kin.jacobians(q)
        np.testing.assert_allclose(s.J_zeta, J_zeta, atol=1e-14)
        np.testing.assert_allclose(s.J_sigma, J_sigma, atol=1e-14)
        np.testing.assert_allclose(s.Q_e, kin.Q_e(s.chi_e), atol=1e-14)
        np.testing.assert_allclose(s.Q_e_inv, kin.Q_e_inv(s.chi_e), atol=1e-14)
        np.testing.assert_allclose(s.v_e, kin.ee_velocity(q, dq), atol=1e-13)
        np.testing.assert_allclose(s.Q_e @ s.dchi_e, s.v_e, atol=1e-12)
        np.testing.assert_allclose(s.dQ_e, kin.Q_e_dot(s.chi_e, s.dchi_e), atol=1e-14)
        p_e, R_e = kin.base_to_ee(q)
        np.testing.assert_allclose(s.p_WE, p_e, atol=1e-14)
        np.testing.assert_allclose(s.R_WE, R_e, atol=1e-14)
    s = kin.evaluate(q)          # no rates, fresh state
    assert not s.has_rates
