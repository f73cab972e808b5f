"""The compiled eq:qdd_des (compiled_qdd.solve) against TaskToJoint's numpy/LAPACK path."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_control.impedance import TaskToJoint
from quadmanip_model import compiled
from quadmanip_model.kinematics import KinematicState, Kinematics
from quadmanip_model.params import Params

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason='numba not importable')


@pytest.mark.parametrize('inversion', ['full', 'decoupled'])
def test_compiled_solve_equals_the_numpy_path(inversion) -> None:
    """Same ddzeta_des (to round-off), singular flags and s_min on random states, with a threshold
    that makes some of them take the damped inverse."""
    kin = Kinematics(Params.load().robot)
    t2j = TaskToJoint(kin, damping_threshold=0.3, inversion=inversion)
    assert t2j._compiled
    ks = KinematicState()
    rng = np.random.default_rng(23)
    damped = 0
    for _ in range(200):
        q = rng.uniform(-1.2, 1.2, 8)
        dq = rng.uniform(-2, 2, 8)
        kin.evaluate(q, dq, ks)
        args = (ks.J_v, ks.dJ_v, ks.Q_e, ks.dQ_e, rng.uniform(-3, 3, 6), rng.uniform(-1, 1, 6),
                rng.uniform(-2, 2, 2), dq)
        x_ref, sing_ref, smin_ref = t2j._solve_numpy(*args)
        x_ref = x_ref.copy()
        x = t2j.solve(args[0], args[1], args[2], args[3], dq, *args[4:7], dq).copy()
        assert t2j.singular == sing_ref
        assert t2j.s_min == pytest.approx(smin_ref, rel=1e-12, abs=1e-15)
        np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-11 * max(1.0, np.abs(x_ref).max()))
        damped += sing_ref
    assert 0 < damped < 200             # both branches were exercised


def test_compiled_solve_is_never_nan() -> None:
    """A non-finite Jacobian gives x = 0, singular, s_min = 0, as damped_solve does."""
    kin = Kinematics(Params.load().robot)
    t2j = TaskToJoint(kin)
    J_v = np.zeros((6, 8))
    J_v[2, 3] = math.nan
    z6 = np.zeros((6, 6))
    x = t2j.solve(J_v, np.zeros((6, 8)), z6, z6, np.zeros(8), np.ones(6), np.zeros(6), np.zeros(2))
    assert np.all(x == 0.0) and t2j.singular and t2j.s_min == 0.0 and t2j.singular_count == 1
