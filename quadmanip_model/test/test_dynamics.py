"""Tests of quadmanip_model.dynamics (eq:dyn_gen, eq:M_pro, eq:d/dt_pro)."""
from __future__ import annotations

import importlib

import numpy as np
import pytest

from quadmanip_model.dynamics import NQ, Dynamics
from quadmanip_model.params import Params


@pytest.fixture(scope='module')
def params() -> Params:
    return Params.load()


@pytest.fixture(scope='module')
def dyn(params: Params) -> Dynamics:
    return Dynamics(params.robot)


def random_state(rng: np.random.Generator, theta_max: float = 1.3) -> tuple[np.ndarray, np.ndarray]:
    """q with |theta| < theta_max (away from the ZYX singularity) and a nonzero dq on every joint."""
    q = np.empty(NQ)
    q[0:3] = rng.uniform(-2.0, 2.0, 3)
    q[3] = rng.uniform(-np.pi, np.pi)
    q[4] = rng.uniform(-theta_max, theta_max)
    q[5] = rng.uniform(-np.pi, np.pi)
    q[6:8] = rng.uniform(-np.pi, np.pi, 2)
    dq = rng.uniform(-2.0, 2.0, NQ)
    return q, dq


def _optional(name: str):
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


# --- hand-made rigid-body quantities (no Pinocchio) ------------------------------------------
def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rod_inertia_com(m: float, length: float, r: float) -> np.ndarray:
    """Uniform solid cylinder along z, about its CoM, in its own axes."""
    ixx = m * (3 * r * r + length * length) / 12.0
    return np.diag([ixx, ixx, 0.5 * m * r * r])


def _parallel_axis(m: float, d: np.ndarray) -> np.ndarray:
    return m * (np.dot(d, d) * np.eye(3) - np.outer(d, d))


def composite_body(params: Params, q: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(total mass, CoM in world, inertia about the CoM in world axes) of the locked robot at q."""
    rb, arm = params.robot.base, params.robot.arm
    L0, L1, L2 = arm.link_lengths
    m0, m1, m2 = arm.link_masses
    r = arm.link_radius
    p_b = q[0:3]
    R_b = _rz(q[3]) @ _ry(q[4]) @ _rx(q[5])
    R_1 = R_b @ _rx(q[6])
    R_2 = R_1 @ _ry(q[7])
    ez = np.array([0.0, 0.0, 1.0])
    p_j1 = p_b - L0 * R_b @ ez
    p_j2 = p_j1 - L1 * R_1 @ ez
    bodies = [  # (mass, CoM world, inertia about own CoM in world axes)
        (rb.mass, p_b, R_b @ np.diag(rb.inertia) @ R_b.T),
        (m0, p_b - 0.5 * L0 * R_b @ ez, R_b @ _rod_inertia_com(m0, L0, r) @ R_b.T),
        (m1, p_j1 - 0.5 * L1 * R_1 @ ez, R_1 @ _rod_inertia_com(m1, L1, r) @ R_1.T),
        (m2, p_j2 - 0.5 * L2 * R_2 @ ez, R_2 @ _rod_inertia_com(m2, L2, r) @ R_2.T),
    ]
    mass = sum(b[0] for b in bodies)
    com = sum(b[0] * b[1] for b in bodies) / mass
    inertia = sum(b[2] + _parallel_axis(b[0], b[1] - com) for b in bodies)
    return mass, com, inertia


def zyx_axes(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World directions of the psi, theta, phi rotation axes (columns of T, eq:Tb)."""
    e1 = np.array([0.0, 0.0, 1.0])
    e2 = _rz(q[3]) @ np.array([0.0, 1.0, 0.0])
    e3 = _rz(q[3]) @ _ry(q[4]) @ np.array([1.0, 0.0, 0.0])
    return e1, e2, e3


# --- tests -----------------------------------------------------------------------------------
def test_model_structure(dyn: Dynamics, params: Params) -> None:
    assert dyn.model.nq == NQ and dyn.model.nv == NQ
    assert dyn.total_mass == pytest.approx(params.robot.base.mass + float(np.sum(params.robot.arm.link_masses)))
    np.testing.assert_allclose(dyn.model.gravity.linear, [0.0, 0.0, -params.robot.gravity])
    # R_b = Rz Ry Rx (eq:Rb) and the hanging arm at q = 0
    q = np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6, 0.0, 0.0])
    oMe = dyn.ee_placement(q)
    R_b = _rz(q[3]) @ _ry(q[4]) @ _rx(q[5])
    np.testing.assert_allclose(oMe.rotation, R_b, atol=1e-14)
    np.testing.assert_allclose(oMe.translation, q[0:3] - R_b @ [0, 0, np.sum(params.robot.arm.link_lengths)],
                               atol=1e-14)


def test_mass_matrix_spd(dyn: Dynamics) -> None:
    """eq:M_pro: M symmetric positive definite over 200 random q."""
    rng = np.random.default_rng(1)
    lam = []
    for _ in range(200):
        q, _ = random_state(rng)
        M = dyn.mass_matrix(q)
        np.testing.assert_array_equal(M, M.T)
        w = np.linalg.eigvalsh(M)
        assert w[0] > 0.0
        lam.append((w[0], w[-1]))
    lam = np.array(lam)
    assert lam[:, 0].min() > 1e-6 and lam[:, 1].max() < 10.0


def test_skew_symmetry(dyn: Dynamics) -> None:
    """eq:d/dt_pro: dM/dt - 2 C skew-symmetric (central differences, h = 1e-6)."""
    rng = np.random.default_rng(2)
    h = 1e-6
    for _ in range(20):
        q, dq = random_state(rng)
        dM = (dyn.mass_matrix(q + h * dq) - dyn.mass_matrix(q - h * dq)) / (2 * h)
        C = dyn.coriolis_matrix(q, dq)
        N = dM - 2 * C
        scale = np.abs(C).max()
        assert np.abs(N + N.T).max() < 1e-7 * scale
        nu = rng.normal(size=NQ)
        assert abs(nu @ N @ nu) < 1e-7 * scale * (nu @ nu)


def test_bias_inverse_forward(dyn: Dynamics) -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, dq = random_state(rng)
        ddq = rng.normal(size=NQ)
        M, C, G = dyn.mass_matrix(q), dyn.coriolis_matrix(q, dq), dyn.gravity(q)
        np.testing.assert_allclose(dyn.bias(q, dq), C @ dq + G, rtol=0, atol=1e-12)
        tau = dyn.inverse(q, dq, ddq)
        np.testing.assert_allclose(tau, M @ ddq + C @ dq + G, rtol=0, atol=1e-12)
        np.testing.assert_allclose(dyn.forward(q, dq, tau), ddq, rtol=0, atol=1e-9)


def test_inertia_scale(params: Params, dyn: Dynamics) -> None:
    """A 10 % heavier plant scales M, C and G together; M-only scaling is literal."""
    s = 1.1
    dyn_s = Dynamics(params.robot, inertia_scale=s)
    assert dyn.scaled(s).total_mass == pytest.approx(dyn_s.total_mass)
    rng = np.random.default_rng(4)
    for _ in range(10):
        q, dq = random_state(rng)
        for a, b in ((dyn_s.mass_matrix(q), dyn.mass_matrix(q)),
                     (dyn_s.coriolis_matrix(q, dq), dyn.coriolis_matrix(q, dq)),
                     (dyn_s.gravity(q), dyn.gravity(q))):
            np.testing.assert_allclose(a, s * b, rtol=0, atol=1e-12 * np.abs(b).max())
        np.testing.assert_allclose(dyn.mass_matrix_scaled(q, s), s * dyn.mass_matrix(q), rtol=1e-15)
        tau = rng.normal(size=NQ)
        ddq = dyn.forward_mass_scaled(q, dq, tau, s)
        np.testing.assert_allclose(s * dyn.mass_matrix(q) @ ddq + dyn.bias(q, dq), tau, atol=1e-10)
    with pytest.raises(ValueError):
        Dynamics(params.robot, inertia_scale=0.0)


def test_energy_conservation(dyn: Dynamics) -> None:
    """No inputs (tau = 0): kinetic + gravity potential conserved over 10 s, RK4 with dt = 1e-4."""
    q = np.array([0.0, 0.0, 1.0, 0.2, 0.1, -0.1, 0.3, -0.4])
    dq = np.array([0.3, -0.2, 0.1, 0.5, -0.4, 0.6, 2.0, -1.5])
    tau = np.zeros(NQ)
    fwd = dyn.forward
    dt, steps = 1e-4, 100_000
    E0 = sum(dyn.energy(q, dq))
    K0 = dyn.energy(q, dq)[0]
    drift, k_max = 0.0, K0
    for k in range(steps):
        a1 = fwd(q, dq, tau)
        q2, v2 = q + 0.5 * dt * dq, dq + 0.5 * dt * a1
        a2 = fwd(q2, v2, tau)
        q3, v3 = q + 0.5 * dt * v2, dq + 0.5 * dt * a2
        a3 = fwd(q3, v3, tau)
        q4, v4 = q + dt * v3, dq + dt * a3
        a4 = fwd(q4, v4, tau)
        q = q + dt / 6.0 * (dq + 2 * v2 + 2 * v3 + v4)
        dq = dq + dt / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        if k % 1000 == 999:
            kin, pot = dyn.energy(q, dq)
            drift = max(drift, abs(kin + pot - E0))
            k_max = max(k_max, kin)
    # relative to the largest kinetic energy reached (free fall: ~5.8 kJ after 10 s) and, stricter,
    # to the initial kinetic energy of the internal motion
    assert drift / k_max < 1e-6
    assert drift / K0 < 1e-6
    assert np.all(np.isfinite(q))


def test_newton_euler_locked_arm(params: Params, dyn: Dynamics) -> None:
    """Arm locked (ddtheta1 = ddtheta2 = 0 by joint torques): the robot is one rigid body, so the
    base accelerations from forward() must satisfy m a_c = F + m g_vec and I_c dw + w x I_c w = tau_c,
    with mass, CoM and I_c computed by hand (parallel-axis theorem)."""
    rng = np.random.default_rng(5)
    g_vec = np.array([0.0, 0.0, -params.robot.gravity])
    for _ in range(20):
        q, dq = random_state(rng)
        dq[6:8] = 0.0  # locked arm
        F = rng.normal(size=3) * 5.0          # force at the base origin, world [N]
        tau_w = rng.normal(size=3) * 0.5      # torque, world [N m]
        e1, e2, e3 = zyx_axes(q)
        T = np.column_stack((e1, e2, e3))     # omega = T dPhi (eq:Tb)
        gen = np.zeros(NQ)
        gen[0:3] = F
        gen[3:6] = T.T @ tau_w                # generalized force of the wrench on the base
        # constrained forward dynamics: tau on joints 1, 2 so that ddtheta = 0 (forward is affine in tau)
        a0 = dyn.forward(q, dq, gen)
        A = np.column_stack([dyn.forward(q, dq, gen + np.eye(NQ)[j]) - a0 for j in (6, 7)])
        lam = np.linalg.solve(A[6:8], -a0[6:8])
        ddq = a0 + A @ lam
        assert np.abs(ddq[6:8]).max() < 1e-10
        np.testing.assert_allclose(dyn.inverse(q, dq, ddq), gen + np.r_[np.zeros(6), lam], atol=1e-9)

        mass, com, I_c = composite_body(params, q)
        np.testing.assert_allclose(dyn.com(q), com, atol=1e-14)
        dphi, ddphi = dq[3:6], ddq[3:6]
        w = T @ dphi
        dw = (T @ ddphi + dphi[0] * dphi[1] * np.cross(e1, e2)
              + dphi[2] * np.cross(dphi[0] * e1 + dphi[1] * e2, e3))
        rc = com - q[0:3]
        a_c = ddq[0:3] + np.cross(dw, rc) + np.cross(w, np.cross(w, rc))
        np.testing.assert_allclose(mass * a_c, F + mass * g_vec, rtol=1e-9, atol=1e-9 * np.abs(F).max())
        tau_c = tau_w + np.cross(q[0:3] - com, F)
        lhs = I_c @ dw + np.cross(w, I_c @ w)
        np.testing.assert_allclose(lhs, tau_c, rtol=1e-9, atol=1e-9 * np.abs(tau_c).max())


def test_hover(params: Params, dyn: Dynamics) -> None:
    """Level base, hanging arm: a hover u with B u = G(q) gives ddq = 0 (to 1e-9)."""
    q = np.array([0.5, -0.3, 1.0, 0.7, 0.0, 0.0, 0.0, 0.0])
    dq = np.zeros(NQ)
    G = dyn.gravity(q)
    np.testing.assert_allclose(G, [0, 0, dyn.total_mass * params.robot.gravity, 0, 0, 0, 0, 0], atol=1e-12)
    im = _optional('quadmanip_model.input_map')
    if im is not None and hasattr(im, 'InputMap'):
        B = im.InputMap(params.robot).B(q)
    else:  # eq:N with H = blkdiag(R_b, T_b^T R_b, I2) (eq:H)
        rot = params.robot.rotors
        gam = rot.k_drag / rot.k_thrust
        d = rot.arm_length
        N = np.zeros((8, 6))
        N[2, 0:4] = 1.0
        N[3, 0:4] = [gam[0], -gam[1], gam[2], -gam[3]]
        N[4, 0:4] = [-d, 0, d, 0]
        N[5, 0:4] = [0, -d, 0, d]
        N[6, 4] = N[7, 5] = 1.0
        R_b = _rz(q[3]) @ _ry(q[4]) @ _rx(q[5])
        T = np.column_stack(zyx_axes(q))
        H = np.zeros((8, 8))
        H[0:3, 0:3] = R_b
        H[3:6, 3:6] = T.T @ R_b
        H[6:8, 6:8] = np.eye(2)
        B = H @ N
    hover = getattr(im, 'hover_input', None) if im is not None else None
    if hover is not None:
        u = np.asarray(hover(params.robot))
    else:
        u = np.linalg.lstsq(B, G, rcond=None)[0]
    np.testing.assert_allclose(B @ u, G, atol=1e-9)
    assert np.abs(dyn.forward(q, dq, B @ u)).max() < 1e-9


def test_ee_placement_matches_kinematics(params: Params, dyn: Dynamics) -> None:
    kin_mod = _optional('quadmanip_model.kinematics')
    if kin_mod is None or not hasattr(kin_mod, 'Kinematics'):
        pytest.skip('quadmanip_model.kinematics not available yet')
    kin = kin_mod.Kinematics(params.robot)
    rng = np.random.default_rng(6)
    for _ in range(50):
        q, _ = random_state(rng)
        oMe = dyn.ee_placement(q)
        p_e, R_e = kin.base_to_ee(q)
        np.testing.assert_allclose(p_e, oMe.translation, atol=1e-12)
        np.testing.assert_allclose(R_e, oMe.rotation, atol=1e-12)
        chi = kin.end_effector(q)
        np.testing.assert_allclose(chi[0:3], oMe.translation, atol=1e-12)
        np.testing.assert_allclose(kin_mod.rot_zyx(*chi[3:6]), oMe.rotation, atol=1e-12)
