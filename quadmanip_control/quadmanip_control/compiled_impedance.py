"""The impedance stage's normal tick in one compiled call (numba): ``controller.ImpedanceStage.step``
after the reference and the wrench estimate are chosen.

Why: ``ImpedanceStage.step`` is two velocity filters, the sigma smoother, one kinematics pass
(``compiled.kinematics_evaluate``), eq:xedot's rate, eq:xe_des and eq:qdd_des (``compiled_qdd.solve``),
~30 µs a tick of Python calls around ~3 µs of compiled arithmetic (docs/performance.md). ``tick`` runs
the same steps in the same order on the cores' own arrays (the filters' state, the stage's buffers,
the ``KinematicState`` buffer), so the Python path (``QUADMANIP_COMPILED=0``, the first tick, the
failsafe ticks and the Euler-singular tick) continues from where a compiled tick left off. The tests
hold both paths equal to round-off (quadmanip_control/test/test_compiled_impedance.py).

Rounding differences from the Python path: Q_e^-1 (J_v dq) and the angle wrap are evaluated as loops
on the same operands (numpy's dot may sum in another order); nothing else.

Units: as ``controller.ImpedanceStage`` (m, rad, s; F_e_hat N, N m).
"""
from __future__ import annotations

import math

from quadmanip_model.compiled import _CHI, _DJV, _DQE, _JV, _QE, _QEI, kinematics_evaluate, njit

from .compiled_qdd import solve

#: rows of ``ImpedanceStage.buf8`` and ``buf6`` (the stage's per-tick vectors)
BUF8_ROWS = ('q', 'q_last', 'dq_hat', 'dq_quad', 'q_fb', 'dq_fb', 'dq_quad_fb')
BUF6_ROWS = ('chi_e', 'dchi_e', 'ddchi_des', 'ddzeta_des', 'v6')

#: return values of ``tick``
OK = 0
EULER_SINGULAR = 1        # kinematics_evaluate found cos(theta_e) ~ 0: chi_e written, nothing else
NOT_FINITE = 2            # ddzeta_des not finite: the last one kept (the stage counts the fault)


@njit(cache=True)
def _vf_step(state, a, gain, q, out):
    """VelocityFilter.step (primed): state rows [v, q_prev]; v into out."""
    for i in range(q.shape[0]):
        d = q[i] - state[1, i]
        state[1, i] = q[i]
        v = state[0, i] * a[i] + d * gain[i]
        state[0, i] = v
        out[i] = v


@njit(cache=True)
def tick(chi_r, dchi_r, ddchi_r, F, dds_in, smoothed, vf_state, vf_a, vf_gain, vq_state, vq_a, vq_gain,
         b8, b6, sm_buf, sm_coef, sm_w, b2, ks, L0, L1, L2, singular_cos, S, D, law_buf,
         decoupled, epsilon, J_used, rhs, x, out2):
    """One tick of ``ImpedanceStage.step`` from the sanitised measurement b8[0] (q) and the chosen
    reference (chi_r, dchi_r, ddchi_r) and wrench F (6,): the velocity filters, q_last, the feedback
    vectors with sigma smoothed (``smoothed``: the critically damped smoother of bandwidth sm_w,
    buffer rows y, dy, out, dout; b2 rows sigma_s, ddsigma) or measured (ddsigma = dds_in), the
    kinematics into ks, chi_e and dchi_e, eq:xe_des into law_buf (rows error, derror, ddchi_des) and
    b6[2], eq:qdd_des into x (out2 = [singular, s_min]) and b6[3]. Returns OK, EULER_SINGULAR or
    NOT_FINITE."""
    q, q_last, dq_hat, dq_quad, q_fb, dq_fb, dq_quad_fb = b8[0], b8[1], b8[2], b8[3], b8[4], b8[5], b8[6]
    chi_e, dchi_e, ddchi_des, ddzeta_des, v6 = b6[0], b6[1], b6[2], b6[3], b6[4]
    sigma_s, ddsigma = b2[0], b2[1]
    _vf_step(vf_state, vf_a, vf_gain, q, dq_hat)
    _vf_step(vq_state, vq_a, vq_gain, q, dq_quad)
    for i in range(8):
        q_last[i] = q[i]
        q_fb[i] = q[i]
        dq_fb[i] = dq_hat[i]
        dq_quad_fb[i] = dq_quad[i]
    if smoothed:                              # attitude.ReferenceFilter.step on sigma = q[4:6]
        ww, w2 = sm_w * sm_w, 2.0 * sm_w
        for k in range(2):
            y, dy = sm_buf[0, k], sm_buf[1, k]
            sm_buf[2, k] = y
            sm_buf[3, k] = dy
            s = q[4 + k]
            sm_buf[0, k] = sm_coef[0] * y + sm_coef[1] * dy + sm_coef[4] * s
            sm_buf[1, k] = sm_coef[2] * y + sm_coef[3] * dy + sm_coef[5] * s
            sigma_s[k] = y
            q_fb[4 + k] = y
            dq_fb[4 + k] = dy
            dq_quad_fb[4 + k] = dy
            ddsigma[k] = ww * (s - y) - w2 * dy
    else:
        for k in range(2):
            sigma_s[k] = q[4 + k]
            ddsigma[k] = dds_in[k]
    if kinematics_evaluate(ks, q_fb, dq_quad_fb, L0, L1, L2, 2, singular_cos):
        for k in range(6):
            chi_e[k] = ks[_CHI + k]
        return EULER_SINGULAR
    Jv = ks[_JV:_JV + 48].reshape((6, 8))
    Qi = ks[_QEI:_QEI + 36].reshape((6, 6))
    for r in range(6):
        chi_e[r] = ks[_CHI + r]
        acc = 0.0
        for c in range(8):
            acc += Jv[r, c] * dq_fb[c]
        v6[r] = acc
    for r in range(6):
        acc = 0.0
        for c in range(6):
            acc += Qi[r, c] * v6[c]
        dchi_e[r] = acc
    # eq:xe_des (impedance.ImpedanceLaw.step)
    pi, two_pi = math.pi, 2.0 * math.pi
    for i in range(6):
        e = chi_r[i] - chi_e[i]
        if i >= 3:
            e = pi - (pi - e) % two_pi
        de = dchi_r[i] - dchi_e[i]
        law_buf[0, i] = e
        law_buf[1, i] = de
        a = S[i] * e + D[i] * de + ddchi_r[i] - F[i]
        law_buf[2, i] = a
        ddchi_des[i] = a
    # eq:qdd_des (impedance.TaskToJoint.solve)
    solve(Jv, ks[_DJV:_DJV + 48].reshape((6, 8)), ks[_QE:_QE + 36].reshape((6, 6)),
          ks[_DQE:_DQE + 36].reshape((6, 6)), ddchi_des, dchi_r, ddsigma, dq_quad_fb, decoupled, epsilon,
          J_used, rhs, x, out2)
    for k in range(6):
        if not math.isfinite(x[k]):
            return NOT_FINITE
    for k in range(6):
        ddzeta_des[k] = x[k]
    return OK
