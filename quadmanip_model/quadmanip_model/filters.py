"""Discrete filters of the DOb section: Q(s) = g/(s+g) and Q_v(s) s = g_v s/(s+g_v) (numpy only).

Both run per axis on (n,) vectors with per-axis bandwidths [rad/s] and a fixed period dt [s].
``step`` writes into the filter's preallocated state and returns that array (copy it to keep it).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .params import ParameterError

__all__ = ['LowPass', 'VelocityFilter']


def _bandwidth(bandwidth, n: Optional[int]) -> np.ndarray:
    g = np.asarray(bandwidth, dtype=np.float64)
    if g.ndim == 0:
        if n is None:
            n = 1
        g = np.full(n, float(g))
    elif n is not None and g.shape != (n,):
        raise ParameterError(f'bandwidth = {bandwidth!r}: must be a scalar or {n} values [rad/s]')
    if g.ndim != 1 or not np.all(np.isfinite(g)) or np.any(g <= 0):
        raise ParameterError(f'bandwidth = {bandwidth!r}: must be finite values > 0 [rad/s]')
    return g.copy()


def _storage(out: Optional[np.ndarray], shape: tuple, what: str) -> np.ndarray:
    """A zeroed float64 C-contiguous state array of ``shape``: a new one, or the caller's ``out``."""
    if out is None:
        return np.zeros(shape)
    if not (isinstance(out, np.ndarray) and out.dtype == np.float64 and out.shape == shape
            and out.flags.c_contiguous and out.flags.writeable):
        raise ValueError(f'{what}: expected a writeable C-contiguous float64 array of shape {shape}')
    out[...] = 0.0
    return out


def _period(dt) -> float:
    dt = float(dt)
    if not (np.isfinite(dt) and dt > 0):
        raise ParameterError(f'dt = {dt!r}: must be a finite number > 0 [s]')
    return dt


class LowPass:
    """Q(s) = g/(s+g), exact zero-order-hold discretisation.

    With x held constant over [t_k, t_k + dt): y_{k+1} = a y_k + (1 - a) x_k, a = exp(-g dt).
    ``step(x_k)`` returns y_{k+1} = y(t_k + dt); so a unit step from rest gives
    1 - exp(-g k dt) after k steps, exactly. ``output`` is the current y.
    """

    def __init__(self, bandwidth, dt: float, n: Optional[int] = None, out: Optional[np.ndarray] = None) -> None:
        self.bandwidth = _bandwidth(bandwidth, n)
        self.dt = _period(dt)
        self.n = self.bandwidth.shape[0]
        self.a = np.exp(-self.bandwidth * self.dt)
        self.b = 1.0 - self.a
        #: the state y; ``out``: a caller's (n,) float64 array to hold it (an owner's state buffer)
        self.output = _storage(out, (self.n,), 'LowPass out')

    def reset(self, y0=0.0) -> None:
        """Set the state y (scalar or (n,))."""
        self.output[:] = y0

    def step(self, x: np.ndarray) -> np.ndarray:
        """Advance one period with x held; returns (the state array) y(t + dt)."""
        y = self.output
        y *= self.a
        y += self.b * x
        return y


class VelocityFilter:
    """Velocity from sampled positions: g_v s/(s+g_v).

    Discrete form: the backward difference D_k = (q_k - q_{k-1})/dt feeds the exact ZOH
    low-pass, v_k = a v_{k-1} + (1 - a) D_k, a = exp(-g_v dt). This is the exact discretisation of
    g_v s/(s+g_v) when q is linear between samples (D_k is then the true, piecewise-constant slope
    over (t_{k-1}, t_k]), so a ramp is differentiated exactly and v_k -> slope with error a^k
    (exact from the first sample if reset with the slope). ``step(q_k)`` returns v_k.
    """

    def __init__(self, bandwidth, dt: float, n: Optional[int] = None, out: Optional[np.ndarray] = None) -> None:
        self.bandwidth = _bandwidth(bandwidth, n)
        self.dt = _period(dt)
        self.n = self.bandwidth.shape[0]
        self.a = np.exp(-self.bandwidth * self.dt)
        self._gain = (1.0 - self.a) / self.dt
        #: the state [v, q_prev] (2, n); ``out``: a caller's (2, n) float64 array to hold it
        self.state = _storage(out, (2, self.n), 'VelocityFilter out')
        self.output = self.state[0]
        self._q_prev = self.state[1]
        self._diff = np.zeros(self.n)
        self._primed = False

    def reset(self, q0=None, dq0=0.0) -> None:
        """Start from position q0 (the next sample is differenced against it) and velocity dq0.
        Without q0 the next sample primes the filter (no jump)."""
        self.output[:] = dq0
        if q0 is None:
            self._primed = False
        else:
            self._q_prev[:] = q0
            self._primed = True

    def step(self, q: np.ndarray) -> np.ndarray:
        """Take the sample q_k; returns (the state array) the velocity estimate v_k."""
        if not self._primed:
            self._q_prev[:] = q
            self._primed = True
        d = self._diff
        np.subtract(q, self._q_prev, out=d)
        self._q_prev[:] = q
        v = self.output
        v *= self.a
        d *= self._gain
        v += d
        return v
