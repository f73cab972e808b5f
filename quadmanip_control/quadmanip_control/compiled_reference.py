"""``reference.HelixQuinticReference.sample`` in one compiled call (numba).

Why: ``sample`` is called once a tick (1 kHz). It is a few dozen floating-point operations, but
spread over ``_phase``, ``smoothstep5``, ``_smoothstep5_integral``, ``_orientation`` and
``np.searchsorted``, it costs ~17 µs of Python a call. ``sample`` below does the same arithmetic in
the same order in one call of ~1 µs, returning a new (3, 6) array (``fill``: the same into a given
array). Its parts mirror the Python ones: ``_phase`` (the helix time warp), ``_smoothstep5`` and
``_integral`` (``reference.smoothstep5``, ``reference._smoothstep5_integral``), ``_segment``
(``np.searchsorted(wp_t, t, side='right') - 1``) and ``_orientation`` (the quintic orientation
segments). ``HelixQuinticReference._sample_python`` stays the reference and the path for
``QUADMANIP_COMPILED=0`` (and for a NaN time); the tests hold both paths equal bit for bit
(quadmanip_control/test/test_compiled_reference.py).

Bit for bit needs one detail: CPython evaluates ``x ** 2`` and ``u ** 4`` of floats with libm's
``pow``, while numba (LLVM) turns ``x ** 2`` into ``x * x`` and ``x ** 4`` (integer exponent) into two
squarings; these differ from ``pow`` in the last bit for some x (~0.1 % of x for the square, half of
them for the fourth power). The exponents are therefore runtime values here (``params[_TWO]``,
``params[_FOUR]``), so the compiled code calls the same libm ``pow`` as CPython.

Units: SI (m, rad, s), as ``reference.HelixQuinticReference``.
"""
from __future__ import annotations

import math

import numpy as np

from quadmanip_model.compiled import njit

#: slots of the parameter vector ``params`` (see ``pack``)
_T0 = 0         # start time t0 [s]
_TR = 1         # ramp time Tr [s]
_TC = 2         # cruise time Tc [s]
_OMEGA = 3      # cruise angular speed omega [rad/s]
_RADIUS = 4     # helix radius R [m]
_CLIMB = 5      # climb per radian h / (2 pi) [m/rad]
_TWO = 6        # the exponent 2.0 (a runtime value: module docstring)
_FOUR = 7       # the exponent 4.0
N_PARAMS = 8


def pack(t0: float, ramp_time: float, cruise_time: float, omega: float, radius: float,
         climb_per_rad: float) -> np.ndarray:
    """The float64 parameter vector of ``sample`` ([s], [s], [s], [rad/s], [m], [m/rad])."""
    p = np.empty(N_PARAMS)
    p[_T0], p[_TR], p[_TC], p[_OMEGA] = t0, ramp_time, cruise_time, omega
    p[_RADIUS], p[_CLIMB] = radius, climb_per_rad
    p[_TWO], p[_FOUR] = 2.0, 4.0
    return p


@njit(cache=True)
def _smoothstep5(u, two):
    """``reference.smoothstep5``: S(u), S'(u), S''(u), clamped outside (0, 1)."""
    if u <= 0.0:
        return 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.0
    u2 = u * u
    u3 = u2 * u
    return (u3 * (10.0 - 15.0 * u + 6.0 * u2), 30.0 * u2 * (1.0 - u) ** two,
            60.0 * u * (1.0 - u) * (1.0 - 2.0 * u))


@njit(cache=True)
def _integral(u, four):
    """``reference._smoothstep5_integral``: int_0^u S = u^6 - 3 u^5 + 2.5 u^4."""
    u4 = u ** four
    return u4 * (u * u - 3.0 * u + 2.5)


@njit(cache=True)
def _phase(s, Tr, Tc, w, two, four):
    """``HelixQuinticReference._phase`` at s = t - t0 [s]: (phi, dphi, ddphi) [rad, rad/s, rad/s^2]."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if Tr > 0.0 and s < Tr:
        u = s / Tr
        v, dv, _ = _smoothstep5(u, two)
        return w * Tr * _integral(u, four), w * v, w * dv / Tr
    if s < Tr + Tc:
        return w * (0.5 * Tr + (s - Tr)), w, 0.0
    if Tr > 0.0 and s < 2.0 * Tr + Tc:
        u = (s - Tr - Tc) / Tr
        v, dv, _ = _smoothstep5(u, two)
        return w * (0.5 * Tr + Tc + Tr * (u - _integral(u, four))), w * (1.0 - v), -w * dv / Tr
    return w * (Tr + Tc), 0.0, 0.0


@njit(cache=True)
def _segment(ts, t):
    """``np.searchsorted(ts, t, side='right') - 1`` for a finite t (ts sorted): the last i with
    ts[i] <= t, -1 when there is none."""
    lo, hi = 0, ts.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if ts[mid] <= t:
            lo = mid + 1
        else:
            hi = mid
    return lo - 1


@njit(cache=True)
def _orientation(t, ts, xs, chi0, out, two):
    """``HelixQuinticReference._orientation`` added to the start orientation: columns 3..5 of out."""
    n = ts.shape[0]
    if t <= ts[0] or t >= ts[n - 1]:        # before the first or after the last waypoint: held
        j = 0 if t <= ts[0] else n - 1
        for a in range(3):
            out[0, 3 + a] = chi0[3 + a] + xs[j, a]
            out[1, 3 + a] = 0.0
            out[2, 3 + a] = 0.0
        return
    i = _segment(ts, t)
    T = ts[i + 1] - ts[i]
    S, dS, ddS = _smoothstep5((t - ts[i]) / T, two)
    r1 = dS / T
    r2 = ddS / (T * T)
    for a in range(3):
        d = xs[i + 1, a] - xs[i, a]
        out[0, 3 + a] = chi0[3 + a] + (xs[i, a] + d * S)
        out[1, 3 + a] = d * r1
        out[2, 3 + a] = d * r2


@njit(cache=True)
def fill(t, params, wp_t, wp_x, chi0, out):
    """``HelixQuinticReference.sample`` at time t [s] (finite or +-inf, not NaN) into out (3, 6):
    rows chi_e,r, dchi_e,r, ddchi_e,r [m, rad; m/s, rad/s; m/s^2, rad/s^2]. ``params`` from
    ``pack``, waypoint times wp_t (n,) [s] (strictly increasing), offsets wp_x (n, 3) [rad], start
    pose chi0 (6,) [m, rad]."""
    two = params[_TWO]
    phi, dphi, ddphi = _phase(t - params[_T0], params[_TR], params[_TC], params[_OMEGA], two,
                              params[_FOUR])
    R, k = params[_RADIUS], params[_CLIMB]
    c, s = math.cos(phi), math.sin(phi)
    out[0, 0] = chi0[0] + R * (c - 1.0)
    out[0, 1] = chi0[1] + R * s
    out[0, 2] = chi0[2] + k * phi
    out[1, 0] = -R * s * dphi
    out[1, 1] = R * c * dphi
    out[1, 2] = k * dphi
    out[2, 0] = -R * (c * dphi * dphi + s * ddphi)
    out[2, 1] = R * (-s * dphi * dphi + c * ddphi)
    out[2, 2] = k * ddphi
    _orientation(t, wp_t, wp_x, chi0, out, two)


@njit(cache=True)
def sample(t, params, wp_t, wp_x, chi0):
    """``fill`` into a new (3, 6) array, returned (allocated here: ~0.4 µs cheaper a call than an
    ``np.empty`` in Python)."""
    out = np.empty((3, 6))
    fill(t, params, wp_t, wp_x, chi0, out)
    return out


def warm() -> None:
    """Compile ``sample`` (or load it from numba's cache) for the argument types
    ``HelixQuinticReference`` passes: a float and C-contiguous float64 arrays."""
    sample(0.5, pack(0.0, 1.0, 1.0, 1.0, 0.1, 0.01), np.array([0.0, 1.0]), np.zeros((2, 3)), np.zeros(6))
