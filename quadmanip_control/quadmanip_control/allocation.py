"""Actuator allocation, eq:ufinal: u = B_6^-1 [tau_zeta(3,4); tau_sigma; tau_zeta(5,6)].

B_6 = B(3:8, 1:6) (rows z, psi, theta, phi, theta1, theta2 of ``InputMap.B``; ``InputMap.B6``).
Nothing is clipped here: the plant (the real actuators) saturates. The allocator only reports, per
actuator, how often the command would be clipped by the limits of the parameter file (rotor thrust
[thrust_min, thrust_max] N, servo torque +-torque_max N m).

u = [F1, F2, F3, F4, tau_m1, tau_m2] [N x4, N m x2].
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np
from scipy.linalg import lapack as _lapack

__all__ = ['allocate', 'Allocator', 'stack_b6_rhs']


def stack_b6_rhs(tau_zeta: np.ndarray, tau_sigma: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
    """[tau_zeta(3), tau_zeta(4), tau_sigma(1), tau_sigma(2), tau_zeta(5), tau_zeta(6)] (6,) in the
    row order of B_6 (1-based indices of the paper)."""
    out = np.empty(6) if out is None else out
    out[0] = tau_zeta[2]
    out[1] = tau_zeta[3]
    out[2] = tau_sigma[0]
    out[3] = tau_sigma[1]
    out[4] = tau_zeta[4]
    out[5] = tau_zeta[5]
    return out


def allocate(input_map: Any, q: np.ndarray, tau_zeta: np.ndarray, tau_sigma: np.ndarray) -> np.ndarray:
    """eq:ufinal: u (6,) solving B_6(q) u = [tau_zeta(3,4); tau_sigma; tau_zeta(5,6)]."""
    return np.linalg.solve(input_map.B6(q), stack_b6_rhs(tau_zeta, tau_sigma))


class Allocator:
    """eq:ufinal with would-be-saturation bookkeeping.

    Args:
        input_map: ``quadmanip_model.input_map.InputMap`` (provides ``B6(q)``).
        u_min, u_max: actuator limits (6,) used only for reporting.

    Attributes:
        u: last command (6,).
        would_clip_low, would_clip_high: (6,) int, ticks each actuator would have been clipped.
        saturated: (6,) bool, the last command is outside the limits.
        singular_count: ticks B_6 could not be solved (u then non-finite: the caller's NaN policy).
    """

    def __init__(self, input_map: Any, u_min: np.ndarray, u_max: np.ndarray) -> None:
        self.input_map = input_map
        self.u_min = np.asarray(u_min, dtype=float).copy()
        self.u_max = np.asarray(u_max, dtype=float).copy()
        self.u = np.zeros(6)
        self._rhs = np.zeros(6)
        self.would_clip_low = np.zeros(6, dtype=np.int64)
        self.would_clip_high = np.zeros(6, dtype=np.int64)
        self.saturated = np.zeros(6, dtype=bool)
        self.singular_count = 0

    def step(self, q: np.ndarray, tau_zeta: np.ndarray, tau_sigma: np.ndarray,
             B6: Optional[np.ndarray] = None) -> np.ndarray:
        """u (6,) (array updated in place; non-finite if B_6 is singular). ``B6``: B_6(q) if the
        caller has it already (``InputMap.B(q)[2:8]``), else it is evaluated here."""
        stack_b6_rhs(tau_zeta, tau_sigma, self._rhs)
        if B6 is None:
            B6 = self.input_map.B6(q)
        # LAPACK dgesv (LU with partial pivoting, what np.linalg.solve runs) without numpy's
        # per-call wrapper; info > 0: exactly singular (np.linalg.solve: LinAlgError)
        _, _, x, info = _lapack.dgesv(B6, self._rhs)
        if info == 0:
            self.u[:] = x
        else:
            self.singular_count += 1
            self.u[:] = np.nan
            self.saturated[:] = False
            return self.u
        low = self.u < self.u_min
        high = self.u > self.u_max
        self.would_clip_low += low
        self.would_clip_high += high
        np.logical_or(low, high, out=self.saturated)
        return self.u

    def reset_counters(self) -> None:
        self.would_clip_low[:] = 0
        self.would_clip_high[:] = 0
        self.saturated[:] = False
        self.singular_count = 0
