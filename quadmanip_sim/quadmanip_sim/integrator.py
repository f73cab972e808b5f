"""Fixed-step explicit Runge-Kutta 4 on preallocated buffers (forward integration of eq:dyn_gen).

The plant state is ``x = [q; dq]`` (16,). Within one tick the actuator command is held (zero-order hold)
and every other input (wind, contact parameters, scheduled model changes) is constant, so the ODE
``dx/dt = f(x)`` integrated over a tick is autonomous; ``f`` is a callable that writes ``dx`` into a
buffer handed to it: ``f(x, out) -> None``.

Classic RK4 (global error O(h^4)): with ``k1 = f(x)``, ``k2 = f(x + h/2 k1)``, ``k3 = f(x + h/2 k2)``,
``k4 = f(x + h k3)``, ``x <- x + h/6 (k1 + 2 k2 + 2 k3 + k4)``. No allocation per call.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

Derivative = Callable[[np.ndarray, np.ndarray], None]
"""``f(x, out)``: write dx/dt (same shape as x) into ``out``; must not keep references to ``x``."""


class RK4:
    """Classic fourth-order Runge-Kutta, fixed step, in place.

    Args:
        n: state dimension.

    The four stage derivatives and the stage state live in buffers allocated once here.
    """

    def __init__(self, n: int) -> None:
        if n <= 0:
            raise ValueError(f'RK4 state dimension n = {n!r}: must be positive')
        self.n: int = int(n)
        self._k1 = np.zeros(n)
        self._k2 = np.zeros(n)
        self._k3 = np.zeros(n)
        self._k4 = np.zeros(n)
        self._xs = np.zeros(n)
        self._acc = np.zeros(n)
        self.evaluations: int = 0
        """Number of calls of ``f`` since construction (4 per substep)."""

    def step(self, f: Derivative, x: np.ndarray, h: float, substeps: int = 1) -> None:
        """Advance ``x`` (modified in place) by ``h`` [s] in ``substeps`` equal RK4 steps."""
        if substeps < 1:
            raise ValueError(f'substeps = {substeps!r}: must be an integer >= 1')
        hs = h / substeps
        k1, k2, k3, k4, xs, acc = self._k1, self._k2, self._k3, self._k4, self._xs, self._acc
        for _ in range(substeps):
            f(x, k1)
            np.multiply(k1, 0.5 * hs, out=xs)
            xs += x
            f(xs, k2)
            np.multiply(k2, 0.5 * hs, out=xs)
            xs += x
            f(xs, k3)
            np.multiply(k3, hs, out=xs)
            xs += x
            f(xs, k4)
            # acc = k1 + 2 (k2 + k3) + k4
            np.add(k2, k3, out=acc)
            acc *= 2.0
            acc += k1
            acc += k4
            acc *= hs / 6.0
            x += acc
        self.evaluations += 4 * substeps
