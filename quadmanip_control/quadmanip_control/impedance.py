"""Task-space impedance law (eq:xe_des) and the task-to-joint transformation (eq:qdd_des).

eq:xe_des::

    ddchi_e^des = ddchi_e,r + S_c,d (chi_e,r - chi_e) + D_c,d (dchi_e,r - dchi_e) - F_e_hat

chi_e = [x_e, y_e, z_e, psi_e, theta_e, phi_e] [m, rad] (ZYX Euler angles of R_e); the angle errors
are wrapped to (-pi, pi]. As printed, S_c,d and D_c,d act as acceleration gains [1/s^2, 1/s] and the
estimated wrench F_e_hat [N, N m] is subtracted from an acceleration (unit effective mass and
inertia), exactly as in the paper.

eq:qdd_des (time derivative of eq:xedot, v_e = Q_e dchi_e = J_zeta dzeta + J_sigma dsigma)::

    ddzeta^des = J_zeta^-1 (Q_e ddchi_e^des + dQ_e dchi_e,r - dJ_zeta dzeta - J_sigma ddsigma - dJ_sigma dsigma)

J_zeta^-1 is a damped least-squares inverse when the smallest singular value of J_zeta drops below
a threshold epsilon: lambda^2 = (1 - (s_min/epsilon)^2) epsilon^2 (Nakamura-Hanafusa / Chiaverini
rule), so the solution is continuous across the threshold, exact above it, always finite; such ticks
are flagged and counted. Kinematics (J_zeta, J_sigma, Q_e and their derivatives) come from
``quadmanip_model.kinematics.Kinematics``.
"""
from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import numpy as np
from scipy.linalg import lapack as _lapack

from quadmanip_model import compiled
from quadmanip_model.kinematics import SIGMA_IDX, ZETA_IDX

from . import compiled_qdd

__all__ = ['ImpedanceLaw', 'TaskToJoint', 'wrap_angle', 'damped_solve']


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles [rad] to (-pi, pi] (elementwise, returns a new array)."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


class ImpedanceLaw:
    """eq:xe_des with diagonal S_c,d (6,) [1/s^2] and D_c,d (6,) [1/s]."""

    def __init__(self, stiffness: Sequence[float], damping: Sequence[float]) -> None:
        self.S = np.array(stiffness, dtype=float).ravel()
        self.D = np.array(damping, dtype=float).ravel()
        if self.S.shape != (6,) or self.D.shape != (6,):
            raise ValueError(f'ImpedanceLaw: stiffness and damping must have 6 values, got {self.S.shape}, {self.D.shape}')
        if not (np.all(np.isfinite(self.S)) and np.all(np.isfinite(self.D))):
            raise ValueError('ImpedanceLaw: stiffness and damping must be finite')
        #: [error, derror, ddchi_des] (3, 6), one array (the compiled impedance stage takes it whole)
        self.buf = np.zeros((3, 6))
        self.error = self.buf[0]       # e_e = chi_r - chi (angles wrapped)
        self.derror = self.buf[1]      # de_e
        self.ddchi_des = self.buf[2]

    def step(self, chi_r: np.ndarray, dchi_r: np.ndarray, ddchi_r: np.ndarray, chi_e: np.ndarray,
             dchi_e: np.ndarray, F_e_hat: np.ndarray) -> np.ndarray:
        """ddchi_e^des (6,) [m/s^2, rad/s^2] (array updated in place).

        Elementwise on Python floats: the same IEEE operations, in the same order, as the numpy
        form S e + D de + ddchi_r - F_e_hat with e[3:6] = wrap_angle(e[3:6]) (bit-identical)."""
        pi, two_pi = math.pi, 2.0 * math.pi
        e = [a - b for a, b in zip(_floats(chi_r), _floats(chi_e))]
        for i in (3, 4, 5):
            e[i] = pi - (pi - e[i]) % two_pi                  # wrap_angle (np.mod == Python %)
        de = [a - b for a, b in zip(_floats(dchi_r), _floats(dchi_e))]
        self.error[:] = e
        self.derror[:] = de
        # S and D are read every tick (the impedance node changes them in place at run time)
        self.ddchi_des[:] = [S * ei + D * dei + dd - F for S, D, ei, dei, dd, F
                             in zip(self.S.tolist(), self.D.tolist(), e, de, _floats(ddchi_r), _floats(F_e_hat))]
        return self.ddchi_des


def _all_f64(*arrays) -> bool:
    """Every argument a float64 ndarray (what the compiled solve is compiled for)."""
    return all(type(a) is np.ndarray and a.dtype == np.float64 for a in arrays)


def _floats(v) -> list:
    """A vector as a list of Python floats."""
    return v.tolist() if isinstance(v, np.ndarray) else [float(x) for x in v]


def _svd(J: np.ndarray):
    """U, s, Vt of J: LAPACK dgesdd (what np.linalg.svd runs) without numpy's per-call wrapper;
    np.linalg.svd (LinAlgError) if it does not converge."""
    U, s, Vt, info = _lapack.dgesdd(J)
    if info != 0:
        return np.linalg.svd(J)
    return U, s, Vt


def damped_solve(J: np.ndarray, b: np.ndarray, epsilon: float) -> tuple:
    """Solve J x = b; damped least squares when s_min(J) < epsilon.

    Returns (x, singular: bool, s_min). Never NaN for finite inputs (x = 0 if J is not finite)."""
    if not (np.isfinite(J).all() and np.isfinite(b).all()):
        return np.zeros(J.shape[1]), True, 0.0
    U, s, Vt = _svd(J)
    s_min = float(s[-1])
    if s_min >= epsilon and s_min > 0.0:
        x = Vt.T @ ((U.T @ b) / s)
        return x, False, s_min
    lam2 = (1.0 - (s_min / epsilon) ** 2) * epsilon ** 2 if epsilon > 0 else 1e-12
    lam2 = max(lam2, 1e-18)
    x = Vt.T @ ((s / (s * s + lam2)) * (U.T @ b))
    return x, True, s_min


class TaskToJoint:
    """eq:qdd_des: desired zeta acceleration from the desired task acceleration.

    Args:
        kinematics: ``quadmanip_model.kinematics.Kinematics``.
        damping_threshold: epsilon, the smallest singular value of J_zeta below which the damped
            inverse is used [same units as J_zeta].
        inversion: ``"full"`` -- J_zeta^-1 exactly as eq:qdd_des; ``"decoupled"`` -- the block of
            J_zeta that maps the joint rates to the end-effector *position* is left out of the
            inversion (set to zero), so the base translation is not asked to cancel, at the joint
            loops' bandwidth, the end-effector displacement caused by the arm joints. The
            position feedback of eq:xe_des still contains that displacement, so the steady state
            is unchanged; only its fast transient is left to feedback (docs/deviations.md: the full
            inverse closes a fast loop orientation -> base translation -> tilt -> arm that is
            unstable for every noise-feasible attitude bandwidth).

    Attributes:
        ddzeta_des: last output (6,).
        singular: the last tick used the damped inverse.
        singular_count: ticks that did.
        s_min: last smallest singular value of J_zeta.
    """

    def __init__(self, kinematics: Any, damping_threshold: float = 1e-3, inversion: str = 'full') -> None:
        if inversion not in ('full', 'decoupled'):
            raise ValueError(f"TaskToJoint inversion = {inversion!r}: must be 'full' or 'decoupled'")
        self.kin = kinematics
        self.epsilon = float(damping_threshold)
        self.inversion = inversion
        self.J_used = np.zeros((6, 6))
        self.ddzeta_des = np.zeros(6)
        self.singular = False
        self.singular_count = 0
        self.s_min = float('nan')
        self._rhs = np.zeros(6)
        self._tmp = np.zeros(6)
        self._x = np.zeros(6)
        self._out = np.zeros(2)
        self._compiled = compiled.enabled()
        if self._compiled:      # compile or load from numba's cache now, not at the first tick
            z6, z8 = np.zeros((6, 6)), np.zeros((6, 8))
            compiled_qdd.solve(z8, z8, z6, z6, np.zeros(6), np.zeros(6), np.zeros(2), np.zeros(8), False,
                               self.epsilon, np.zeros((6, 6)), np.zeros(6), np.zeros(6), np.zeros(2))

    def step(self, q: np.ndarray, dq: np.ndarray, ddchi_des: np.ndarray, dchi_r: np.ndarray,
             ddsigma: np.ndarray, dq_quadratic: Optional[np.ndarray] = None) -> np.ndarray:
        """ddzeta^des (6,) [m/s^2, rad/s^2] at (q, dq) [m, rad, m/s, rad/s] for ddchi_e^des (6,),
        the reference rate dchi_e,r (6,) and the sigma acceleration ddsigma (2,).

        ``dq_quadratic`` (default dq) is the rate used in the terms that are quadratic in the rates
        (dJ_zeta dzeta, dJ_sigma dsigma, dQ_e): with a noisy rate estimate, E[dq_i dq_j] carries the
        noise variance into a constant acceleration bias, so a smoother estimate is handed in here
        (docs/deviations.md)."""
        kin = self.kin
        dqq = dq if dq_quadratic is None else dq_quadratic
        J_v = kin.velocity_jacobian(q)
        chi = kin.end_effector(q)
        Q_e = kin.Q_e(chi)
        dchi_q = kin.Q_e_inv(chi) @ (J_v @ dqq)
        dJ_v = kin.velocity_jacobian_dot(q, dqq)
        dQ_e = kin.Q_e_dot(chi, dchi_q)
        return self.solve(J_v, dJ_v, Q_e, dQ_e, dq, ddchi_des, dchi_r, ddsigma, dqq)

    def solve(self, J_v: np.ndarray, dJ_v: np.ndarray, Q_e: np.ndarray, dQ_e: np.ndarray, dq: np.ndarray,
              ddchi_des: np.ndarray, dchi_r: np.ndarray, ddsigma: np.ndarray,
              dq_quadratic: Optional[np.ndarray] = None) -> np.ndarray:
        """eq:qdd_des from precomputed kinematics: J_v (6,8) = [J_zeta | J_sigma] in q order, its time
        derivative dJ_v (along dq_quadratic), Q_e and dQ_e (6,6)."""
        dqq = dq if dq_quadratic is None else dq_quadratic
        rhs = self._rhs
        if self._compiled and _all_f64(J_v, dJ_v, Q_e, dQ_e, ddchi_des, dchi_r, ddsigma, dqq):
            o = self._out
            compiled_qdd.solve(J_v, dJ_v, Q_e, dQ_e, ddchi_des, dchi_r, ddsigma, dqq,
                               self.inversion == 'decoupled', self.epsilon, self.J_used, rhs, self._x, o)
            singular, s_min = o[0] != 0.0, float(o[1])
            x = self._x
        else:
            x, singular, s_min = self._solve_numpy(J_v, dJ_v, Q_e, dQ_e, ddchi_des, dchi_r, ddsigma, dqq)
        self.singular = singular
        self.s_min = s_min
        if singular:
            self.singular_count += 1
        self.ddzeta_des[:] = x
        return self.ddzeta_des

    def _solve_numpy(self, J_v, dJ_v, Q_e, dQ_e, ddchi_des, dchi_r, ddsigma, dqq) -> tuple:
        """eq:qdd_des in numpy and LAPACK (the path without numba; the kernel's reference):
        (x, singular, s_min)."""
        rhs, tmp = self._rhs, self._tmp
        np.dot(Q_e, ddchi_des, out=rhs)
        rhs += np.dot(dQ_e, dchi_r, out=tmp)
        rhs -= np.dot(dJ_v, dqq, out=tmp)                # dJ_zeta dzeta + dJ_sigma dsigma
        rhs -= np.dot(J_v[:, 4:6], ddsigma, out=tmp)     # J_sigma ddsigma (SIGMA_IDX = [4, 5])
        J = self.J_used
        np.take(J_v, ZETA_IDX, axis=1, out=J)            # J_zeta
        if self.inversion == 'decoupled':
            J[0:3, 4:6] = 0.0
        return damped_solve(J, rhs, self.epsilon)
