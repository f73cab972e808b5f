"""environment.py: eq:Tl (linear and unilateral surface), eq:Vwz, eq:Fw, eq:Fwxy."""
import math

import numpy as np
import pytest

from quadmanip_model.environment import (LinearContact, NoContact, SurfaceContact, Wind,
                                         contact_generalized, make_contact)
from quadmanip_model.kinematics import Kinematics
from quadmanip_model.params import ParameterError, Params


@pytest.fixture(scope='module')
def p():
    return Params.load()


def test_linear_contact_eq_Tl(p):
    c = LinearContact.from_params(p.environment)
    chi = np.array([1.0, -2.0, 0.5, 0.1, 0.2, -0.3])
    dchi = np.array([0.5, 0.1, -1.0, 0.0, 2.0, 1.0])
    np.testing.assert_allclose(c.wrench(chi, dchi), 0.1 * chi + 0.01 * dchi, atol=1e-15)
    c.set_parameters(np.arange(6.0), 2.0)
    np.testing.assert_allclose(c.wrench(chi, dchi), np.arange(6.0) * chi + 2.0 * dchi)
    with pytest.raises(ParameterError, match='environment.stiffness'):
        c.set_parameters([-1.0] * 6, 0.0)


def test_power_consistency(p):
    """F_e . dchi_e = tau_l . dq with tau_l = J_chi^T F_e."""
    kin = Kinematics(p.robot)
    rng = np.random.default_rng(0)
    c = LinearContact([1, 2, 3, 4, 5, 6], [0.1] * 6)
    for _ in range(5):
        q = rng.uniform(-0.5, 0.5, 8)
        dq = rng.uniform(-1, 1, 8)
        chi, dchi = kin.end_effector(q), kin.ee_rate(q, dq)
        F = c.wrench(chi, dchi)
        tau_l = contact_generalized(kin.task_jacobian(q), F)
        assert tau_l @ dq == pytest.approx(F @ dchi, abs=1e-12)


def test_surface_contact_unilateral():
    s = SurfaceContact([0, 0, 0.5], [0, 0, 3.0], stiffness=100.0, damping=2.0)
    dchi0 = np.zeros(6)
    above = np.array([0, 0, 0.6, 0, 0, 0.0])
    np.testing.assert_array_equal(s.wrench(above, -np.ones(6)), np.zeros(6))   # not touching
    inside = np.array([0.3, -0.1, 0.49, 0.2, 0.1, 0.0])
    # EE pushes down (-n) on the surface with k depth
    np.testing.assert_allclose(s.wrench(inside, dchi0), [0, 0, -100.0 * 0.01, 0, 0, 0], atol=1e-12)
    # moving in (dz < 0) adds damping; moving out fast would pull -> clipped at 0
    np.testing.assert_allclose(s.wrench(inside, np.array([0, 0, -0.1, 0, 0, 0]))[2], -(1.0 + 0.2))
    np.testing.assert_array_equal(s.wrench(inside, np.array([0, 0, 10.0, 0, 0, 0])), np.zeros(6))
    s.set_parameters(1000.0, 0.0)
    np.testing.assert_allclose(s.wrench(inside, dchi0)[2], -10.0)
    with pytest.raises(ParameterError, match='environment.surface.damping'):
        s.set_parameters(1.0, float('nan'))
    with pytest.raises(ParameterError, match='normal'):
        SurfaceContact([0, 0, 0], [0, 0, 0], 1.0, 1.0)


def test_surface_contact_generalized_force_is_force_at_ee(p):
    kin = Kinematics(p.robot)
    s = SurfaceContact([0.1, 0.0, 1.0], [0.3, 0.2, 1.0], 50.0, 1.0)
    q = np.array([0.1, 0.0, 1.0 + p.robot.L0 + p.robot.L1 + p.robot.L2 - 0.02, 0.2, 0.1, -0.1, 0.3, -0.2])
    dq = np.array([0.1, -0.2, -0.3, 0.1, 0.2, 0.0, 0.5, -0.5])
    chi, dchi = kin.end_effector(q), kin.ee_rate(q, dq)
    F = s.wrench(chi, dchi)
    assert F[2] < 0 and np.all(F[3:] == 0)
    f_env = -F[0:3]                                   # surface on the end-effector
    J_p = kin.velocity_jacobian(q)[0:3]
    np.testing.assert_allclose(contact_generalized(kin.task_jacobian(q), F), -(J_p.T @ f_env), atol=1e-12)


def test_make_contact(p):
    assert isinstance(make_contact(p.environment), LinearContact)
    assert isinstance(make_contact(p.with_overrides({'environment.kind': 'none'}).environment), NoContact)


def test_wind_eq_Fwxy_by_hand(p):
    w = Wind(p.wind)
    k = 0.61 * (3.0 / 1.0) ** 2
    c45 = math.cos(math.pi / 4)
    expected = [k * 0.16 * c45, k * 0.032 * c45, k * 0.16 * c45, k * 0.032 * c45]
    np.testing.assert_allclose(w.coefficients(), expected, rtol=1e-14)
    q = np.array([0.3, -0.2, 2.0, 0.5, 0.1, -0.2, 0.0, 0.0])
    Fwx = expected[0] * 4 * math.sin(0.1) + expected[1] * 4 * math.cos(0.1)
    Fwy = expected[2] * 4 * math.sin(-0.2) + expected[3] * 4 * math.cos(-0.2)
    np.testing.assert_allclose(w.force(q), [Fwx, Fwy, 0.0], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(w.force_basis(q) @ w.coefficients(), w.force(q), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(w.generalized(q), [-Fwx, -Fwy, 0, 0, 0, 0, 0, 0], rtol=1e-13, atol=1e-15)
    # eq:Vwz, eq:Fw
    assert w.speed(2.0) == pytest.approx(6.0)
    assert w.pressure_force(2.0, 0.16) == pytest.approx(0.61 * 0.16 * 36.0)
    off = Wind(p.with_overrides({'wind.enabled': False}).wind)
    np.testing.assert_array_equal(off.force(q), np.zeros(3))
