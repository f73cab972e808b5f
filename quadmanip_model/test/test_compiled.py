"""The compiled kernels (quadmanip_model.compiled) against Pinocchio, the model they are read off."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from quadmanip_model import compiled
from quadmanip_model.dynamics import NQ, Dynamics
from quadmanip_model.params import Params

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason='numba not importable')


@pytest.fixture(scope='module')
def dyn() -> Dynamics:
    return Dynamics(Params.load().robot)


def _states(n: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = rng.uniform(-np.pi, np.pi, NQ)
        q[0:3] = rng.uniform(-2.0, 2.0, 3)
        q[4] = rng.uniform(-1.3, 1.3)
        yield q, rng.uniform(-3.0, 3.0, NQ), rng.uniform(-30.0, 30.0, NQ)


@pytest.mark.parametrize('scale', [1.0, 1.1])
def test_aba_equals_pinocchio(dyn, scale) -> None:
    """ddq of the compiled ABA = pin.aba on random states, torques and a scaled model (every mass
    and inertia x scale), to round-off relative to |ddq|."""
    d = dyn.scaled(scale)
    ch = compiled.ChainArrays.from_model(d.model, d.ee_frame_id).as_tuple()
    ws = compiled.workspace(NQ)
    ddq = np.empty(NQ)
    for q, dq, tau in _states(100):
        ref = pin.aba(d.model, d.data, q, dq, tau)
        compiled.aba(ch, q, dq, tau, ddq, ws)
        np.testing.assert_allclose(ddq, ref, rtol=0, atol=1e-12 * max(1.0, np.abs(ref).max()))


def test_aba_solves_the_equations_of_motion(dyn) -> None:
    """Physics, not only agreement: M ddq + C dq + G = tau (RNEA of the result), and at rest with
    tau = G(q) the robot does not accelerate (the gravity fixed point)."""
    ch = compiled.ChainArrays.from_model(dyn.model, dyn.ee_frame_id).as_tuple()
    ws = compiled.workspace(NQ)
    ddq = np.empty(NQ)
    for q, dq, tau in _states(30, seed=5):
        compiled.aba(ch, q, dq, tau, ddq, ws)
        np.testing.assert_allclose(dyn.inverse(q, dq, ddq), tau, rtol=0, atol=1e-10)
        compiled.aba(ch, q, np.zeros(NQ), dyn.gravity(q), ddq, ws)
        np.testing.assert_allclose(ddq, 0.0, rtol=0, atol=1e-12)


def test_frame_jacobian_equals_pinocchio(dyn) -> None:
    """End-effector placement and LOCAL_WORLD_ALIGNED Jacobian = Pinocchio's."""
    ch = compiled.ChainArrays.from_model(dyn.model, dyn.ee_frame_id).as_tuple()
    ws = compiled.workspace(NQ)
    p_e, R_e, J = np.empty(3), np.empty((3, 3)), np.empty((6, NQ))
    for q, _, _ in _states(50, seed=7):
        ref = pin.computeFrameJacobian(dyn.model, dyn.data, q, dyn.ee_frame_id,
                                       pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        oMf = dyn.data.oMf[dyn.ee_frame_id]
        compiled.frame_jacobian(ch, q, p_e, R_e, J, ws)
        np.testing.assert_allclose(J, ref, rtol=0, atol=1e-13)
        np.testing.assert_allclose(p_e, oMf.translation, rtol=0, atol=1e-13)
        np.testing.assert_allclose(R_e, oMf.rotation, rtol=0, atol=1e-13)


def test_chain_arrays_refuse_what_the_kernels_cannot_do() -> None:
    """A free-flyer joint or a branch is refused with the joint named, not computed wrongly."""
    m = pin.Model()
    m.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), 'floating')
    with pytest.raises(ValueError, match="'floating'.*JointModelFreeFlyer"):
        compiled.ChainArrays.from_model(m, 0)
    m = pin.Model()
    m.addJoint(0, pin.JointModelRX(), pin.SE3.Identity(), 'a')
    m.addJoint(0, pin.JointModelRY(), pin.SE3.Identity(), 'b')
    with pytest.raises(ValueError, match="'b' has parent 0"):
        compiled.ChainArrays.from_model(m, 0)


def test_enabled_follows_the_environment(monkeypatch) -> None:
    monkeypatch.setenv('QUADMANIP_COMPILED', '0')
    assert not compiled.enabled()
    monkeypatch.setenv('QUADMANIP_COMPILED', '1')
    assert compiled.enabled()
    monkeypatch.delenv('QUADMANIP_COMPILED')
    assert compiled.enabled()


@pytest.mark.parametrize('rates, derivatives', [(False, False), (True, False), (True, True)])
def test_kinematics_evaluate_equals_the_python_expressions(rates, derivatives) -> None:
    """The compiled Kinematics.evaluate writes every quantity of the state equal (to round-off) to
    the Python expressions, whichever of the rates and derivatives are asked for."""
    from quadmanip_model.kinematics import KinematicState, Kinematics
    kin = Kinematics(Params.load().robot)
    assert kin._compiled
    a, b = KinematicState(), KinematicState()
    for q, dq, _ in _states(100, seed=9):
        d = dq if rates else None
        kin.evaluate(q, d, a, derivatives=derivatives)
        kin._evaluate_python(q, d, b, derivatives)
        assert a.has_rates == b.has_rates == rates
        np.testing.assert_allclose(a.buf, b.buf, rtol=0, atol=1e-13)


def test_kinematics_evaluate_singular_raises_as_the_python_path() -> None:
    """At theta_e = 90 deg both paths raise ValueError and leave the same chi_e behind."""
    from quadmanip_model.kinematics import KinematicState, Kinematics
    kin = Kinematics(Params.load().robot)
    q = np.zeros(NQ)
    q[4] = np.pi / 2                     # base pitch 90 deg, arm straight: theta_e = 90 deg
    a, b = KinematicState(), KinematicState()
    with pytest.raises(ValueError, match='singular'):
        kin.evaluate(q, np.ones(NQ), a)
    with pytest.raises(ValueError, match='singular'):
        kin._evaluate_python(q, np.ones(NQ), b, True)
    np.testing.assert_allclose(a.chi_e, b.chi_e, rtol=0, atol=1e-15)


def test_joint_torque_regressor_equals_pinocchio(dyn) -> None:
    """Y (8, 80) of the compiled regressor = pin.computeJointTorqueRegressor, and Y h = RNEA for
    the model's own parameters (physics, not only agreement)."""
    ch = compiled.ChainArrays.from_model(dyn.model, dyn.ee_frame_id).as_tuple()
    ws = compiled.workspace(NQ)
    Y, Yb, F = np.empty((NQ, 10 * NQ)), np.empty((6, 10)), np.empty((6, 10))
    h = np.concatenate([dyn.model.inertias[j].toDynamicParameters() for j in range(1, NQ + 1)])
    for q, dq, ddq in _states(50, seed=13):
        ref = pin.computeJointTorqueRegressor(dyn.model, dyn.data, q, dq, ddq)
        compiled.joint_torque_regressor(ch, q, dq, ddq, Y, ws, Yb, F)
        np.testing.assert_allclose(Y, ref, rtol=0, atol=1e-12 * max(1.0, np.abs(ref).max()))
        tau = dyn.inverse(q, dq, ddq)
        np.testing.assert_allclose(Y @ h, tau, rtol=0, atol=1e-10 * max(1.0, np.abs(tau).max()))


def test_regressor_Y_equals_the_python_path() -> None:
    """Regressor.Y (eq:reg_tot) compiled = through Pinocchio and numpy, into a whole array and into
    a column block of a wider one (the estimator's layout)."""
    from quadmanip_model.regressor import Regressor
    reg = Regressor(Params.load().robot)
    assert reg._kernel is not None
    rng = np.random.default_rng(17)
    wide = np.full((NQ, reg.n_h + 1), 7.0)
    ref = np.empty((NQ, reg.n_h))
    for q, dq, ddq in _states(50, seed=19):
        chi, dchi = rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 6)
        reg._Y_python(q, dq, ddq, chi, dchi, ref)
        tol = 1e-13 * max(1.0, np.abs(ref).max())
        np.testing.assert_allclose(reg.Y(q, dq, ddq, chi, dchi), ref, rtol=0, atol=tol)
        reg.Y(q, dq, ddq, chi, dchi, out=wide[:, :reg.n_h])
        np.testing.assert_allclose(wide[:, :reg.n_h], ref, rtol=0, atol=tol)
        assert np.all(wide[:, reg.n_h] == 7.0)          # the column beside the block untouched


def test_input_matrix_equals_the_numpy_products() -> None:
    """InputMap.B compiled = R_b PN, T_b^T R_b PN, PN by numpy, nominal and with an actuator loss."""
    from quadmanip_model.input_map import InputMap
    robot = Params.load().robot
    for scale in (1.0, 0.9):
        im = InputMap(robot, scale)
        assert im._compiled
        for q, _, _ in _states(50, seed=29):
            ref = im._B_numpy(q)
            np.testing.assert_allclose(im.B(q), ref, rtol=0, atol=1e-15 * max(1.0, np.abs(ref).max()))


def test_all_finite_is_numpys_check() -> None:
    """all_finite(a) == np.isfinite(a).all() for vectors, strided views, NaN/inf anywhere, empty,
    and (through numpy) other shapes and types."""
    rng = np.random.default_rng(31)
    cases = [np.zeros(0), np.ones(8), np.arange(12.0)[::3], np.zeros((2, 3)), np.arange(5), [1.0, 2.0]]
    for bad in (np.nan, np.inf, -np.inf):
        for i in range(6):
            v = rng.normal(size=6)
            v[i] = bad
            cases += [v, np.concatenate([v, v])[::2]]
        m = np.zeros((2, 3))
        m[1, 2] = bad
        cases.append(m)
    for a in cases:
        assert compiled.all_finite(a) is bool(np.isfinite(a).all()), a
