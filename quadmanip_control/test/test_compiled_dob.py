"""The compiled DOb stage tick (compiled_dob.tick) against DObStage's Python path."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_control.controller import Controller
from quadmanip_model import compiled
from quadmanip_model.params import Params

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason='numba not importable')

Q0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.2, 0.3])


def _observable(stage):
    """Everything a DObStage tick writes that anything reads, as one vector, and its counters."""
    vec = np.concatenate([stage.u, stage.u_safe, stage.tau, stage.tau_cmd, stage.tau_dis_hat, stage.dq_hat,
                          stage.state_vector(), stage.sigma_r, stage.sigma_r_filtered,
                          stage.ref_filter.dout, stage.ddsigma_des, stage.alloc.u, stage.q_last])
    counts = (stage.faults, stage.last_fault, stage.status, stage.sigma_ref.thrust_floor_count,
              stage.sigma_ref.tilt_limit_count, stage.alloc.singular_count, stage.alloc.would_clip_low.tolist(),
              stage.alloc.would_clip_high.tolist(), stage.alloc.saturated.tolist(), stage.holding)
    return vec, counts


@pytest.mark.parametrize('reference_bandwidth', [40.0, 0.0])
def test_compiled_tick_equals_python_tick(controller_pair, reference_bandwidth) -> None:
    """From the same state, each tick gives the same outputs, state and counters (to round-off), over
    random measurements and ddzeta_des that drive the thrust floor, the tilt limit and the would-clip
    counts; the failsafe ticks in between (position hold, stale measurement, non-finite inputs) take
    the Python path in both and must continue from the compiled state."""
    py, cc = controller_pair(Q0, 'dob', reference_bandwidth=reference_bandwidth)
    rng = np.random.default_rng(5)
    worst = 0.0
    for k in range(600):
        cc.dob.set_state_vector(py.dob.state_vector())   # one tick from the same state: no drift
        cc.dob.u_safe[:] = py.dob.u_safe
        q = Q0 + rng.normal(0, [0.05, 0.05, 0.05, 0.3, 0.1, 0.1, 0.2, 0.2])
        dd = rng.normal(0, 2.0, 6) * (10.0 if k % 7 == 0 else 1.0)
        if k % 11 == 0:
            dd[2] = -1000.0                                 # tau_zeta(3) below the thrust floor (M_n,z = 0.12 kg)
        if k % 50 == 3:
            dd = None                                       # position hold (Python path)
        elif k % 50 == 4:
            dd = np.full(6, math.nan)                       # fault (Python path)
        q_in = None if k % 50 == 5 else q
        for c in (py, cc):
            c.dob.step(q_in, None if dd is None else dd.copy())
        a, ca = _observable(py.dob)
        b, cb = _observable(cc.dob)
        assert ca == cb, k
        worst = max(worst, float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(a)))))
    assert worst < 1e-12
    s = py.dob
    assert s.sigma_ref.thrust_floor_count > 0 and s.sigma_ref.tilt_limit_count > 0
    assert s.alloc.would_clip_low.sum() > 0 and s.alloc.would_clip_high.sum() > 0
    assert s.hold_ticks > 0 and s.faults > 0


def test_compiled_singular_allocation_holds_the_safe_command(controller_pair) -> None:
    """An exactly singular B_6 (a zero column of the rotor mixing) gives what the Python path gives:
    u = u_safe, the fault counted, the allocator's singular count, u never NaN."""
    py, cc = controller_pair(Q0, 'dob')
    for c in (py, cc):
        c.dob.step(Q0, np.zeros(6))
        c.input_map._PN[:, 0] = 0.0        # no rotor 1: B_6 loses rank exactly
        c.dob.step(Q0, np.ones(6))
    a, ca = _observable(py.dob)
    b, cb = _observable(cc.dob)
    assert ca == cb
    assert py.dob.alloc.singular_count == 1 and py.dob.faults == 1
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
    assert np.all(np.isfinite(cc.dob.u)) and np.array_equal(cc.dob.u, cc.dob.u_safe)


def test_compiled_closed_loop_stays_with_python_loop(controller_pair) -> None:
    """2 s of the whole controller (both stages compiled against both on their Python paths) in
    closed loop on its own nominal model (rigid-body integration of M ddq = B u - C dq - G by the
    Dynamics object, a reference step), each path on its own state: the round-off differences do
    not grow past 1e-9."""
    py, cc = controller_pair(Q0, 'dob')
    ref = (py.kin.end_effector(Q0) + np.array([0.1, -0.1, 0.05, 0.0, 0.0, 0.1]), np.zeros(6), np.zeros(6))
    dyn = py.dynamics
    states = [(Q0.copy(), np.zeros(8)), (Q0.copy(), np.zeros(8))]
    dt = py.cfg.dt
    worst = 0.0
    for _ in range(2000):
        for i, c in enumerate((py, cc)):
            q, dq = states[i]
            c.step(q, ref)
            ddq = dyn.forward(q, dq, c.dob.tau)
            dq = dq + dt * ddq
            states[i] = (q + dt * dq, dq)
        worst = max(worst, float(np.max(np.abs(states[0][0] - states[1][0]))))
    assert worst < 1e-9
    assert np.linalg.norm(states[0][1]) < 10.0          # it flew (no divergence hidden by both paths)


def test_compiled_stages_compile_nothing_in_their_ticks(monkeypatch) -> None:
    """Both stage kernels are compiled (or loaded) once at construction for the argument types of
    the ticks: no second signature appears when the controller runs."""
    from quadmanip_control import compiled_dob, compiled_impedance
    monkeypatch.setenv('QUADMANIP_COMPILED', '1')
    c = Controller(Params.load())
    c.reset(Q0)
    n = (len(compiled_dob.tick.signatures), len(compiled_impedance.tick.signatures))
    assert min(n) >= 1
    ref = (list(c.kin.end_effector(Q0)), [0.0] * 6, [0.0] * 6)        # lists, as a caller may pass them
    for k in range(20):
        c.step(Q0 + 1e-4 * k, ref, [0.1] * 6)
    assert (len(compiled_dob.tick.signatures), len(compiled_impedance.tick.signatures)) == n
