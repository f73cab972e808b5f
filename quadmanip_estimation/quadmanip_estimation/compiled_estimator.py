"""The contact estimator's normal tick in one compiled call (numba): ``estimator.ContactEstimator.step``
with the state-variable filters (``regression_filter = "svf"``) after the first tick.

Why: ``ContactEstimator.step`` is the end-effector pose, the angle unwrapping, one SVF step (an
einsum), the regressor (``compiled.regressor_Y``), the FTRLS update (``compiled_ftrls.update``), the
lag-compensated output states and eq:SPRLS_thl, ~40 µs a tick of Python calls around ~10 µs of
compiled arithmetic (docs/performance.md). ``tick`` runs the same steps in the same order on the
estimator's own arrays and calls the same two kernels; the Python method keeps the bookkeeping (the
FTRLS counters and its swap of the information matrices, the tick count) and remains the path
without numba (``QUADMANIP_COMPILED=0``), for the first tick, for a non-finite input and for the
naive filter. The tests hold both paths equal to round-off
(quadmanip_estimation/test/test_compiled_estimator.py).

Rounding differences from the Python path: the end-effector pose comes from
``compiled.kinematics_evaluate`` (the expressions of ``Kinematics.end_effector``, held to them at
1e-15), and the SVF step and the compensated outputs are loops instead of einsum (the same products,
summed in the order of the state index).

Units: as ``estimator.ContactEstimator`` (m, rad, N, N m, s).
"""
from __future__ import annotations

import math

from quadmanip_model.compiled import _CHI, kinematics_evaluate, njit, regressor_Y

from .compiled_ftrls import update

#: ``tick``'s return value when no FTRLS update was due (warm-up); otherwise the FTRLS code
NO_UPDATE = -1


@njit(cache=True)
def tick(q, tgt, do_update, x, xn, dob_target, Mn, ks, L0, L1, L2, singular_cos, cm, u, Phi, Gam, wq, wv,
         reg_ch, reg_ws, reg_cols, Y, Yreg, Yfull, Yb, Fb, p_e, R_e, J, n_reg, input_effectiveness, tau_f,
         chi_hat, dchi_hat, stiffness, damping, F_e_hat, dt,
         h, R_inv, Pn, chol, Ye, r, g, xs, estimated, all_estimated, fixed_eta, eta_min, gamma_g, rate_mode,
         forgetting_period, floor, rate_scale, max_condition, out):
    """One tick from the finite measurement q (8,) and the regression target tgt (8,) (tau, or
    tau_dis_hat for ``dob_target``): chi_e(q) unwrapped into cm, the SVF bank state x (n, 28) advanced
    in place (xn scratch), tau_f, and with ``do_update`` the regressor into Y (its first n_reg columns
    through the view Yreg; the column n_reg = tau_f when ``input_effectiveness``) and the FTRLS
    update of h (the arguments of ``compiled_ftrls.update`` from h on); then chi_hat, dchi_hat and
    F_e_hat. Returns the FTRLS code (0 accepted, else its skip reason) or NO_UPDATE."""
    # measured pose, Euler angles unwrapped (ContactEstimator.step)
    kinematics_evaluate(ks, q, q, L0, L1, L2, 0, singular_cos)
    pi, two_pi = math.pi, 2.0 * math.pi
    for i in range(3):
        cm[i] = ks[_CHI + i]
    for i in range(3, 6):
        w = ks[_CHI + i]
        c = cm[i]
        cm[i] = c + ((w - c + pi) % two_pi - pi)
    for i in range(8):
        u[i] = q[i]
        u[8 + i] = tgt[i]
    for i in range(6):
        u[16 + i] = cm[i]
        u[22 + i] = cm[i]
    # StateVariableFilter.step: x <- Phi x + Gam u, per signal
    n = x.shape[0]
    m = x.shape[1]
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(n):
                acc += Phi[i, k, j] * x[k, j]
            xn[i, j] = acc + Gam[i, j] * u[j]
    for i in range(n):
        for j in range(m):
            x[i, j] = xn[i, j]
    for i in range(8):
        tau_f[i] = x[0, 8 + i]
        if dob_target:
            tau_f[i] += Mn[i] * x[2, i]
    code = NO_UPDATE
    if do_update:
        regressor_Y(reg_ch, reg_ws, x[0, 0:8], x[1, 0:8], x[2, 0:8], x[0, 16:22], x[1, 16:22], reg_cols, Yreg,
                    Yfull, Yb, Fb, p_e, R_e, J)
        if input_effectiveness:
            for i in range(8):
                Y[i, n_reg] = tau_f[i]
        code = update(Y, tau_f, h, R_inv, Pn, chol, Ye, r, g, xs, estimated, all_estimated, fixed_eta, eta_min,
                      gamma_g, rate_mode, forgetting_period, dt, floor, rate_scale, max_condition, out)
    # StateVariableFilter.compensated on the output block, + the dt/2 of the exact ZOH; eq:SPRLS_thl
    for j in range(6):
        a = 0.0
        b = 0.0
        for k in range(n):
            a += wq[k, 22 + j] * x[k, 22 + j]
            b += wv[k, 22 + j] * x[k, 22 + j]
        chi_hat[j] = a
        dchi_hat[j] = b
    for j in range(6):
        chi_hat[j] += (0.5 * dt) * dchi_hat[j]
        F_e_hat[j] = stiffness[j] * chi_hat[j] + damping[j] * dchi_hat[j]
    return code
