"""The compiled RK4 tick (quadmanip_sim.compiled_rhs) against the plant's Python path."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_model import compiled
from quadmanip_sim.plant import Plant

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason='numba not importable')

CONTACTS = {
    'environment.stiffness': [3.0, 2.0, 1.0, 0.5, 0.4, 0.3],
    'environment.damping': [0.3, 0.2, 0.1, 0.05, 0.04, 0.03],
    'environment.surface.point': [0.0, 0.0, 0.9], 'environment.surface.normal': [0.1, 0.0, 1.0],
    'environment.surface.stiffness': 2000.0, 'environment.surface.damping': 5.0}


def _pair(monkeypatch, params, scenario):
    """The same plant twice: Python path, compiled path."""
    out = []
    for flag in ('0', '1'):
        monkeypatch.setenv('QUADMANIP_COMPILED', flag)
        out.append(Plant(params, dict(scenario), None))
    assert not out[0].compiled and out[1].compiled
    return out


@pytest.mark.parametrize('kind', ['linear', 'surface', 'none'])
@pytest.mark.parametrize('wind', [True, False])
def test_compiled_tick_equals_python_tick(monkeypatch, params, kind, wind) -> None:
    """Each tick from the same state and command gives the same next state (to round-off), with
    gyroscopics, wind on or off, each contact model, the paper's uncertainty step (all inertias) and
    the mass-matrix-only reading; the surface's switching ticks are refined alike."""
    p = params.with_overrides({'environment.kind': kind, 'wind.enabled': wind, **CONTACTS})
    events = [{'time': 0.1, 'kind': 'uncertainty', 'inertia_scale': 1.1, 'actuator_scale': 0.9},
              {'time': 0.2, 'kind': 'uncertainty', 'inertia_mode': 'mass_matrix'}]
    py, cc = _pair(monkeypatch, p, {'noise': False, 'events': events,
                                    'dq0': [0.1, -0.1, -0.3, 0.2, 0.1, -0.1, 0.5, -0.3]})
    rng = np.random.default_rng(11)
    hover = py.hover_input()
    worst = 0.0
    for _ in range(300):
        cc._x[:] = py._x          # one tick from the same state: no drift to hide or grow
        u = hover * rng.uniform(0.9, 1.1, 6)
        py.step(u)
        cc.step(u)
        worst = max(worst, float(np.max(np.abs(cc._x - py._x))))
    assert worst < 1e-12
    assert cc.refined_ticks == py.refined_ticks
    assert cc.truth().inertia_mode == py.truth().inertia_mode == 'mass_matrix'
    if kind == 'surface':
        assert py.refined_ticks > 0           # the test did cross the surface


def test_compiled_flight_stays_with_python_flight(monkeypatch, params) -> None:
    """2 s of open-loop flight under a perturbed hover command, each path integrating its own state:
    round-off differences do not grow past 1e-9 (the same number of right-hand sides, too)."""
    p = params.with_overrides({'environment.kind': 'linear', **CONTACTS})
    py, cc = _pair(monkeypatch, p, {'noise': False})
    u = py.hover_input() * np.array([1.01, 0.99, 1.0, 1.0, 1.0, 1.0])
    for _ in range(2000):
        py.step(u)
        cc.step(u)
    np.testing.assert_allclose(cc._x, py._x, rtol=0, atol=1e-9)
    assert cc._rk4.evaluations == py._rk4.evaluations


@pytest.mark.parametrize('kind', ['linear', 'surface', 'none'])
def test_compiled_truth_equals_python_truth(monkeypatch, params, kind) -> None:
    """Plant.truth from the compiled truth_terms equals the Python path's (ddq and every recorded
    term, to round-off) at random states and commands, with wind, gyroscopics, each contact model
    (the surface both touching and not) and the uncertainty step; and it satisfies eq:dyn_gen:
    s_M (M ddq + C dq + G) = B u_applied + tau_gyro - tau_w - tau_l."""
    p = params.with_overrides({'environment.kind': kind, 'wind.enabled': True, **CONTACTS})
    events = [{'time': 0.05, 'kind': 'uncertainty', 'inertia_scale': 1.1, 'actuator_scale': 0.9}]
    py, cc = _pair(monkeypatch, p, {'noise': False, 'events': events})
    rng = np.random.default_rng(4)
    hover = py.hover_input()
    keys = ('ddq', 'chi_e', 'dchi_e', 'F_e', 'tau_l', 'F_w', 'tau_w', 'tau_gyro')
    touched = 0
    for k in range(100):
        u = hover * rng.uniform(0.8, 1.2, 6)
        py.step(u)
        cc.step(u)
        x = py._x.copy()
        x[:8] += rng.normal(0, 0.05, 8)
        x[8:] += rng.normal(0, 0.5, 8)
        cc._x[:] = x
        py._x[:] = x
        py._truth_tick = cc._truth_tick = -1
        a, b = py.truth(), cc.truth()
        for key in keys:
            va, vb = np.asarray(getattr(a, key if key != 'F_e' else 'F_e')), np.asarray(getattr(b, key))
            np.testing.assert_allclose(vb, va, rtol=1e-11, atol=1e-11, err_msg=f'{key} at {k}')
        touched += bool(np.any(a.F_e != 0.0))
        s = cc._forces.inertia_scale
        lhs = s * (cc.dynamics.mass_matrix(b.q) @ b.ddq + cc.dynamics.bias(b.q, b.dq))
        rhs = cc.input_map.B(b.q) @ b.u_applied + b.tau_gyro - b.tau_w - b.tau_l
        np.testing.assert_allclose(lhs, rhs, rtol=1e-9, atol=1e-9)
    if kind != 'none':
        assert touched > 0


@pytest.mark.parametrize('gyro', [True, False])
def test_compiled_input_latch_equals_actuators_and_set_input(monkeypatch, params, gyro) -> None:
    """The compiled latch (compiled_rhs.latch_input) leaves the actuators and the held inputs as
    Actuators.apply + _Forces.set_input do: clip counts, u_command / u_clipped / u_applied, body
    wrench, rotor momentum; after the actuator-loss event too. A bad command raises the same error."""
    events = [{'time': 0.02, 'kind': 'uncertainty', 'actuator_scale': [0.9, 1.0, 0.8, 1.0, 0.7, 1.0]}]
    py, cc = _pair(monkeypatch, params, {'noise': False, 'events': events})
    py._forces.gyro = cc._forces.gyro = gyro
    rng = np.random.default_rng(9)
    hover = py.hover_input()
    for k in range(60):
        u = hover * rng.uniform(0.5, 1.5, 6)
        u[rng.integers(0, 6)] = 1e3 * (1 if k % 2 else -1)        # one actuator clipped each tick
        cc._x[:] = py._x
        py.step(u)
        cc.step(u)
        a, b = py.actuators, cc.actuators
        for name in ('clip_low', 'clip_high', 'u_command', 'u_clipped', 'u_applied'):
            np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
        np.testing.assert_allclose(cc._forces._wB, py._forces._wB, rtol=1e-14, atol=1e-12)
        assert cc._forces._wBl == pytest.approx(py._forces._wBl, rel=1e-14, abs=1e-12)
        assert cc._forces._h == pytest.approx(py._forces._h, rel=1e-13, abs=1e-15)
    assert py.actuators.clip_low.sum() > 0 and py.actuators.clip_high.sum() > 0
    assert (py._forces._h != 0.0) == gyro
    for plant in (py, cc):
        with pytest.raises(ValueError, match='not finite'):
            plant.step(np.full(6, np.nan))
        with pytest.raises(ValueError, match='shape'):
            plant.step(np.zeros(5))
