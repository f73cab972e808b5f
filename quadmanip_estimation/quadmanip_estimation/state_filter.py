"""State-variable filters for the estimator's regressor (numpy only).

Why: the regressor of eq:reg_tot needs dq and ddq, which are not measured (paper, "Simulation
Environment": q at 1 kHz with N(1e-3, 5e-3) noise). Differentiating noisy q with first-order filters
passes the differentiator's high-frequency noise with gain ~ bandwidth (docs/deviations.md,
shared/design/paper-notes.md section 2). A state-variable filter (SVF, Young's method of continuous-time
identification) instead filters the *equation* tau = Y(q, dq, ddq) h:

    W(s) = g^n / (s + g)^n      (n = 3 by default; a chain of n critically damped poles)

applied to every signal of the equation. For the filtered signal x_bar = W q its derivatives
v_bar = s W q and a_bar = s^2 W q are states of the filter, so they are available without any
numerical differentiation, with relative degree n - 1 >= 1 from q (finite noise). Since the same W is
applied to the target (W tau), the filter's lag cancels in the regression; what remains is the small
commutator W[f(q)] - f(W q) of the slow nonlinear terms.

The same states also give lag-compensated estimates of the *current* q and dq (for F_e = Y_e h_l,
eq:SPRLS_thl), exact for polynomial signals of degree < n:

    q_hat  = sum_{k<n} c_k s^k W q / g^k  with  (s+g)^n = sum_k C(n,k) s^k g^(n-k)  truncated,
    dq_hat = derivative of the same truncated sum (one order less).

Discretisation: exact zero-order-hold (the input held over dt), per coordinate, via the matrix
exponential of the companion form (computed once at construction).
"""

from __future__ import annotations

import math
from typing import Sequence, Union

import numpy as np

__all__ = ['StateVariableFilter', 'FirstOrderChain']

ArrayLike = Union[float, Sequence[float], np.ndarray]


def _expm(A: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small matrix: scaling and squaring with a Taylor series."""
    norm = float(np.abs(A).sum(axis=1).max())
    s = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    As = A / (2.0 ** s)
    E = np.eye(A.shape[0])
    term = np.eye(A.shape[0])
    for k in range(1, 30):
        term = term @ As / k
        E = E + term
        if float(np.abs(term).max()) < 1e-18:
            break
    for _ in range(s):
        E = E @ E
    return E


class StateVariableFilter:
    """n-th order critically damped SVF W(s) = g^n/(s+g)^n on m signals, exact ZOH at dt.

    State ``x`` (n, m): row k is s^k W u (k = 0: filtered signal, 1: its derivative, ...).
    Bandwidth g [rad/s] per signal (scalar or (m,)).
    """

    def __init__(self, bandwidth: ArrayLike, dt: float, n_signals: int, order: int = 3) -> None:
        if order < 1 or order > 6:
            raise ValueError(f'estimation.svf_order = {order}: must be in 1..6')
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f'estimation.dt = {dt}: must be > 0')
        g = np.broadcast_to(np.asarray(bandwidth, dtype=float), (n_signals,)).copy()
        if not np.all(np.isfinite(g)) or np.any(g <= 0.0):
            raise ValueError(f'estimation.svf_bandwidth = {bandwidth}: must be finite and > 0')
        self.order = int(order)
        self.n = int(n_signals)
        self.dt = float(dt)
        self.g = g
        n = self.order
        # Phi (n, n, m), Gam (n, m): x_{k+1} = Phi x_k + Gam u_k per signal
        self._Phi = np.empty((n, n, self.n))
        self._Gam = np.empty((n, self.n))
        binom = [math.comb(n, k) for k in range(n + 1)]
        for j in range(self.n):
            gj = float(g[j])
            A = np.zeros((n + 1, n + 1))       # augmented [A B; 0 0]
            for k in range(n - 1):
                A[k, k + 1] = 1.0
            # s^n x = g^n (u - x) - sum_{k=1}^{n-1} C(n,k) g^(n-k) s^k x
            for k in range(n):
                A[n - 1, k] = -binom[k] * gj ** (n - k)
            A[n - 1, n] = gj ** n
            E = _expm(A * self.dt)
            self._Phi[:, :, j] = E[:n, :n]
            self._Gam[:, j] = E[:n, n]
        # lag-compensation weights: q_hat = sum_k wq[k] x[k], dq_hat = sum_k wv[k] x[k]
        # (s+g)^n / g^n truncated below s^n, i.e. 1 - (1 - W) up to the order n-1 terms
        self._wq = np.array([[binom[k] / gj ** k for gj in g] for k in range(n)])       # (n, m)
        self._wv = np.zeros((n, self.n))
        self._wv[1:] = self._wq[:-1]                                                    # one order up
        self.x = np.zeros((n, self.n))
        self._xn = np.zeros((n, self.n))
        self._gu = np.empty((n, self.n))
        self.initialised = False

    def reset(self, u0: np.ndarray) -> None:
        """Steady state at u0: filtered signal = u0, derivatives 0."""
        self.x[:] = 0.0
        self.x[0] = u0
        self.initialised = True

    def step(self, u: np.ndarray) -> np.ndarray:
        """Advance one sample with input u (m,), held over dt; returns the state x (n, m) *at the
        new sample*, i.e. after integrating u over the step (x is updated in place)."""
        if not self.initialised:
            self.reset(u)
            return self.x
        xn = self._xn
        np.einsum('ikm,km->im', self._Phi, self.x, out=xn)
        np.multiply(self._Gam, u, out=self._gu)
        xn += self._gu
        self.x, self._xn = xn, self.x
        return self.x

    def output(self, k: int) -> np.ndarray:
        """s^k W u (view into the state)."""
        return self.x[k]

    def compensated(self, out_q: np.ndarray, out_v: np.ndarray, sl: slice = slice(None)) -> None:
        """Lag-compensated value and derivative of the input, exact for polynomial inputs of degree
        < n (value) resp. the derivative of such (a quadratic q(t) for n = 3), written into out_q,
        out_v for the signals in ``sl``. Note the exact ZOH discretisation delays by dt/2 on top."""
        x = self.x[:, sl]
        np.einsum('km,km->m', self._wq[:, sl], x, out=out_q)
        np.einsum('km,km->m', self._wv[:, sl], x, out=out_v)


class FirstOrderChain:
    """The naive baseline ("direct" mode): q raw, dq from a backward difference into a first-order
    ZOH low-pass g_v/(s+g_v) (the paper's velocity filter), ddq the same applied to dq."""

    def __init__(self, bandwidth: float, dt: float, n_signals: int) -> None:
        self.a = math.exp(-bandwidth * dt)
        self.dt = dt
        self.q_prev = np.zeros(n_signals)
        self.dq = np.zeros(n_signals)
        self.dq_prev = np.zeros(n_signals)
        self.ddq = np.zeros(n_signals)
        self.initialised = False

    def reset(self, q0: np.ndarray) -> None:
        self.q_prev[:] = q0
        self.dq[:] = 0.0
        self.dq_prev[:] = 0.0
        self.ddq[:] = 0.0
        self.initialised = True

    def step(self, q: np.ndarray) -> None:
        if not self.initialised:
            self.reset(q)
            return
        a, dt = self.a, self.dt
        self.dq_prev[:] = self.dq
        self.dq *= a
        self.dq += (1.0 - a) * (q - self.q_prev) / dt
        self.ddq *= a
        self.ddq += (1.0 - a) * (self.dq - self.dq_prev) / dt
        self.q_prev[:] = q
