"""eq:qdd_des in one compiled call (numba): ``impedance.TaskToJoint.solve`` with ``damped_solve``.

``TaskToJoint.solve`` is four matrix-vector products, a column gather, an SVD of J_zeta and the
(damped) solve, ~20 µs a tick in numpy and LAPACK calls. ``solve`` below does the same steps in the
same order (the SVD is LAPACK's dgesdd through numba's ``np.linalg.svd``, as ``impedance._svd``). The
numpy path stays for ``QUADMANIP_COMPILED=0``; the tests hold both equal to round-off
(quadmanip_control/test/test_compiled_qdd.py).
"""
from __future__ import annotations

import math

import numpy as np

from quadmanip_model.compiled import njit

_ZETA = (0, 1, 2, 3, 6, 7)      # quadmanip_model.kinematics.ZETA_IDX


@njit(cache=True)
def solve(J_v, dJ_v, Q_e, dQ_e, ddchi_des, dchi_r, ddsigma, dqq, decoupled, epsilon, J, rhs, x, out):
    """ddzeta^des into x (6,) from rhs = Q_e ddchi_des + dQ_e dchi_r - dJ_v dqq - J_sigma ddsigma and
    J = J_zeta (its position-by-joint block zeroed when ``decoupled``); out = [singular (0/1),
    s_min]. Non-finite J or rhs: x = 0, singular, s_min = 0 (``impedance.damped_solve``)."""
    finite = True
    for r in range(6):
        acc = 0.0
        for k in range(6):
            acc += Q_e[r, k] * ddchi_des[k]
        t = 0.0
        for k in range(6):
            t += dQ_e[r, k] * dchi_r[k]
        acc += t
        t = 0.0
        for k in range(8):
            t += dJ_v[r, k] * dqq[k]
        acc -= t
        acc -= J_v[r, 4] * ddsigma[0] + J_v[r, 5] * ddsigma[1]
        rhs[r] = acc
        if not math.isfinite(acc):
            finite = False
        for c in range(6):
            J[r, c] = J_v[r, _ZETA[c]]
            if decoupled and r < 3 and c >= 4:
                J[r, c] = 0.0
            if not math.isfinite(J[r, c]):
                finite = False
    if not finite:
        for c in range(6):
            x[c] = 0.0
        out[0] = 1.0
        out[1] = 0.0
        return
    U, s, Vt = np.linalg.svd(J)
    s_min = s[5]
    Ub = np.empty(6)
    for k in range(6):
        acc = 0.0
        for r in range(6):
            acc += U[r, k] * rhs[r]
        Ub[k] = acc
    if s_min >= epsilon and s_min > 0.0:
        for k in range(6):
            Ub[k] = Ub[k] / s[k]
        out[0] = 0.0
    else:
        lam2 = (1.0 - (s_min / epsilon) ** 2) * epsilon ** 2 if epsilon > 0 else 1e-12
        lam2 = max(lam2, 1e-18)
        for k in range(6):
            Ub[k] = (s[k] / (s[k] * s[k] + lam2)) * Ub[k]
        out[0] = 1.0
    for c in range(6):
        acc = 0.0
        for k in range(6):
            acc += Vt[k, c] * Ub[k]
        x[c] = acc
    out[1] = s_min
