"""Attitude (sigma = [theta, phi]) reference and PD loop: eq:sigmad, eq:K_sig.

eq:sigmad, the "simplified nonholonomic constraint"::

    sigma_b,r = 1/tau_zeta(3) [[C(psi),  S(psi)],
                               [S(psi), -C(psi)]] [tau_zeta(1), tau_zeta(2)]

Sign check with the real input map (eq:Rb, eq:H, ``InputMap.B``): the thrust force in the world is
R_b e_z sum(F) with R_b e_z = [C psi S theta C phi + S psi S phi, S psi S theta C phi - C psi S phi,
C theta C phi]. Linearised at level hover it is tau_z [[C psi, S psi], [S psi, -C psi]] [theta, phi]
(tau_z = C theta C phi sum F the z generalized force): +theta accelerates +x at psi = 0, +phi
accelerates -y. The 2x2 matrix is symmetric and orthogonal (its own inverse), so eq:sigmad as printed
inverts it exactly -- no sign change needed (``test_attitude.py::test_sigmad_inverts_input_map``).

eq:K_sig, PD with velocity feedback: ddsigma_des = K_p (sigma_r - sigma) - K_d dsigma_hat [rad/s^2].
The Table's "K_p_sigma / K_d_sigma = 20 I2" is read as the ratio K_p / K_d = 20 s^-1 (the PD zero
at 20 rad/s); see docs/deviations.md for the evidence and the chosen K_d.

:class:`ReferenceFilter` is an optional critically damped second-order prefilter on sigma_b,r
(docs/deviations.md: it keeps the measurement noise carried by tau_zeta(1,2) out of the rotor
commands). Units: rad, rad/s, rad/s^2, N.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
import scipy.linalg as sla

__all__ = ['sigma_reference', 'SigmaReference', 'AttitudePD', 'ReferenceFilter']


def sigma_reference(tau_zeta: np.ndarray, psi: float, out: Optional[np.ndarray] = None,
                    min_thrust: float = 1e-6) -> np.ndarray:
    """eq:sigmad: sigma_b,r = [theta_r, phi_r] [rad] from tau_zeta (6,) [N, N m] and the yaw psi [rad].

    ``tau_zeta(3)`` (0-based index 2, the z generalized force) below ``min_thrust`` [N] is replaced
    by ``min_thrust`` (a falling vehicle has no tilt authority; the result stays finite)."""
    out = np.empty(2) if out is None else out
    tz = max(float(tau_zeta[2]), min_thrust)
    c, s = math.cos(psi), math.sin(psi)
    tx, ty = float(tau_zeta[0]), float(tau_zeta[1])
    out[0] = (c * tx + s * ty) / tz
    out[1] = (s * tx - c * ty) / tz
    return out


class SigmaReference:
    """eq:sigmad with bookkeeping: thrust floor and an optional tilt limit.

    Args:
        min_thrust: floor on tau_zeta(3) [N] (counted in ``thrust_floor_count``).
        max_tilt: limit on |theta_r|, |phi_r| [rad] (None: no limit; counted in ``tilt_limit_count``).
    """

    def __init__(self, min_thrust: float = 0.1, max_tilt: Optional[float] = None) -> None:
        self.min_thrust = float(min_thrust)
        self.max_tilt = None if max_tilt is None or max_tilt <= 0 else float(max_tilt)
        self.sigma_r = np.zeros(2)
        self.thrust_floor_count = 0
        self.tilt_limit_count = 0

    def step(self, tau_zeta: np.ndarray, psi: float) -> np.ndarray:
        """sigma_b,r (2,) [rad] (array updated in place)."""
        if tau_zeta[2] < self.min_thrust:
            self.thrust_floor_count += 1
        sigma_reference(tau_zeta, psi, self.sigma_r, self.min_thrust)
        if self.max_tilt is not None and np.max(np.abs(self.sigma_r)) > self.max_tilt:
            self.tilt_limit_count += 1
            np.clip(self.sigma_r, -self.max_tilt, self.max_tilt, out=self.sigma_r)
        return self.sigma_r


class AttitudePD:
    """eq:K_sig: ddsigma_des = K_p (sigma_r - sigma) - K_d dsigma [rad/s^2].

    Args:
        kp: K_p_sigma (2,) [1/s^2]; kd: K_d_sigma (2,) [1/s].
    """

    def __init__(self, kp: Sequence[float], kd: Sequence[float]) -> None:
        self.kp = np.array(np.broadcast_to(np.asarray(kp, dtype=float), (2,)))
        self.kd = np.array(np.broadcast_to(np.asarray(kd, dtype=float), (2,)))
        if not (np.all(np.isfinite(self.kp)) and np.all(np.isfinite(self.kd))
                and np.all(self.kp >= 0) and np.all(self.kd >= 0)):
            raise ValueError(f'AttitudePD gains kp = {self.kp.tolist()}, kd = {self.kd.tolist()}: must be finite, >= 0')
        self.ddsigma_des = np.zeros(2)

    def step(self, sigma_r: np.ndarray, sigma: np.ndarray, dsigma: np.ndarray) -> np.ndarray:
        """ddsigma_des (2,) (array updated in place)."""
        out = self.ddsigma_des
        np.subtract(sigma_r, sigma, out=out)
        out *= self.kp
        out -= self.kd * dsigma
        return out

    def natural_frequency(self) -> np.ndarray:
        """sqrt(K_p) [rad/s] (closed loop with an ideal inner loop, s^2 + K_d s + K_p)."""
        return np.sqrt(self.kp)

    def damping_ratio(self) -> np.ndarray:
        """K_d / (2 sqrt(K_p)) [-]."""
        with np.errstate(divide='ignore'):
            return self.kd / (2.0 * np.sqrt(self.kp))


class ReferenceFilter:
    """Critically damped second-order low-pass w^2/(s+w)^2 on n signals, exact ZOH at dt.

    ``bandwidth <= 0`` disables it (output = input). ``step(x)`` returns the output of this tick
    y_k (``out``; its rate dy_k in ``dout``), then advances the state with x held over the coming
    period, so y_k depends on x_{k-1} and before (strictly causal, exact ZOH), except when disabled.
    """

    def __init__(self, bandwidth: float, dt: float, n: int = 2) -> None:
        self.bandwidth = float(bandwidth)
        self.n = int(n)
        self.enabled = self.bandwidth > 0
        #: the state and outputs [y, dy, out, dout] (4, n), one array (the compiled DOb stage takes it
        #: as one argument); the attributes are views
        self.buf = np.zeros((4, self.n))
        self.y, self.dy, self.out, self.dout = self.buf
        #: [a00, a01, a10, a11, b0, b1] of the exact ZOH step (zeros when disabled)
        self.coef = np.zeros(6)
        if self.enabled:
            w = self.bandwidth
            Ac = np.array([[0.0, 1.0], [-w * w, -2.0 * w]])
            Bc = np.array([0.0, w * w])
            big = np.zeros((3, 3))
            big[:2, :2] = Ac * dt
            big[:2, 2] = Bc * dt
            E = sla.expm(big)
            self._A = E[:2, :2]
            self._B = E[:2, 2]
            self._coef = (*self._A.ravel().tolist(), *self._B.tolist())   # a00, a01, a10, a11, b0, b1
            self.coef[:] = self._coef

    def reset(self, y0: np.ndarray) -> None:
        self.y[:] = y0
        self.dy[:] = 0.0
        self.out[:] = y0
        self.dout[:] = 0.0

    def step(self, x: np.ndarray) -> np.ndarray:
        if not self.enabled:
            self.out[:] = x
            return self.out
        # elementwise on Python floats, the same operations in the same order as
        # y' = A00 y + A01 dy + B0 x, dy' = A10 y + A11 dy + B1 x on arrays (bit-identical)
        y, dy = self.y.tolist(), self.dy.tolist()
        self.out[:] = y
        self.dout[:] = dy
        xs = x.tolist() if isinstance(x, np.ndarray) else x
        if not isinstance(xs, (list, tuple)) or len(xs) != self.n:
            xs = np.broadcast_to(np.asarray(x, dtype=float), (self.n,)).tolist()
        a00, a01, a10, a11, b0, b1 = self._coef
        self.y[:] = [a00 * u + a01 * v + b0 * w for u, v, w in zip(y, dy, xs)]
        self.dy[:] = [a10 * u + a11 * v + b1 * w for u, v, w in zip(y, dy, xs)]
        return self.out

    @property
    def state_size(self) -> int:
        return 2 * self.n if self.enabled else 0

    def state_vector(self) -> np.ndarray:
        """[y, dy] (2n,), or empty when disabled (no state)."""
        if not self.enabled:
            return np.zeros(0)
        return np.concatenate([self.y, self.dy])

    def set_state_vector(self, x: np.ndarray) -> None:
        if not self.enabled:
            return
        self.y[:] = x[:self.n]
        self.dy[:] = x[self.n:2 * self.n]
