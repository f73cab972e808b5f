"""The compiled reference sample (compiled_reference.sample) against HelixQuinticReference's Python path.

Tolerance: none -- the two paths are compared bit for bit (``tobytes``, so even the sign of a zero
counts). The kernel does the same IEEE operations in the same order and calls the same libm ``pow``,
``cos`` and ``sin`` as CPython (compiled_reference's docstring: why the exponents are runtime
values), so any difference is a deviation of the kernel, not round-off.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_control import compiled_reference
from quadmanip_control.reference import DEFAULT_REFERENCE, HelixQuinticReference
from quadmanip_model import compiled

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason='numba not importable')

#: the paper scenario's start pose, shifted so that no component of chi0 is zero
CHI0 = np.array([0.1, -0.2, 0.815, 0.3, -0.05, 0.02])

#: the paper scenario's reference (DEFAULT_REFERENCE, as test_reference.py builds it); no ramp and a
#: later start with waypoints before and inside the helix; a helix that is all ramps (Tc = 0)
CONFIGS = {
    'paper': None,
    'no_ramp': {'start_time': 2.5,
                'helix': {'radius': 0.2, 'pitch': -0.05, 'period': 4.0, 'turns': 1.5, 'ramp_time': 0.0},
                'orientation': {'waypoints': [[0.5, 0.1, 0.0, -0.2], [1.75, -0.2, 0.1, 0.0],
                                              [3.0, 0.0, 0.2, 0.1], [8.25, 0.25, -0.1, 0.05]]}},
    'ramps_only': {'start_time': 0.3,
                   'helix': {'radius': 0.1, 'pitch': 0.1, 'period': 6.0, 'turns': 0.5, 'ramp_time': 3.0},
                   'orientation': {'waypoints': [[1.0, 0.2, -0.1, 0.3]]}},
}


def _pair(monkeypatch, config):
    """(reference on the Python path, reference on the kernel) for the same chi0 and config."""
    out = []
    for flag in ('0', '1'):
        monkeypatch.setenv('QUADMANIP_COMPILED', flag)
        out.append(HelixQuinticReference(CHI0, config))
    py, cc = out
    assert not py._compiled and cc._compiled
    return py, cc


def _times(ref):
    """Every branch of _phase and _orientation, its boundaries exactly and one ulp either side,
    plus a dense sweep and random times past both ends."""
    t0, Tr, Tc = ref.t0, ref.Tr, ref.Tc
    edges = [t0, t0 + Tr, t0 + Tr + Tc, t0 + 2.0 * Tr + Tc, ref.t_end_helix, ref.t_end, *ref.wp_t]
    inside = [t0 + 0.5 * Tr, t0 + Tr + 0.5 * Tc, t0 + 1.5 * Tr + Tc,
              *(0.5 * (a + b) for a, b in zip(ref.wp_t[:-1], ref.wp_t[1:])), ref.wp_t[0] - 0.3]
    near = [math.nextafter(e, d) for e in edges for d in (-math.inf, math.inf)]
    rng = np.random.default_rng(3)
    sweep = np.linspace(-1.0, ref.t_end + 2.0, 4001)
    far = rng.uniform(-50.0, ref.t_end + 50.0, 500)
    return [0.0, -1.0, 1e-300, -math.inf, math.inf, 1e9, *edges, *inside, *near, *sweep, *far]


@pytest.mark.parametrize('name', sorted(CONFIGS))
def test_compiled_sample_equals_python_sample_bit_for_bit(monkeypatch, name) -> None:
    py, cc = _pair(monkeypatch, CONFIGS[name])
    times = _times(py)
    for t in times:
        a = py.sample(t)
        b = cc.sample(t)
        for k in range(3):
            assert b[k].shape == (6,) and b[k].dtype == np.float64
            assert a[k].tobytes() == b[k].tobytes(), (name, t, k, a[k], b[k])
    # the sweep did reach every branch (else the equality above would prove less than it claims)
    phases = {_branch(py, t) for t in times}
    assert phases == ({'before', 'ramp_up', 'cruise', 'ramp_down', 'after'} if py.Tr > 0 and py.Tc > 0 else
                      {'before', 'ramp_up', 'ramp_down', 'after'} if py.Tr > 0 else {'before', 'cruise', 'after'})
    n_wp = len(py.wp_t)
    segments = {int(np.searchsorted(py.wp_t, t, side='right')) for t in times if math.isfinite(t)}
    assert segments == set(range(n_wp + 1))                 # before, each segment, after the last


def _branch(ref, t):
    s = t - ref.t0
    if s <= 0.0:
        return 'before'
    if ref.Tr > 0 and s < ref.Tr:
        return 'ramp_up'
    if s < ref.Tr + ref.Tc:
        return 'cruise'
    if ref.Tr > 0 and s < 2.0 * ref.Tr + ref.Tc:
        return 'ramp_down'
    return 'after'


def test_the_kernel_is_not_a_copy_of_the_python_output(monkeypatch) -> None:
    """The compiled path really is the kernel: changing its parameter vector changes its output
    (and not the Python path's), so the equality test compares two computations."""
    py, cc = _pair(monkeypatch, None)
    t = py.t0 + py.Tr + 1.0
    before = cc.sample(t)[0].copy()
    cc._kparams[compiled_reference._RADIUS] *= 2.0
    assert cc.sample(t)[0][0] != before[0]
    assert py.sample(t)[0].tobytes() == before.tobytes()


def test_int_and_numpy_times_are_the_python_float_time(monkeypatch) -> None:
    py, cc = _pair(monkeypatch, None)
    for t, tf in ((6, 6.0), (np.float64(7.25), 7.25), (np.float32(3.5), 3.5), (np.array(10.0), 10.0)):
        for k in range(3):
            assert cc.sample(t)[k].tobytes() == py.sample(tf)[k].tobytes()


def test_nan_time_takes_the_python_path(monkeypatch) -> None:
    """A NaN time goes to the Python path: the same outcome as before the kernel (an IndexError
    from the waypoint search), not a made-up pose."""
    py, cc = _pair(monkeypatch, None)
    with pytest.raises(IndexError):
        py.sample(math.nan)
    with pytest.raises(IndexError):
        cc.sample(math.nan)


@pytest.mark.parametrize('flag', ['0', '1'])
def test_sample_returns_fresh_arrays(monkeypatch, flag) -> None:
    """Callers keep the returned arrays: every call returns new arrays, independent of each other
    and of the next call."""
    monkeypatch.setenv('QUADMANIP_COMPILED', flag)
    ref = HelixQuinticReference(CHI0)
    t = ref.t0 + ref.Tr + 1.0                   # cruise: no component is zero
    first = ref.sample(t)
    kept = [a.copy() for a in first]
    assert all(np.all(a != 0.0) for a in first[0:2])
    for a in first:
        a[:] = 123.0                            # a caller scribbling on what it got
    second = ref.sample(t)
    for a, b in zip(second, kept):
        assert a.tobytes() == b.tobytes()
    ids = {id(a) for a in first} | {id(a) for a in second}
    assert len(ids) == 6
    chi, dchi, ddchi = second
    chi[:] = -1.0
    assert np.all(dchi != -1.0) and np.all(ddchi != -1.0)   # the three do not share memory


def test_the_kernel_compiles_nothing_in_the_ticks(monkeypatch) -> None:
    """The kernel is compiled (or loaded) at construction for the argument types sample uses: no
    further signature appears over a run's ticks, whatever the type of t."""
    monkeypatch.setenv('QUADMANIP_COMPILED', '1')
    ref = HelixQuinticReference(CHI0, CONFIGS['no_ramp'])
    n = len(compiled_reference.sample.signatures)
    assert n >= 1
    for k in range(2000):
        ref.sample(k * 7e-3)
    for t in (3, np.float64(4.0), np.float32(5.0), np.array(6.0), -math.inf, math.inf):
        ref.sample(t)
    assert len(compiled_reference.sample.signatures) == n
