"""eq:qdd_des in one compiled call (numba): ``impedance.TaskToJoint.solve`` with ``damped_solve``.

``TaskToJoint.solve`` is four matrix-vector products, a column gather, an SVD of J_zeta and the
(damped) solve, ~20 µs a tick in numpy and LAPACK calls. ``solve`` below does the same steps in the
same order, with one difference: the SVD is ``svd6``, a fixed-size one-sided (Hestenes) Jacobi SVD
written out here, not LAPACK's dgesdd.

Why: through numba, ``np.linalg.svd`` of the 6x6 J_zeta is dgesdd with its copies, workspace query
and allocations, ~7 µs of a solve that took ~7.5 µs; with ``svd6`` (one 27x6 scratch allocation,
~50 ns, and ~5 sweeps of plane rotations) the solve takes ~2.1 µs (measured in one run, 20000
random states, inside a compiled loop; 3.2-4.6 x faster in runs on a loaded machine). The solve is
unchanged otherwise: x = V diag(1/s) U^T rhs, or V diag(s/(s^2 + lambda^2)) U^T rhs below the
threshold, s descending, s_min = s[5].

Accuracy: one-sided Jacobi is backward stable as dgesdd is (singular values within a few eps s_max;
relatively accurate as well for column-graded matrices), so x and s_min agree with the LAPACK path
to round-off: over those 20000 states |dx| <= 1.3e-14 max(1, |x|) and |ds_min| <= 1.7e-15 (<= 1e-16
where s_min < 1e-3). Near an exact singularity with a small threshold (1e-3) x is conditioned by
1/lambda^2 and both paths are ~1e-10 from the exact damped solution; svd6 is no less accurate
there (exactly singular J_zeta: 1e-15). The numpy path (``impedance._svd``, dgesdd) stays for
``QUADMANIP_COMPILED=0``; the tests hold both equal to round-off and ``svd6`` against LAPACK
(quadmanip_control/test/test_compiled_qdd.py).
"""
from __future__ import annotations

import math

import numpy as np

from quadmanip_model.compiled import njit

_ZETA = (0, 1, 2, 3, 6, 7)      # quadmanip_model.kinematics.ZETA_IDX

#: svd6: a pair (i, j) is rotated while |a_i . a_j| > SVD_TOL ||a_i|| ||a_j|| (columns of the
#: working matrix); at most SVD_MAX_SWEEPS sweeps over the 15 pairs
SVD_TOL = 1e-15
SVD_MAX_SWEEPS = 30
#: svd6: a column that a rotation leaves with a norm below SVD_NEGLIGIBLE max|A| is set to zero (a
#: backward error far below round-off; its singular value comes out 0)
SVD_NEGLIGIBLE = 1e-30
#: rows of svd6's work array W (14, 6): the working matrix's columns, V's columns, the squared
#: column norms, a round's three rotations
SVD_WORK_ROWS = 14
#: the 15 pairs of a sweep in round-robin (tournament) order: five rounds of three disjoint pairs,
#: whose rotations are independent (the cyclic-by-rows order chains every pair to the one before)
_PAIR_I = (0, 1, 2, 0, 3, 1, 0, 2, 1, 0, 1, 4, 0, 2, 3)
_PAIR_J = (5, 4, 3, 4, 5, 2, 3, 4, 5, 2, 3, 5, 1, 5, 4)
# solve's one scratch array: svd6's work rows, then U (6, 6), V (6, 6), s, U^T rhs
_U = SVD_WORK_ROWS
_V = _U + 6
_S = _V + 6
_UB = _S + 1
_WS_ROWS = _UB + 1


@njit(cache=True)
def _orthogonal_unit(U, k, m):
    """U[:, k] = e_m minus its projection on U[:, :k] (orthonormal), twice (classical Gram-Schmidt
    with one reorthogonalisation); returns its squared norm."""
    for r in range(6):
        U[r, k] = 1.0 if r == m else 0.0
    for _ in range(2):
        for l in range(k):
            d = 0.0
            for r in range(6):
                d += U[r, l] * U[r, k]
            for r in range(6):
                U[r, k] -= d * U[r, l]
    nrm = 0.0
    for r in range(6):
        nrm += U[r, k] * U[r, k]
    return nrm


@njit(cache=True)
def svd6(A, U, s, V, W):
    """A (6, 6) = U diag(s) V^T by one-sided (Hestenes) Jacobi, in the caller's arrays: s (6,)
    descending >= 0, U and V (6, 6) orthogonal, W (>= SVD_WORK_ROWS, 6) scratch; A is not written.
    Returns the sweeps that rotated (< SVD_MAX_SWEEPS: converged; ~5 for J_zeta). A must be finite.

    Plane rotations from the right make the columns of A V mutually orthogonal (A^T A is never
    formed), until every pair has |a_i . a_j| <= SVD_TOL ||a_i|| ||a_j||; then s_k = ||a_k||,
    U[:, k] = a_k / s_k, sorted. Like LAPACK's dgesdd it is backward stable (each s_k within a few
    eps s_max); in addition, for A = B D with D diagonal and B well conditioned, every s_k has a
    small *relative* error (Demmel-Veselic 1992), which dgesdd does not give when the columns are
    not graded in decreasing order. The matrix is first scaled by a power of two (exact) so that
    max|A| is in [0.5, 1): the squared norms cannot overflow. Columns of norm zero (zero columns of
    A, exact rank deficiency, see SVD_NEGLIGIBLE) get s_k = 0 and a U column completed to an
    orthonormal basis by Gram-Schmidt on unit vectors."""
    if (A.shape[0] != 6 or A.shape[1] != 6 or U.shape[0] != 6 or U.shape[1] != 6 or V.shape[0] != 6
            or V.shape[1] != 6 or s.shape[0] != 6 or W.shape[0] < SVD_WORK_ROWS or W.shape[1] != 6):
        raise ValueError('svd6: A, U, V must be (6, 6), s (6,), W (>= SVD_WORK_ROWS, 6)')
    n = 6
    amax = 0.0
    for r in range(n):
        for c in range(n):
            a = abs(A[r, c])
            if a > amax:
                amax = a
    if amax == 0.0:
        for r in range(n):
            s[r] = 0.0
            for c in range(n):
                U[r, c] = 1.0 if r == c else 0.0
                V[r, c] = 1.0 if r == c else 0.0
        return 0
    ex = math.frexp(amax)[1]
    scale = math.ldexp(1.0, -ex)
    # W rows 0..5: columns of the working matrix A V, rows 6..11: columns of V (contiguous rows),
    # row 12: the squared column norms (recomputed from a pair's new columns after its rotation),
    # row 13: a round's rotations
    nn = 2 * n
    for c in range(n):
        acc = 0.0
        for r in range(n):
            a = A[r, c] * scale
            W[c, r] = a
            acc += a * a
            W[n + c, r] = 1.0 if r == c else 0.0
        W[nn, c] = acc
    tol2 = SVD_TOL * SVD_TOL
    negligible2 = SVD_NEGLIGIBLE * SVD_NEGLIGIBLE      # max|A| is in [0.5, 1) now
    sweeps = 0
    while sweeps < SVD_MAX_SWEEPS:
        rotated = False
        for rnd in range(5):
            # the rotations of the round's three disjoint pairs, all from the same W (three
            # independent dot -> sqrt -> sqrt -> div chains the CPU runs side by side) into row 13
            # as [cs, sn] (sn = 0: no rotation), then applied
            for q in range(3):
                i = _PAIR_I[3 * rnd + q]
                j = _PAIR_J[3 * rnd + q]
                gamma = ((W[i, 0] * W[j, 0] + W[i, 1] * W[j, 1]) + (W[i, 2] * W[j, 2] + W[i, 3] * W[j, 3])
                         + (W[i, 4] * W[j, 4] + W[i, 5] * W[j, 5]))
                alpha = W[nn, i]
                beta = W[nn, j]
                if gamma * gamma <= tol2 * alpha * beta:
                    W[nn + 1, 2 * q + 1] = 0.0      # orthogonal to SVD_TOL (also: a zero column)
                    continue
                # the angle that makes columns i and j orthogonal, tan(2 theta) = 2 gamma / (beta -
                # alpha), the smaller root: tan theta = sign(d) g2 / (|d| + hypot(d, g2)), so
                # cos = w / h, sin = sign(d) g2 / h with h = hypot(w, g2) (Rutishauser's formula with
                # one division fewer on the critical path)
                d = beta - alpha
                g2 = 2.0 * gamma
                if abs(d) < 1e-150 and abs(g2) < 1e-150:     # both tiny: the same factor on
                    d *= 1e300                                # both (the angle is unchanged), so
                    g2 *= 1e300                               # that the squares do not underflow
                w = abs(d) + math.sqrt(d * d + g2 * g2)
                h = math.sqrt(w * w + g2 * g2)
                W[nn + 1, 2 * q] = w / h
                W[nn + 1, 2 * q + 1] = g2 / h if d >= 0.0 else -g2 / h
            for q in range(3):
                sn = W[nn + 1, 2 * q + 1]
                if sn == 0.0:
                    continue
                rotated = True
                cs = W[nn + 1, 2 * q]
                i = _PAIR_I[3 * rnd + q]
                j = _PAIR_J[3 * rnd + q]
                alpha = 0.0
                beta = 0.0
                for r in range(n):
                    ai = W[i, r]
                    aj = W[j, r]
                    ai2 = cs * ai - sn * aj
                    aj2 = sn * ai + cs * aj
                    W[i, r] = ai2
                    W[j, r] = aj2
                    alpha += ai2 * ai2
                    beta += aj2 * aj2
                    vi = W[n + i, r]
                    vj = W[n + j, r]
                    W[n + i, r] = cs * vi - sn * vj
                    W[n + j, r] = sn * vi + cs * vj
                # a column that a rotation leaves below SVD_NEGLIGIBLE max|A| is made zero: with A
                # exactly rank deficient in floating point (zero rows, say) the round-off left in
                # such a column lies in range(A), cannot be made orthogonal to the others and only
                # shrinks by ~eps a sweep until its squares underflow (U then not orthogonal)
                if alpha < negligible2:
                    alpha = 0.0
                    for r in range(n):
                        W[i, r] = 0.0
                if beta < negligible2:
                    beta = 0.0
                    for r in range(n):
                        W[j, r] = 0.0
                W[nn, i] = alpha
                W[nn, j] = beta
        if not rotated:
            break
        sweeps += 1
    # the columns in descending order of norm (row 12 becomes the norms, then -2 once taken)
    for c in range(n):
        W[nn, c] = math.sqrt(W[nn, c])
    unscale = math.ldexp(1.0, ex)
    for k in range(n):
        best = 0
        bnorm = -1.0
        for c in range(n):
            if W[nn, c] > bnorm:
                best = c
                bnorm = W[nn, c]
        W[nn, best] = -2.0                      # taken
        s[k] = bnorm * unscale
        for r in range(n):
            V[r, k] = W[n + best, r]
        if bnorm > 0.0:
            inv = 1.0 / bnorm
            for r in range(n):
                U[r, k] = W[best, r] * inv
        else:                                   # zero column: a unit vector orthogonal to U[:, :k]
            bm = 0
            bres = -1.0
            for m in range(n):
                res = _orthogonal_unit(U, k, m)
                if res > bres:
                    bm = m
                    bres = res
            res = _orthogonal_unit(U, k, bm)
            inv = 1.0 / math.sqrt(res)
            for r in range(n):
                U[r, k] *= inv
    return sweeps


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
    ws = np.empty((_WS_ROWS, 6))         # the one allocation: SVD work rows, U, V, s, U^T rhs
    U = ws[_U:_U + 6]
    V = ws[_V:_V + 6]
    s = ws[_S]
    Ub = ws[_UB]
    svd6(J, U, s, V, ws)
    s_min = s[5]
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
            acc += V[c, k] * Ub[k]
        x[c] = acc
    out[1] = s_min
