"""The compiled FTRLS update (compiled_ftrls) against FTRLS.update's numpy/LAPACK path."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_estimation.ftrls import FTRLS
from quadmanip_model import compiled

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason='numba not importable')

N_H = 12


def _pair(**kw):
    a = FTRLS(N_H, 0.8, 5.0, 1e-3, 1e-3, **kw)
    b = FTRLS(N_H, 0.8, 5.0, 1e-3, 1e-3, **kw)
    assert a._compiled
    b._compiled = False
    return a, b


CASES = {
    'paper': {},
    'floor': {'floor': 1e-6},
    'factor mode': {'mode': 'factor', 'forgetting_period': 0.01},
    'fixed eta': {'fixed_eta': 0.5},
    'subset': {'mask': [True] * 8 + [False] * 4, 'h0': [0.0] * 8 + [1.0, 2.0, 3.0, 4.0]},
    'rate scale': {'rate_scale': [0.1] * 6 + [10.0] * 6, 'floor': 1e-6},
}


@pytest.mark.parametrize('case', CASES)
def test_compiled_update_equals_the_numpy_path(case) -> None:
    """Same accept/skip decisions, skip reasons, estimates, information matrices and forgetting
    factors over a random stream with a non-finite sample and an all-zero regressor in it."""
    a, b = _pair(**CASES[case])
    rng = np.random.default_rng(5)
    h_true = rng.uniform(-2, 2, N_H)
    h_true[a.known] = a.h[a.known]              # the known parameters are known right
    for k in range(400):
        Y = rng.normal(size=(8, N_H)) * (0.0 if k == 50 else 1.0)
        tau = Y @ h_true + 0.01 * rng.normal(size=8)
        if k == 100:
            tau[3] = math.nan
        ra, rb = a.update(Y, tau), b.update(Y, tau)
        assert ra == rb, k
        assert a.last_skip_reason == b.last_skip_reason
        np.testing.assert_allclose(a.h, b.h, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(a.R_inv, b.R_inv, rtol=1e-10, atol=1e-12)
        assert a.forgetting_factor == pytest.approx(b.forgetting_factor, rel=1e-12)
        assert a.residual_norm == pytest.approx(b.residual_norm, rel=1e-9, abs=1e-12)
    assert a.updates == b.updates and a.skipped == b.skipped >= 1
    np.testing.assert_allclose(a.h[a.estimated], h_true[a.estimated], atol=0.05)


def test_compiled_update_refuses_an_ill_conditioned_information_matrix() -> None:
    """max_condition is enforced on the compiled path too (the factor's diagonal ratio squared)."""
    a, b = _pair(max_condition=10.0)
    Y = np.zeros((8, N_H))
    Y[0, 0] = 1e3                               # one direction informed, the others at 1e-3
    for f in (a, b):
        assert f.update(Y, np.ones(8)) is False
        assert f.last_skip_reason == 'information matrix ill-conditioned'
