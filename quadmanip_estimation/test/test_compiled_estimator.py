"""The compiled estimator tick (compiled_estimator.tick) against ContactEstimator's Python path."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_estimation import compiled_estimator
from quadmanip_estimation.estimator import ContactEstimator
from quadmanip_model import compiled
from quadmanip_model.kinematics import Kinematics
from quadmanip_model.params import Params
from quadmanip_model.regressor import Regressor

from .synthetic import generate

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason='numba not importable')


def _pair(monkeypatch, **overrides):
    """The same estimator twice: Python path, compiled path."""
    out = []
    for flag in ('0', '1'):
        monkeypatch.setenv('QUADMANIP_COMPILED', flag)
        out.append(ContactEstimator(Params.load(), warmup_time=0.5, **overrides))
    assert out[0]._kernel_static is None and out[1]._kernel_static is not None
    return out


CASES = {
    'default': {},
    'dob target': {'target': 'dob'},
    'no input column, factor mode': {'input_effectiveness': False, 'forgetting_mode': 'factor'},
    'gravity parameters, no wind': {'input_effectiveness': False, 'inertial_parameters': 'gravity',
                                    'estimate_wind': False},
}


@pytest.mark.parametrize('case', CASES)
def test_compiled_estimator_follows_the_python_path(monkeypatch, case) -> None:
    """3 s of a synthetic contact trajectory (eq:reg_tot exactly, a stiffness step at 1.5 s, sensor
    noise, yaw through +-pi so the unwrapping acts, a non-finite sample): both paths make the same
    accept/skip decisions and their estimates stay equal to round-off (each on its own state)."""
    py, cc = _pair(monkeypatch, **CASES[case])
    reg, kin = Regressor(Params.load().robot), Kinematics(Params.load().robot)
    h0 = py.h[:reg.n_h].copy()
    h1 = h0.copy()
    h1[reg.sl_l][:6] = [40.0, 30.0, 60.0, 2.0, 3.0, 1.0]
    h2 = h1.copy()
    h2[reg.sl_l][:6] *= 1.5
    rng = np.random.default_rng(3)
    worst = 0.0
    for k, s in enumerate(generate(reg, kin, lambda t: h1 if t < 1.5 else h2, 3.0)):
        q = s.q + rng.normal(0, 1e-3, 8)
        q[3] += 3.0                                 # yaw about +-pi: the Euler angles wrap
        tau = s.tau.copy()
        if k == 700:
            tau[2] = math.nan
        tdh = tau + rng.normal(0, 0.1, 8)
        Fa = py.step(q, tau, tdh).copy()
        Fb = cc.step(q, tau, tdh).copy()
        assert py.accepted == cc.accepted, k
        assert (py.ftrls.updates, py.ftrls.skipped, py.ftrls.last_skip_reason, py.ticks) == \
            (cc.ftrls.updates, cc.ftrls.skipped, cc.ftrls.last_skip_reason, cc.ticks), k
        scale = max(1.0, float(np.abs(Fa).max()))
        worst = max(worst, float(np.abs(Fa - Fb).max()) / scale,
                    float(np.abs(py.h - cc.h).max()) / max(1.0, float(np.abs(py.h).max())))
        for a in ('chi_hat', 'dchi_hat', '_chi_m', '_tau_f'):
            np.testing.assert_allclose(getattr(cc, a), getattr(py, a), rtol=1e-9, atol=1e-9, err_msg=f'{a} at {k}')
    assert worst < 1e-8
    np.testing.assert_allclose(cc._svf.x, py._svf.x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(cc.ftrls.R_inv, py.ftrls.R_inv, rtol=1e-8, atol=1e-9)
    assert py.ftrls.updates > 2000 and py.ftrls.skipped >= 1


def test_compiled_estimator_compiles_nothing_in_its_ticks(monkeypatch) -> None:
    """The kernel is compiled (or loaded) once at construction for the argument types of the ticks:
    no second signature appears when it runs."""
    monkeypatch.setenv('QUADMANIP_COMPILED', '1')
    est = ContactEstimator(Params.load(), warmup_time=0.01)
    n0 = len(compiled_estimator.tick.signatures)
    assert n0 >= 1
    q = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.2, 0.3])
    for k in range(40):
        est.step(q + 1e-4 * k, np.ones(8), np.ones(8))
    assert est.ftrls.updates > 0
    assert len(compiled_estimator.tick.signatures) == n0
