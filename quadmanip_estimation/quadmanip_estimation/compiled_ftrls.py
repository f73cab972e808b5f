"""One FTRLS update (eq:SPRLS_ey, eq:SPRLS_Rg, eq:SPRLS_R, eq:SPRLS_hd) in one compiled call (numba).

``ftrls.FTRLS.update`` is ~25 numpy and LAPACK calls on a (8, n) regressor and an (n, n) information
matrix, ~40 µs a tick, nearly all call overhead. ``update`` below does the same steps in the same
order, with its own Cholesky factorisation (the Cholesky-Banachiewicz recursion; LAPACK's dpotrf
computes the same factor, to round-off), and returns what ``FTRLS.update`` decides:
ACCEPTED or the reason it skips. The Python method keeps the bookkeeping (counters, the swap of the
information matrices) and remains the path without numba (``QUADMANIP_COMPILED=0``); the tests hold
both equal to round-off (quadmanip_estimation/test/test_compiled_ftrls.py).
"""
from __future__ import annotations

import math

import numpy as np

from quadmanip_model.compiled import njit

ACCEPTED = 0
SKIP_REASONS = {1: 'non-finite input', 2: 'non-finite residual', 3: 'non-finite information matrix',
                4: 'information matrix not positive definite', 5: 'information matrix ill-conditioned',
                6: 'non-finite parameter step'}


@njit(cache=True)
def _eta_adaptive(rn2, eta_min, gamma_g):
    """eq:SPRLS_Rg (ftrls.adaptive_forgetting_factor)."""
    x = gamma_g * rn2
    if not math.isfinite(x) or x > 2200.0:
        return eta_min
    n = int(math.floor(x + 0.5))
    return eta_min + (1.0 - eta_min) * math.ldexp(1.0, -n)


@njit(cache=True)
def update(Y, tau, h, R_inv, Pn, chol, Ye, r, g, x, estimated, all_estimated, fixed_eta, eta_min,
           gamma_g, rate_mode, forgetting_period, dt, floor, rate_scale, max_condition, out):
    """One step; on ACCEPTED: h updated in place, Pn = R^-1_{k+1}, chol its lower Cholesky factor,
    out = [eta, beta, ||tau~||^2]. Otherwise nothing but the scratch changes and the skip code is
    returned. ``fixed_eta`` NaN: adaptive (eq:SPRLS_Rg); ``rate_scale`` of size 0: none."""
    m = Y.shape[0]
    nh = Y.shape[1]
    ne = estimated.shape[0]
    s = 0.0
    for i in range(m):
        for j in range(nh):
            s += Y[i, j]
    for i in range(m):
        s += tau[i]
    if not math.isfinite(s):
        return 1
    # a priori residual tau~ = tau - Y h (eq:SPRLS_ey)
    rn2 = 0.0
    for i in range(m):
        acc = 0.0
        for j in range(nh):
            acc += Y[i, j] * h[j]
        r[i] = tau[i] - acc
        rn2 += r[i] * r[i]
    if not math.isfinite(rn2):
        return 2
    eta = fixed_eta if not math.isnan(fixed_eta) else _eta_adaptive(rn2, eta_min, gamma_g)
    if rate_mode:
        beta = eta
    else:
        beta = -math.log(eta) / forgetting_period if eta < 1.0 else 0.0
    bdt = beta * dt
    a = math.exp(-bdt)
    b = -math.expm1(-bdt) / beta if bdt > 1e-12 else dt
    # estimated-subset regressor
    for i in range(m):
        for k in range(ne):
            Ye[i, k] = Y[i, k] if all_estimated else Y[i, estimated[k]]
    # P_{k+1} = a P + (1 - a) eps I + b Ye^T Ye (eq:SPRLS_R integrated over dt)
    total = 0.0
    scaled = rate_scale.shape[0] > 0
    for k in range(ne):
        for l in range(k + 1):
            acc = 0.0
            for i in range(m):
                acc += Ye[i, k] * Ye[i, l]
            if scaled:
                ak = math.exp(-bdt * rate_scale[k])
                al = math.exp(-bdt * rate_scale[l])
                v = R_inv[k, l] * (math.sqrt(ak) * math.sqrt(al)) + acc * b
                if k == l and floor > 0.0:
                    v += (1.0 - ak) * floor
            else:
                v = R_inv[k, l] * a + acc * b
                if k == l and floor > 0.0 and a < 1.0:
                    v += (1.0 - a) * floor
            Pn[k, l] = v
            Pn[l, k] = v
            total += v if k == l else 2.0 * v
    if not math.isfinite(total):
        return 3
    # lower Cholesky factor
    for k in range(ne):
        for l in range(k + 1):
            acc = Pn[k, l]
            for j in range(l):
                acc -= chol[k, j] * chol[l, j]
            if k == l:
                if not acc > 0.0:
                    return 4
                chol[k, k] = math.sqrt(acc)
            else:
                chol[k, l] = acc / chol[l, l]
        for l in range(k + 1, ne):
            chol[k, l] = 0.0
    dmin = chol[0, 0]
    dmax = chol[0, 0]
    for k in range(1, ne):
        dmin = min(dmin, chol[k, k])
        dmax = max(dmax, chol[k, k])
    if not dmin > 0.0 or (dmax / dmin) ** 2 > max_condition:
        return 5
    # h_{k+1} = h + b P_{k+1}^-1 Ye^T tau~ (eq:SPRLS_hd with R_{k+1})
    for k in range(ne):
        acc = 0.0
        for i in range(m):
            acc += Ye[i, k] * r[i]
        g[k] = acc
    for k in range(ne):              # L y = g
        acc = g[k]
        for j in range(k):
            acc -= chol[k, j] * x[j]
        x[k] = acc / chol[k, k]
    for k in range(ne - 1, -1, -1):  # L^T x = y
        acc = x[k]
        for j in range(k + 1, ne):
            acc -= chol[j, k] * x[j]
        x[k] = acc / chol[k, k]
    sx = 0.0
    for k in range(ne):
        x[k] *= b
        sx += x[k]
    if not math.isfinite(sx):
        return 6
    for k in range(ne):
        if all_estimated:
            h[k] += x[k]
        else:
            h[estimated[k]] += x[k]
    out[0] = eta
    out[1] = beta
    out[2] = rn2
    return 0
