"""Disturbance observer inner loop (eq:sys_dis, eq:sys_eq_new, eq:tau, eq:ch_eq, eq:gi_gv).

Per axis i (diagonal nominal inertia M_n, the block diagram "Block diagram of DOb internal loop")::

    tau          = M_n ddq_des + tau_dis_hat                                 (eq:tau)
    tau_dis_hat  = Q(s) [tau - M_n ddq_hat]                                  (eq:sys_dis, eq:sys_eq_new)
                 = Q(s) [tau + M_n g dq_hat] - M_n g dq_hat                  (velocity form)
    dq_hat       = Q_v(s) s q_meas,   Q(s) = g/(s+g),   Q_v(s) = g_v/(s+g_v)

The velocity form needs no second derivative: Q(s) s = g - g Q(s), so Q(s) M_n s dq_hat =
M_n g dq_hat - Q(s) M_n g dq_hat.

Discretisation at the control period dt (1 ms), the choice made for this project:

* Q_v: :class:`quadmanip_model.filters.VelocityFilter` -- backward difference feeding the exact ZOH
  low-pass (exact for positions linear between samples; a ramp is differentiated without bias).
* Q: :class:`quadmanip_model.filters.LowPass` -- the exact zero-order-hold (step-invariant)
  equivalent of g/(s+g), driven by the signal w = tau + M_n g dq_hat *of the previous tick*:
  z_k = a z_{k-1} + (1 - a) w_{k-1}, a = exp(-g dt); tau_dis_hat_k = z_k - M_n g dq_hat_k.
  The tau part of w is held by the actuators over [t_{k-1}, t_k), so for it this is the exact
  discretisation; it is also strictly causal, which the loop needs (tau_k depends on tau_dis_hat_k).

The discrete loop on the nominal plant reproduces eq:ch_eq, s^2 + g_v s + alpha g g_v, to
O(dt) (``test_dob.py``). eq:gi_gv (alpha_i g_i <= g_v_i / 2, alpha_i = M_n_ii / M_ii) is checked at
construction when the plant inertia is given (:func:`check_bandwidth_condition`).

Units: generalized forces N (translations) or N m (rotations); inertias kg or kg m^2; bandwidths
rad/s; dt s. No rclpy, no clock.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from quadmanip_model.filters import LowPass, VelocityFilter

__all__ = ['DOb', 'check_bandwidth_condition', 'bandwidth_ratio', 'BUF_ROWS', 'COEF_ROWS']

#: rows of ``DOb.buf``: the velocity filter's [v, q_prev], the low-pass z, w_prev, q_last, dq_hat,
#: tau_dis_hat, tau, M_n g dq_hat
BUF_ROWS = ('vf_v', 'vf_q_prev', 'z', 'w_prev', 'q_last', 'dq_hat', 'tau_dis_hat', 'tau', 'Mng_dq_hat')
#: rows of ``DOb.coef``: the velocity filter's pole a_v and gain (1 - a_v)/dt, the low-pass pole a and
#: 1 - a, M_n, M_n g
COEF_ROWS = ('vf_a', 'vf_gain', 'lp_a', 'lp_b', 'Mn', 'Mng')

#: Relative tolerance of the eq:gi_gv check (so that g exactly at the bound passes).
GI_GV_RTOL = 1e-9


def bandwidth_ratio(nominal_inertia: np.ndarray, bandwidth: np.ndarray, velocity_bandwidth: np.ndarray,
                    plant_inertia: np.ndarray) -> np.ndarray:
    """alpha_i g_i / g_v_i with alpha_i = M_n_ii / M_ii (eq:ch_eq); eq:gi_gv asks for <= 1/2."""
    Mn = np.asarray(nominal_inertia, dtype=float)
    M = np.asarray(plant_inertia, dtype=float)
    return (Mn / M) * np.asarray(bandwidth, dtype=float) / np.asarray(velocity_bandwidth, dtype=float)


def check_bandwidth_condition(nominal_inertia: Sequence[float], bandwidth: Sequence[float],
                              velocity_bandwidth: Sequence[float], plant_inertia: Sequence[float],
                              names: Optional[Sequence[str]] = None) -> np.ndarray:
    """Check eq:gi_gv, alpha_i g_i <= g_v_i / 2 (damping of eq:ch_eq >= 0.707), for every axis.

    Args:
        nominal_inertia: M_n_ii (n,) [kg or kg m^2].
        bandwidth: g_i (n,) [rad/s].
        velocity_bandwidth: g_v_i (n,) or scalar [rad/s].
        plant_inertia: M_ii (n,) of the real model at the nominal configuration.
        names: axis names for the error message (default 'axis 0', ...).

    Returns:
        alpha (n,).

    Raises:
        ValueError naming the first violating axis, its alpha, g, g_v and the largest allowed g.
    """
    Mn = np.asarray(nominal_inertia, dtype=float).ravel()
    g = np.asarray(bandwidth, dtype=float).ravel()
    gv = np.broadcast_to(np.asarray(velocity_bandwidth, dtype=float), Mn.shape)
    M = np.asarray(plant_inertia, dtype=float).ravel()
    if not (Mn.shape == g.shape == M.shape):
        raise ValueError(f'eq:gi_gv check: shapes differ (M_n {Mn.shape}, g {g.shape}, M_ii {M.shape})')
    if not (np.all(M > 0) and np.all(Mn > 0)):
        raise ValueError(f'eq:gi_gv check: inertias must be > 0 (M_n = {Mn.tolist()}, M_ii = {M.tolist()})')
    names = [f'axis {i}' for i in range(len(Mn))] if names is None else list(names)
    alpha = Mn / M
    for i in range(len(Mn)):
        if alpha[i] * g[i] > 0.5 * gv[i] * (1.0 + GI_GV_RTOL):
            raise ValueError(
                f'eq:gi_gv violated on axis {names[i]!r}: alpha g = {alpha[i]:.4g} * {g[i]:.4g} = '
                f'{alpha[i] * g[i]:.4g} rad/s > g_v / 2 = {0.5 * gv[i]:.4g} rad/s '
                f'(alpha = M_n / M_ii = {Mn[i]:.4g} / {M[i]:.4g}); the DOb bandwidth g must be <= '
                f'{0.5 * gv[i] / alpha[i]:.4g} rad/s')
    return alpha


class DOb:
    """Disturbance observer for n decoupled axes (see the module docstring).

    Args:
        nominal_inertia: M_n diagonal (n,) [kg or kg m^2], > 0.
        bandwidth: DOb bandwidths g (n,) [rad/s], > 0.
        velocity_bandwidth: velocity-filter bandwidths g_v (n,) or scalar [rad/s], > 0.
        dt: period [s].
        plant_inertia: optional M_ii (n,) of the real model at the nominal configuration; if given,
            eq:gi_gv is checked and a ValueError naming the axis is raised when it is violated.
        names: axis names (for messages).

    State (explicit, preallocated): the velocity filter, the low-pass ``z``, the previous tick's
    low-pass input ``w_prev``; outputs ``tau``, ``tau_dis_hat``, ``dq_hat`` are arrays updated in
    place every tick (copy them to keep them).

    Use per tick either ``step(q_meas, ddq_des)`` or, when the outer loop needs ``dq_hat`` of the
    same tick first (attitude PD), ``observe(q_meas)`` then ``command(ddq_des)``.
    """

    def __init__(self, nominal_inertia: Sequence[float], bandwidth: Sequence[float],
                 velocity_bandwidth, dt: float, plant_inertia: Optional[Sequence[float]] = None,
                 names: Optional[Sequence[str]] = None) -> None:
        self.Mn = np.array(nominal_inertia, dtype=float).ravel()
        self.n = self.Mn.shape[0]
        self.g = np.array(np.broadcast_to(np.asarray(bandwidth, dtype=float), (self.n,)))
        self.gv = np.array(np.broadcast_to(np.asarray(velocity_bandwidth, dtype=float), (self.n,)))
        self.dt = float(dt)
        self.names = [f'axis {i}' for i in range(self.n)] if names is None else list(names)
        for label, v in (('nominal_inertia', self.Mn), ('bandwidth', self.g), ('velocity_bandwidth', self.gv)):
            if not (np.all(np.isfinite(v)) and np.all(v > 0)):
                raise ValueError(f'DOb {label} = {v.tolist()}: must be finite and > 0')
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f'DOb dt = {dt!r}: must be finite and > 0 [s]')
        self.alpha: Optional[np.ndarray] = None
        if plant_inertia is not None:
            self.alpha = check_bandwidth_condition(self.Mn, self.g, self.gv, plant_inertia, self.names)
        #: every per-tick array of this observer, one row each (``BUF_ROWS``), so that a compiled
        #: stage (``compiled_dob``) takes the whole state as one argument; the attributes below are
        #: views of it
        self.buf = np.zeros((len(BUF_ROWS), self.n))
        self._vf = VelocityFilter(self.gv, self.dt, out=self.buf[0:2])
        self._lp = LowPass(self.g, self.dt, out=self.buf[2])
        self._Mng = self.Mn * self.g
        self.z = self._lp.output                 # low-pass state (view)
        self.w_prev = self.buf[3]                # low-pass input of the previous tick
        self.q_last = self.buf[4]                # last position sample
        self.dq_hat = self.buf[5]                # velocity estimate of this tick
        self.tau_dis_hat = self.buf[6]           # disturbance estimate of this tick
        self.tau = self.buf[7]                   # command of this tick
        self._tmp = self.buf[8]                  # M_n g dq_hat of this tick
        #: the constants per axis, rows ``COEF_ROWS`` (read by the compiled stage)
        self.coef = np.array([self._vf.a, self._vf._gain, self._lp.a, self._lp.b, self.Mn, self._Mng])
        self._observed = False
        self.reset(None)

    # ------------------------------------------------------------------------------------------
    def reset(self, q0: Optional[np.ndarray], dq0: Optional[np.ndarray] = None,
              tau_dis0: Optional[np.ndarray] = None) -> None:
        """Start at position q0 (None: the first sample primes the velocity filter), velocity dq0
        (default 0) and disturbance estimate tau_dis0 (default 0; e.g. gravity for a hover start).
        The filter state is set so that, with the plant at rest, tau_dis_hat stays at tau_dis0."""
        dq = np.zeros(self.n) if dq0 is None else np.asarray(dq0, dtype=float)
        d0 = np.zeros(self.n) if tau_dis0 is None else np.asarray(tau_dis0, dtype=float)
        self._vf.reset(q0, dq)
        if q0 is not None:
            self.q_last[:] = q0
        self.dq_hat[:] = dq
        # steady state of z = Q w with w = tau + M_n g dq and tau = tau_dis0 at rest
        self._lp.reset(d0 + self._Mng * dq)
        self.w_prev[:] = self.z
        self.tau_dis_hat[:] = d0
        self.tau[:] = d0
        self._observed = False

    def observe(self, q_meas: np.ndarray) -> np.ndarray:
        """Take this tick's position sample; update dq_hat and tau_dis_hat. Returns dq_hat."""
        self.q_last[:] = q_meas
        self.dq_hat[:] = self._vf.step(q_meas)
        z = self._lp.step(self.w_prev)           # z_k from w_{k-1} (exact ZOH)
        np.multiply(self._Mng, self.dq_hat, out=self._tmp)
        np.subtract(z, self._tmp, out=self.tau_dis_hat)
        self._observed = True
        return self.dq_hat

    def command(self, ddq_des: np.ndarray) -> np.ndarray:
        """tau = M_n ddq_des + tau_dis_hat (eq:tau) for this tick; call after ``observe``."""
        if not self._observed:
            raise RuntimeError('DOb.command called before observe in this tick')
        np.multiply(self.Mn, ddq_des, out=self.tau)
        self.tau += self.tau_dis_hat
        np.add(self.tau, self._tmp, out=self.w_prev)   # w_k = tau_k + M_n g dq_hat_k
        self._observed = False
        return self.tau

    def step(self, q_meas: np.ndarray, ddq_des: np.ndarray) -> np.ndarray:
        """One tick: observe(q_meas) then command(ddq_des). Returns tau (n,)."""
        self.observe(q_meas)
        return self.command(ddq_des)

    def override_command(self, tau: np.ndarray) -> None:
        """Replace this tick's command by the one actually applied (e.g. a held safe command), so
        that the observer's input w stays consistent with the plant's input."""
        self.tau[:] = tau
        np.add(self.tau, self._tmp, out=self.w_prev)

    # --- explicit state (analysis, tests) -----------------------------------------------------
    def state_vector(self) -> np.ndarray:
        """[q_last, dq_hat, z, w_prev] (4n,): everything the next tick depends on."""
        return np.concatenate([self.q_last, self.dq_hat, self.z, self.w_prev])

    def set_state_vector(self, x: np.ndarray) -> None:
        """Inverse of :meth:`state_vector` (the velocity filter is primed with q_last)."""
        n = self.n
        self.q_last[:] = x[0:n]
        self.dq_hat[:] = x[n:2 * n]
        self._vf.reset(self.q_last, self.dq_hat)
        self._lp.reset(x[2 * n:3 * n])
        self.w_prev[:] = x[3 * n:4 * n]
        self._observed = False
