"""input_map.py: eq:N as printed, eq:H, B = H P N against an independent virtual-work computation,
rotor gyroscopics, hover input."""
import math

import numpy as np
import pytest

from quadmanip_model.input_map import H_matrix, InputMap, N_matrix, hover_input
from quadmanip_model.kinematics import rot_x, rot_y, rot_zyx
from quadmanip_model.params import ParameterError, Params

H = 1e-6


@pytest.fixture(scope='module')
def p():
    return Params.load()


def omega_jacobian(Rfun, q):
    """(3,8) world angular-velocity Jacobian of the frame R(q), by central differences."""
    R = Rfun(q)
    J = np.zeros((3, 8))
    for i in range(8):
        e = np.zeros(8)
        e[i] = H
        W = (Rfun(q + e) - Rfun(q - e)) / (2 * H) @ R.T
        J[:, i] = [W[2, 1], W[0, 2], W[1, 0]]
    return J


def point_jacobian(pfun, q):
    J = np.zeros((3, 8))
    for i in range(8):
        e = np.zeros(8)
        e[i] = H
        J[:, i] = (pfun(q + e) - pfun(q - e)) / (2 * H)
    return J


def virtual_work_generalized_force(p, q, u):
    """Generalized force of u from first principles: each rotor's thrust R_b F_j e_z at its world
    point, drag reaction -spin_j KM_j Omega_j^2 e_z on the base, servo torques between bodies."""
    r = p.robot.rotors
    R_b = lambda x: rot_zyx(*x[3:6])                                    # noqa: E731
    R_1 = lambda x: R_b(x) @ rot_x(x[6])                                # noqa: E731
    R_2 = lambda x: R_1(x) @ rot_y(x[7])                                # noqa: E731
    Jw_b, Jw_1, Jw_2 = omega_jacobian(R_b, q), omega_jacobian(R_1, q), omega_jacobian(R_2, q)
    tau = np.zeros(8)
    for j in range(4):
        r_B = np.array([r.position_x[j], r.position_y[j], 0.0])
        Jp = point_jacobian(lambda x: x[0:3] + R_b(x) @ r_B, q)
        F_W = R_b(q) @ np.array([0.0, 0.0, u[j]])
        Omega2 = u[j] / r.k_thrust[j]
        M_W = R_b(q) @ np.array([0.0, 0.0, -r.spin[j] * r.k_drag[j] * Omega2])
        tau += Jp.T @ F_W + Jw_b.T @ M_W
    a1 = R_1(q)[:, 0]            # joint-1 axis (x of link-1 frame), world
    a2 = R_1(q)[:, 1]            # joint-2 axis (y of link-1 frame), world
    tau += u[4] * (Jw_1 - Jw_b).T @ a1          # servo 1: +tau on link 1, -tau on the base
    tau += u[5] * (Jw_2 - Jw_1).T @ a2          # servo 2: +tau on link 2, -tau on link 1
    return tau


def test_N_as_printed(p):
    N = N_matrix(p.robot)
    d = 0.223
    g = p.robot.gamma
    expected = np.array([
        [0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0],
        [g[0], -g[1], g[2], -g[3], 0, 0], [-d, 0, d, 0, 0, 0], [0, -d, 0, d, 0, 0],
        [0, 0, 0, 0, 1, 0], [0, 0, 0, 0, 0, 1]])
    np.testing.assert_array_equal(N, expected)


def test_H_as_printed(p):
    q = np.array([0, 0, 0, 0.3, -0.2, 0.5, 0.1, 0.2])
    Hm = H_matrix(q)
    R = rot_zyx(0.3, -0.2, 0.5)
    T = np.array([[0, -math.sin(0.3), math.cos(0.3) * math.cos(-0.2)],
                  [0, math.cos(0.3), math.sin(0.3) * math.cos(-0.2)],
                  [1, 0, -math.sin(-0.2)]])
    np.testing.assert_allclose(Hm[0:3, 0:3], R, atol=1e-15)
    np.testing.assert_allclose(Hm[3:6, 3:6], T.T @ R, atol=1e-15)
    np.testing.assert_array_equal(Hm[6:8, 6:8], np.eye(2))
    assert np.count_nonzero(Hm[0:3, 3:]) == 0 and np.count_nonzero(Hm[3:6, 0:3]) == 0


def test_B_matches_virtual_work(p):
    im = InputMap(p.robot)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = np.concatenate([rng.uniform(-1, 1, 3), rng.uniform(-1.2, 1.2, 3), rng.uniform(-1.5, 1.5, 2)])
        u = np.concatenate([rng.uniform(0, 6, 4), rng.uniform(-0.4, 0.4, 2)])
        np.testing.assert_allclose(im.B(q) @ u, virtual_work_generalized_force(p, q, u), atol=1e-6)
        np.testing.assert_array_equal(im.B6(q), im.B(q)[2:8])


def test_literal_HN_differs_and_B_equals_N_at_level(p):
    """At q = 0, B = N (the printed N rows are (yaw, pitch, roll) = what the Euler rows need);
    the literal H N would put the roll moment on the yaw row."""
    im = InputMap(p.robot)
    q0 = np.zeros(8)
    np.testing.assert_allclose(im.B(q0), N_matrix(p.robot), atol=1e-15)
    literal = H_matrix(q0) @ N_matrix(p.robot)
    assert not np.allclose(literal, im.B(q0))


def test_actuator_scale(p):
    q = np.array([0, 0, 1, 0.2, 0.1, -0.1, 0.3, 0.2])
    np.testing.assert_allclose(InputMap(p.robot, 0.9).B(q), 0.9 * InputMap(p.robot).B(q), atol=1e-15)


def test_layout_check(p):
    bad = p.with_overrides({'robot.rotors.spin': [1.0, -1.0, 1.0, -1.0]})
    with pytest.raises(ParameterError, match='robot.rotors.position_x'):
        InputMap(bad.robot)


def test_rotor_gyro(p):
    im = InputMap(p.robot)
    u = hover_input(p)
    Omega = np.sqrt(u[0:4] / p.robot.rotors.k_thrust)
    h = p.robot.rotors.inertia * float(p.robot.rotors.spin @ Omega)
    # level, pure roll rate: tau_B = -(e_x x h e_z) = +h e_y -> the theta row
    dq = np.zeros(8)
    dq[5] = 1.0
    np.testing.assert_allclose(im.rotor_gyro(np.zeros(8), dq, u), [0, 0, 0, 0, h, 0, 0, 0], atol=1e-18)
    # gyroscopic: no power, for any state
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = rng.uniform(-1, 1, 8)
        dq = rng.uniform(-2, 2, 8)
        g = im.rotor_gyro(q, dq, np.concatenate([rng.uniform(0, 6, 4), [0, 0]]))
        assert abs(g @ dq) < 1e-15
        assert np.all(g[[0, 1, 2, 6, 7]] == 0)
    # negative thrust commands are clipped (no imaginary speeds)
    assert np.all(np.isfinite(im.rotor_gyro(np.zeros(8), dq, np.array([-1, 2, 3, 4, 0, 0.0]))))


def test_hover_input(p):
    u = hover_input(p)
    W = p.robot.total_mass * p.robot.gravity
    im = InputMap(p.robot)
    np.testing.assert_allclose(im.B(np.zeros(8)) @ u, [0, 0, W, 0, 0, 0, 0, 0], atol=1e-12)
    assert u[0] == pytest.approx(u[2]) and u[1] == pytest.approx(u[3])
    assert u[4] == 0 and u[5] == 0
    assert np.all(u[0:4] > p.robot.rotors.thrust_min) and np.all(u[0:4] < p.robot.rotors.thrust_max)
    g = p.robot.gamma
    assert (g[0] + g[2]) * u[0] == pytest.approx((g[1] + g[3]) * u[1])     # yaw drag cancels


def test_hover_input_balances_pinocchio_gravity(p):
    dyn = pytest.importorskip('quadmanip_model.dynamics')
    try:
        G = dyn.Dynamics(p.robot).gravity(np.zeros(8))
    except Exception as exc:   # the dynamics module is written concurrently
        pytest.skip(f'dynamics not usable yet: {exc}')
    np.testing.assert_allclose(InputMap(p.robot).B(np.zeros(8)) @ hover_input(p), G, atol=1e-9)
