"""Synthetic data for the estimator tests: a smooth helix-like trajectory q(t) with analytic dq, ddq,
and the exact generalized force of the model, tau = Y(q, dq, ddq, chi_e, dchi_e) h_true (eq:reg_tot),
i.e. M ddq + C dq + G + tau_l + tau_w with a known h. Not a test module (no test_ prefix)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# q_i(t) = c_i + sum_j A_ij sin(w_ij t + p_ij): [x, y, z, psi, theta, phi, theta1, theta2]
_C = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
_TERMS = (
    # (index, amplitude, omega [rad/s], phase)
    (0, 0.5, 0.6, 0.5 * np.pi), (0, 0.05, 1.7, 0.3),
    (1, 0.5, 0.6, 0.0), (1, 0.05, 1.3, 1.1),
    (2, 0.2, 0.35, 0.0), (2, 0.03, 1.9, 0.7),
    (3, 0.3, 0.25, 0.0), (3, 0.05, 1.1, 2.0),
    (4, -0.5 * 0.36 / 9.81, 0.6, 0.5 * np.pi), (4, 0.02, 2.3, 0.4),
    (5, 0.5 * 0.36 / 9.81, 0.6, 0.0), (5, 0.02, 1.9, 1.4),
    (6, 0.3, 0.45, 0.0), (6, 0.05, 1.5, 0.9),
    (7, 0.25, 0.55, 1.0), (7, 0.05, 1.2, 0.2),
)


def trajectory(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, dq, ddq) at time t [s]."""
    q = _C.copy()
    dq = np.zeros(8)
    ddq = np.zeros(8)
    for i, a, w, p in _TERMS:
        s, c = np.sin(w * t + p), np.cos(w * t + p)
        q[i] += a * s
        dq[i] += a * w * c
        ddq[i] -= a * w * w * s
    return q, dq, ddq


@dataclass
class Sample:
    t: float
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    chi: np.ndarray
    dchi: np.ndarray
    tau: np.ndarray
    F_e: np.ndarray


def generate(regressor, kinematics, h_true_fn, T: float, dt: float = 1e-3):
    """Yield Samples over [0, T). h_true_fn(t) -> (n_h,) lets a parameter step in time."""
    n = int(round(T / dt))
    Y = np.empty((8, regressor.n_h))
    for k in range(n):
        t = k * dt
        q, dq, ddq = trajectory(t)
        chi = kinematics.end_effector(q)
        dchi = kinematics.ee_rate(q, dq)
        h = h_true_fn(t)
        regressor.Y(q, dq, ddq, chi, dchi, out=Y)
        tau = Y @ h
        hl = h[regressor.sl_l]
        F_e = hl[:6] * chi + hl[6:] * dchi
        yield Sample(t, q, dq, ddq, chi, dchi, tau, F_e)
