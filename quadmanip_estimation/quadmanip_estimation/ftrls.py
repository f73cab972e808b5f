"""Fast Tracking Recursive Least Squares (FTRLS), the estimator of the paper's section
"Fast Tracking Recursive Least Squares" (eq:reg_tot .. eq:SPRLS_thl). Pure numpy (+ LAPACK via scipy
when available); no rclpy, no clock, no global random state.

Continuous law (paper)
----------------------
    tau~      = tau - Y h^                              (eq:SPRLS_ey)
    dh^/dt    = R Y^T tau~                              (eq:SPRLS_hd)
    dR^-1/dt  = -beta R^-1 + Y^T Y                      (eq:SPRLS_R, beta = forgetting rate)
    eta       = eta_min + (1 - eta_min) 2^(-NINT(gamma_g ||tau~||^2))      (eq:SPRLS_Rg)
    V         = h~^T R^-1 h~,  h~ = h - h^              (eq:SPRLS_lyap, eq:SPRLS_eh)

Discretisation (one update per sample, dt = 1 ms, Y and tau held over the step)
------------------------------------------------------------------------------
Write P = R^-1 (the information matrix). Exact integration of eq:SPRLS_R over one step, with the
forgetting pulled towards a floor eps*I instead of towards 0 (see "floor" below):

    a       = exp(-beta dt),   b = (1 - a) / beta   (-> dt for beta -> 0)
    P_{k+1} = a P_k + (1 - a) eps I + b Y^T Y                           (eq:SPRLS_R_sol, one step)
    h_{k+1} = h_k + b P_{k+1}^{-1} Y^T (tau - Y h_k)                    (eq:SPRLS_hd with R_{k+1})

The h step is the exact minimiser of the exponentially weighted cost whose normal equations are
P_{k+1} h_{k+1} = a P_k h_k + b Y^T tau (the standard discrete RLS form; it reduces to eq:SPRLS_hd as
dt -> 0 and, unlike explicit Euler, it is unconditionally stable: no gain can overshoot). It gives
the error recursion h~_{k+1} = P_{k+1}^{-1} (a P_k + (1-a) eps I) h~_k and hence the discrete
counterpart of eq:SPRLS_lyapd4:

    V_{k+1} <= h~_k^T (a P_k + (1-a) eps I) h~_k <= V_k   (strictly < when Y h~_k != 0 or a < 1, eps = 0)

The solve uses a Cholesky factorisation of P_{k+1} (LAPACK dpotrf/dpotrs); P is never inverted.
The factorisation doubles as the positive-definiteness test: an update whose P_{k+1} is not
numerically SPD (Cholesky fails, a non-finite entry, or a condition estimate above `max_condition`)
is rejected, counted in `skipped`, and h, P stay as they were.

Forgetting factor interpretation (see docs/deviations.md)
----------------------------------------------------------
eq:SPRLS_Rg has the shape of a *discrete* RLS forgetting factor (eta = 1: keep everything; eta small:
forget fast when the residual is large), but eq:SPRLS_R uses it as a continuous *rate* (where a
larger eta forgets faster -- the adaptation would then act backwards). Both readings are offered:

- ``mode="rate"`` (default): literal eq:SPRLS_R, beta = eta [1/s] in [eta_min, 1]: a memory of
  about 1 s; a large residual *lowers* the rate (the adaptation acts backwards, but mildly).
- ``mode="factor"``: eta is the fraction of information kept per `forgetting_period` T_eta seconds,
  beta = -ln(eta) / T_eta (T_eta = dt: the classic per-sample RLS factor). eta = 1 -> no
  forgetting; eta = eta_min -> fast tracking. With gamma_g = 5 it engages only for
  ||tau~|| > 1/sqrt(2 gamma_g) = 0.32 N.

``fixed_eta`` replaces eq:SPRLS_Rg by a constant (used to compare against fixed forgetting).

Floor (regularisation)
----------------------
With forgetting and poor excitation P decays towards 0 in unexcited directions (covariance wind-up:
R and the gain blow up and noise is amplified). Forgetting towards eps*I instead keeps
lambda_min(P) >= min(lambda_min(P_0), eps), hence R <= 1/eps, and keeps P SPD by construction.
In continuous time this is dP/dt = -beta (P - eps I) + Y^T Y, for which
dV/dt = -h~^T [Y^T Y + beta (P - eps I)] h~ <= 0 (eq:SPRLS_lyapd4 with eta R^-1 -> eta (R^-1 - eps I)).

Per-parameter forgetting (``rate_scale``; not in the paper, docs/deviations.md "End to end")
-----------------------------------------------------------------------------------------------
eq:SPRLS_R forgets every direction of P at the same rate beta. Its implied random-walk model
(process noise ~ beta R) puts the largest drift on the *least* excited parameters: on a slow
trajectory R is large for the damping and stiffness columns, which then absorb any transient
inconsistency of the data. ``rate_scale`` s (n_e, >= 0) gives parameter i its own rate s_i beta
("vector forgetting", cf. Saelid & Foss 1983; Vahidi, Stefanopoulou & Peng 2005 for a slow mass and
a fast road grade):

    Lam     = diag(exp(-s_i beta dt / 2))
    P_{k+1} = Lam P_k Lam + diag((1 - exp(-s_i beta dt)) eps) + b Y^T Y

(s_i = 1 for all i is the uniform law above; s_i = 0: parameter i is never forgotten). P stays SPD
by construction (Lam P Lam is a congruence). The h step is unchanged. The per-step bound becomes
V_{k+1} <= (Lam h~_k)^T P_k (Lam h~_k) + floor terms: monotone in the Lam-scaled error, not in
general in V itself for non-uniform s (P's off-diagonal terms are discounted by sqrt(a_i a_j)).

Subsets and known parameters
----------------------------
``mask`` (bool, n_h) selects the parameters to estimate; the others are *known* and held at their
h0 values: their contribution Y[:, ~mask] h[~mask] is subtracted from tau before the update.
``update(Y, tau, tau_known)`` additionally subtracts an externally computed known generalized force.
P (``R_inv``) is the n_e x n_e information matrix of the estimated subset (index ``estimated``).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Union

import numpy as np

try:  # LAPACK with little call overhead; numpy fallback keeps the core numpy-only if scipy is absent
    from scipy.linalg import lapack as _lapack

    _dpotrf = _lapack.dpotrf
    _dpotrs = _lapack.dpotrs
except Exception:  # pragma: no cover - exercised only without scipy
    _dpotrf = None
    _dpotrs = None

from quadmanip_model import compiled

from . import compiled_ftrls

ArrayLike = Union[float, Sequence[float], np.ndarray]
_NO_RATE_SCALE = np.zeros(0)

__all__ = ['FTRLS', 'adaptive_forgetting_factor']



def adaptive_forgetting_factor(residual_norm_sq: float, eta_min: float, gamma_g: float) -> float:
    """eq:SPRLS_Rg: eta = eta_min + (1 - eta_min) 2^(-NINT(gamma_g ||tau~||^2)).

    NINT is Fortran's nearest integer (halves away from zero); the argument is >= 0 here.
    """
    x = gamma_g * residual_norm_sq
    if not math.isfinite(x) or x > 2200.0:
        return eta_min
    n = int(math.floor(x + 0.5))
    return eta_min + (1.0 - eta_min) * math.ldexp(1.0, -n)


class FTRLS:
    """Discrete-time FTRLS estimator of h in tau = Y h (eq:reg_tot).

    Parameters
    ----------
    n_h: number of parameters (columns of Y).
    eta_min, gamma_g: eq:SPRLS_Rg constants (Table CP: 0.8, 5).
    dt: sample period [s] (1e-3).
    R0_inv: initial information matrix P_0 = R^-1(t_0) of the estimated subset: a scalar (times I),
        a vector (diagonal) or a matrix; must be SPD. Small values = large initial gain.
    h0: initial estimate (n_h,); for known (masked-out) parameters, their known value.
    mask: bool (n_h,) of the parameters to estimate (default all).
    n_rows: rows of Y per update (8 for the full system); buffers are preallocated for it, other row
        counts still work (slower path).
    mode: "factor" (eta per `forgetting_period`) or "rate" (eta in 1/s, eq:SPRLS_R literal).
    forgetting_period: T_eta [s] for mode "factor" (default dt: the classic per-sample factor).
    floor: eps [same units as P] of the floor the forgetting pulls P towards (0 disables).
    fixed_eta: if given, a constant eta instead of eq:SPRLS_Rg.
    max_condition: reject an update whose P would have a condition estimate above this.
    rate_scale: per-parameter multipliers s_i >= 0 of the forgetting rate (n_h entries, or n_e of
        the estimated subset); None or all ones: the uniform eq:SPRLS_R (bit-identical).
    """

    def __init__(
        self,
        n_h: int,
        eta_min: float = 0.8,
        gamma_g: float = 5.0,
        dt: float = 1e-3,
        R0_inv: ArrayLike = 1.0,
        h0: Optional[ArrayLike] = None,
        *,
        mask: Optional[Sequence[bool]] = None,
        n_rows: int = 8,
        mode: str = 'rate',
        forgetting_period: Optional[float] = None,
        floor: float = 0.0,
        fixed_eta: Optional[float] = None,
        max_condition: float = 1e13,
        rate_scale: Optional[ArrayLike] = None,
    ) -> None:
        n_h = int(n_h)
        if n_h < 1:
            raise ValueError(f'estimation.n_h = {n_h}: must be >= 1')
        if not (0.0 < eta_min <= 1.0):
            raise ValueError(f'estimation.min_forgetting_factor = {eta_min}: must be in (0, 1]')
        if not (gamma_g >= 0.0 and math.isfinite(gamma_g)):
            raise ValueError(f'estimation.forgetting_gain = {gamma_g}: must be finite and >= 0')
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f'estimation.dt = {dt}: must be finite and > 0')
        if mode not in ('factor', 'rate'):
            raise ValueError(f'estimation.forgetting_mode = {mode!r}: must be "factor" or "rate"')
        if forgetting_period is None:
            forgetting_period = dt
        if not (forgetting_period > 0.0 and math.isfinite(forgetting_period)):
            raise ValueError(f'estimation.forgetting_period = {forgetting_period}: must be > 0')
        if not (floor >= 0.0 and math.isfinite(floor)):
            raise ValueError(f'estimation.information_floor = {floor}: must be finite and >= 0')
        if fixed_eta is not None and not (fixed_eta > 0.0 and math.isfinite(fixed_eta)):
            raise ValueError(f'estimation.fixed_forgetting_factor = {fixed_eta}: must be > 0')
        if mode == 'factor' and fixed_eta is not None and fixed_eta > 1.0:
            raise ValueError(f'estimation.fixed_forgetting_factor = {fixed_eta}: must be <= 1 in mode "factor"')

        self.n_h = n_h
        self.eta_min = float(eta_min)
        self.gamma_g = float(gamma_g)
        self.dt = float(dt)
        self.mode = mode
        self.forgetting_period = float(forgetting_period)
        self.floor = float(floor)
        self.fixed_eta = None if fixed_eta is None else float(fixed_eta)
        self.max_condition = float(max_condition)

        m = np.ones(n_h, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
        if m.shape != (n_h,):
            raise ValueError(f'estimation.mask: length {m.size}, expected n_h = {n_h}')
        if not m.any():
            raise ValueError('estimation.mask: selects no parameter to estimate')
        self.mask = m
        self.estimated = np.flatnonzero(m)
        self.known = np.flatnonzero(~m)
        self._all = bool(m.all())
        self.n_e = int(self.estimated.size)

        self.h = np.zeros(n_h)
        if h0 is not None:
            h0a = np.asarray(h0, dtype=float).reshape(-1)
            if h0a.shape != (n_h,) or not np.all(np.isfinite(h0a)):
                raise ValueError(f'estimation.h0: expected {n_h} finite values, got {h0a.shape}')
            self.h[:] = h0a
        self._P0 = self._initial_information(R0_inv)
        self.rate_scale = self._rate_scale(rate_scale)

        ne = self.n_e
        self.R_inv = self._P0.copy()           # P = R^-1 of the estimated subset (SPD)
        self._chol = np.empty((ne, ne))        # lower Cholesky factor of R_inv (valid if _chol_ok)
        self._chol_ok = False
        self._Pn = np.empty((ne, ne))          # candidate P_{k+1}
        self._G = np.empty((ne, ne))           # Y^T Y
        self._g = np.empty(ne)                 # Y^T tau~
        self._n_rows = int(n_rows)
        self._Ye = np.empty((self._n_rows, ne))
        self._r = np.empty(self._n_rows)
        self._y = np.empty(self._n_rows)

        self.forgetting_factor = 1.0 if self.fixed_eta is None else self.fixed_eta
        self.forgetting_rate = 0.0             # beta [1/s] used in the last accepted update
        self.residual_norm = 0.0               # ||tau~|| (a priori, eq:SPRLS_ey) of the last update
        self.skipped = 0
        self.updates = 0
        self.last_skip_reason = ''
        # update() in one compiled call (compiled_ftrls) unless numba is missing or switched off
        self._compiled = compiled.enabled()
        self._chol_n = np.zeros((ne, ne))      # candidate factor of the compiled path
        self._x = np.empty(ne)
        self._out = np.zeros(3)
        if self._compiled:      # compile or load from numba's cache now (on scratch copies)
            compiled_ftrls.update(np.zeros((self._n_rows, n_h)), np.zeros(self._n_rows), self.h.copy(),
                                  self.R_inv.copy(), np.empty((ne, ne)), np.empty((ne, ne)),
                                  np.empty((self._n_rows, ne)), np.empty(self._n_rows), np.empty(ne),
                                  np.empty(ne), self.estimated, self._all, math.nan, self.eta_min,
                                  self.gamma_g, True, 1.0, self.dt, 0.0, _NO_RATE_SCALE, 1e13, np.zeros(3))

    # ------------------------------------------------------------------ setup
    def _initial_information(self, R0_inv: ArrayLike) -> np.ndarray:
        ne = self.n_e
        a = np.asarray(R0_inv, dtype=float)
        if a.ndim == 0:
            P0 = float(a) * np.eye(ne)
        elif a.ndim == 1:
            if a.size == self.n_h and self.n_h != ne:
                a = a[self.estimated]
            if a.size != ne:
                raise ValueError(f'estimation.R0_inv: {a.size} diagonal entries, expected {ne}')
            P0 = np.diag(a)
        else:
            if a.shape == (self.n_h, self.n_h) and self.n_h != ne:
                a = a[np.ix_(self.estimated, self.estimated)]
            if a.shape != (ne, ne):
                raise ValueError(f'estimation.R0_inv: shape {a.shape}, expected ({ne}, {ne})')
            P0 = 0.5 * (a + a.T)
        if not np.all(np.isfinite(P0)):
            raise ValueError('estimation.R0_inv: must be finite')
        try:
            np.linalg.cholesky(P0)
        except np.linalg.LinAlgError:
            raise ValueError('estimation.R0_inv: must be symmetric positive definite') from None
        return P0

    def _rate_scale(self, rs: Optional[ArrayLike]) -> Optional[np.ndarray]:
        if rs is None:
            return None
        a = np.asarray(rs, dtype=float).reshape(-1)
        if a.size == self.n_h and self.n_h != self.n_e:
            a = a[self.estimated]
        if a.size != self.n_e or not np.all(np.isfinite(a)) or np.any(a < 0.0):
            raise ValueError(f'FTRLS rate_scale: expected {self.n_h} or {self.n_e} finite values >= 0, '
                             f'got {np.asarray(rs).ravel().tolist()}')
        return None if np.all(a == 1.0) else a.copy()

    def reset(self, h0: Optional[ArrayLike] = None, R0_inv: Optional[ArrayLike] = None) -> None:
        """Restart from (h0, R0_inv) (defaults: the current h and the initial P_0)."""
        if h0 is not None:
            self.h[:] = np.asarray(h0, dtype=float).reshape(-1)
        if R0_inv is not None:
            self._P0 = self._initial_information(R0_inv)
        self.R_inv[:] = self._P0
        self._chol_ok = False
        self.forgetting_factor = 1.0 if self.fixed_eta is None else self.fixed_eta
        self.residual_norm = 0.0

    # ------------------------------------------------------------------ helpers
    def eta_to_rate(self, eta: float) -> float:
        """Forgetting rate beta [1/s] for a forgetting factor eta (see module docstring)."""
        if self.mode == 'rate':
            return eta
        return -math.log(eta) / self.forgetting_period if eta < 1.0 else 0.0

    def lyapunov(self, h_true: ArrayLike) -> float:
        """eq:SPRLS_lyap: V = h~^T R^-1 h~ over the estimated parameters, h~ = h_true - h^ (eq:SPRLS_eh)."""
        ht = np.asarray(h_true, dtype=float).reshape(-1)
        e = ht[self.estimated] - self.h[self.estimated]
        return float(e @ self.R_inv @ e)

    @property
    def R(self) -> np.ndarray:
        """The covariance R = (R^-1)^-1 (computed on demand by Cholesky solves; not used per tick)."""
        return np.linalg.inv(self.R_inv)

    def _skip(self, reason: str) -> bool:
        self.skipped += 1
        self.last_skip_reason = reason
        return False

    def _cholesky(self, A: np.ndarray) -> Optional[np.ndarray]:
        """Lower Cholesky factor of SPD A (reads the lower triangle), or None if not SPD."""
        if _dpotrf is not None:
            c, info = _dpotrf(A, lower=1, clean=0, overwrite_a=0)
            return c if info == 0 else None
        try:
            return np.linalg.cholesky(A)
        except np.linalg.LinAlgError:
            return None

    def _chol_solve(self, c: np.ndarray, b: np.ndarray) -> np.ndarray:
        if _dpotrs is not None:
            x, info = _dpotrs(c, b, lower=1)
            return x
        L = np.tril(c)
        return np.linalg.solve(L.T, np.linalg.solve(L, b))

    # ------------------------------------------------------------------ the update
    def _update_compiled(self, Y: np.ndarray, tau: np.ndarray) -> bool:
        """``update`` (no known force, the preallocated row count) by compiled_ftrls.update."""
        code = compiled_ftrls.update(
            Y, tau, self.h, self.R_inv, self._Pn, self._chol_n, self._Ye, self._r, self._g, self._x,
            self.estimated, self._all, math.nan if self.fixed_eta is None else self.fixed_eta,
            self.eta_min, self.gamma_g, self.mode == 'rate', self.forgetting_period, self.dt, self.floor,
            _NO_RATE_SCALE if self.rate_scale is None else self.rate_scale, self.max_condition, self._out)
        return self._finish_compiled(code)

    def _finish_compiled(self, code: int) -> bool:
        """The bookkeeping of a compiled update that returned ``code`` (also called by the compiled
        estimator tick, which runs compiled_ftrls.update itself)."""
        if code != compiled_ftrls.ACCEPTED:
            return self._skip(compiled_ftrls.SKIP_REASONS[code])
        self.R_inv, self._Pn = self._Pn, self.R_inv
        self._chol, self._chol_n = self._chol_n, self._chol
        self._chol_ok = True
        eta, beta, rn2 = self._out.tolist()
        self.forgetting_factor = eta
        self.forgetting_rate = beta
        self.residual_norm = math.sqrt(rn2)
        self.updates += 1
        return True

    def update(self, Y: np.ndarray, tau: np.ndarray, tau_known: Optional[np.ndarray] = None) -> bool:
        """One FTRLS step with regressor Y (m, n_h) and measured generalized force tau (m,).

        tau_known (m,), if given, is subtracted from tau first (known generalized force).
        Returns True if accepted; False if skipped (non-finite input, or P_{k+1} not numerically SPD
        / too ill-conditioned), in which case h and R_inv are unchanged and `skipped` is incremented.
        """
        # -- input validation (cheap: a NaN/Inf anywhere makes the sum non-finite)
        if Y.ndim != 2 or Y.shape[1] != self.n_h or tau.shape != (Y.shape[0],):
            raise ValueError(f'FTRLS.update: Y {Y.shape}, tau {tau.shape}; expected (m, {self.n_h}), (m,)')
        if (self._compiled and tau_known is None and Y.shape[0] == self._n_rows and Y.dtype == np.float64
                and tau.dtype == np.float64):
            return self._update_compiled(Y, tau)
        s = float(Y.sum()) + float(tau.sum())
        if tau_known is not None:
            s += float(tau_known.sum())
        if not math.isfinite(s):
            return self._skip('non-finite input')

        m = Y.shape[0]
        if m == self._n_rows:
            r, y = self._r, self._y
        else:
            r, y = np.empty(m), np.empty(m)

        # -- a priori residual tau~ = tau - Y h (eq:SPRLS_ey); known columns enter through h
        np.dot(Y, self.h, out=y)
        np.subtract(tau, y, out=r)
        if tau_known is not None:
            r -= tau_known
        rn2 = float(r @ r)
        if not math.isfinite(rn2):
            return self._skip('non-finite residual')

        # -- forgetting factor (eq:SPRLS_Rg) and one-step exact integration weights
        eta = self.fixed_eta if self.fixed_eta is not None else adaptive_forgetting_factor(
            rn2, self.eta_min, self.gamma_g)
        beta = self.eta_to_rate(eta)
        bdt = beta * self.dt
        a = math.exp(-bdt)
        b = -math.expm1(-bdt) / beta if bdt > 1e-12 else self.dt

        # -- estimated-subset regressor
        if self._all:
            Ye = Y
        elif m == self._n_rows:
            Ye = self._Ye
            np.take(Y, self.estimated, axis=1, out=Ye)
        else:
            Ye = Y[:, self.estimated]

        # -- P_{k+1} = a P + (1-a) eps I + b Y^T Y (eq:SPRLS_R integrated over dt)
        G, Pn = self._G, self._Pn
        np.dot(Ye.T, Ye, out=G)
        G *= b
        rs = self.rate_scale
        if rs is None:
            np.multiply(self.R_inv, a, out=Pn)
            Pn += G
            if self.floor > 0.0 and a < 1.0:
                Pn.reshape(-1)[::self.n_e + 1] += (1.0 - a) * self.floor
        else:
            ai = np.exp(-bdt * rs)
            sa = np.sqrt(ai)
            np.multiply(self.R_inv, np.multiply.outer(sa, sa), out=Pn)
            Pn += G
            if self.floor > 0.0:
                Pn.reshape(-1)[::self.n_e + 1] += (1.0 - ai) * self.floor
        # Symmetry: Y^T Y comes from BLAS syrk (numpy's A.T @ A path) and the rest is elementwise,
        # so P stays exactly symmetric; only the lower triangle is read by the Cholesky anyway.
        if not math.isfinite(float(Pn.sum())):
            return self._skip('non-finite information matrix')

        c = self._cholesky(Pn)
        if c is None:
            return self._skip('information matrix not positive definite')
        d = np.diagonal(c)
        dmin = float(d.min())
        dmax = float(d.max())
        if not dmin > 0.0 or (dmax / dmin) ** 2 > self.max_condition:
            return self._skip('information matrix ill-conditioned')

        # -- h_{k+1} = h + b P_{k+1}^{-1} Y^T tau~ (eq:SPRLS_hd with R_{k+1})
        g = self._g
        np.dot(Ye.T, r, out=g)
        x = self._chol_solve(c, g)
        x *= b
        if not math.isfinite(float(x.sum())):
            return self._skip('non-finite parameter step')

        # -- commit
        if self._all:
            self.h += x
        else:
            self.h[self.estimated] += x
        self.R_inv, self._Pn = Pn, self.R_inv
        self._chol = c
        self._chol_ok = True
        self.forgetting_factor = eta
        self.forgetting_rate = beta
        self.residual_norm = math.sqrt(rn2)
        self.updates += 1
        return True
