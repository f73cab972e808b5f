"""The DOb stage's normal tick in one compiled call (numba): ``controller.DObStage.step``.

Why: ``DObStage.step`` is a dozen small cores (two DObs, eq:sigmad, the reference filter, eq:K_sig,
eq:ufinal, B(q) and the delivered tau), ~50 µs a tick of Python calls around ~1 µs of arithmetic
(docs/performance.md). ``tick`` below runs the same steps in the same order on the cores' own state
arrays (``DOb.buf``, ``ReferenceFilter.buf``, ...), so the Python objects stay the state and the
Python path (``QUADMANIP_COMPILED=0``, and every failsafe or fault tick) continues from where a
compiled tick left off. The tests hold both paths equal to round-off, tick by tick and over a closed
loop (quadmanip_control/test/test_compiled_dob.py).

The one numerical difference: eq:ufinal's 6x6 solve is an LU with partial pivoting written here
(LAPACK's unblocked dgetf2 order) instead of LAPACK's recursive dgetrf2 through scipy, and
tau = B sat(u) is a plain loop instead of BLAS dgemv. Both differ from the Python path by round-off
only (same pivots, same singularity test: an exactly zero pivot).

Units: as ``controller.DObStage`` (N, N m, rad, s).
"""
from __future__ import annotations

import math


from quadmanip_model.compiled import input_matrix, njit

_ZETA = (0, 1, 2, 3, 6, 7)      # quadmanip_model.kinematics.ZETA_IDX
_Z_DELIVERED = (2, 3, 6, 7)     # controller._Z_DELIVERED: rows of B u on zeta z, psi, theta1, theta2

#: bits of ``tick``'s return value (what the Python path counts)
THRUST_FLOOR = 1          # SigmaReference.thrust_floor_count
TILT_LIMIT = 2            # SigmaReference.tilt_limit_count
SINGULAR = 4              # Allocator.singular_count (B_6 exactly singular; u = NaN)
U_NOT_FINITE = 8          # the stage's fault 'u not finite ...' (u = u_safe)


@njit(cache=True)
def _observe(buf, coef, qs):
    """DOb.observe: velocity filter, low-pass from w_prev, tau_dis_hat (rows of dob.BUF_ROWS)."""
    for i in range(qs.shape[0]):
        q = qs[i]
        buf[4, i] = q                                        # q_last
        d = q - buf[1, i]                                    # backward difference
        buf[1, i] = q
        v = buf[0, i] * coef[0, i] + d * coef[1, i]         # v *= a; d *= gain; v += d
        buf[0, i] = v
        buf[5, i] = v                                        # dq_hat
        z = buf[2, i] * coef[2, i] + coef[3, i] * buf[3, i]  # z *= a; z += b w_prev
        buf[2, i] = z
        t = coef[5, i] * v                                   # M_n g dq_hat
        buf[8, i] = t
        buf[6, i] = z - t                                    # tau_dis_hat


@njit(cache=True)
def _command(buf, coef, dd):
    """DOb.command: tau = M_n dd + tau_dis_hat, w_prev = tau + M_n g dq_hat."""
    for i in range(dd.shape[0]):
        t = coef[4, i] * dd[i] + buf[6, i]
        buf[7, i] = t
        buf[3, i] = t + buf[8, i]


@njit(cache=True)
def tick(q, dd, PN, B, zbuf, zcoef, sbuf, scoef, rf_buf, rf_coef, rf_enabled, min_thrust, max_tilt,
         kp, kd, dds, sigma_r, alloc_u, clip_low, clip_high, saturated, u_min, u_max,
         u, u_safe, u_sat, tau, tau_cmd, tau_dis_hat, dq_hat, zt, lu, rhs):
    """One tick of ``DObStage.step`` with a finite measurement q (8,) (already sanitised) and a
    finite ddzeta_des dd (6,): B(q) into B, both DObs observed and commanded, eq:sigmad (thrust
    floor, tilt limit ``max_tilt`` > 0 or none), the reference filter (``rf_enabled``), eq:K_sig into
    dds, eq:ufinal into alloc_u (with the would-clip counts), u / u_safe, tau = B sat(u), the
    delivered tau told to the DObs, tau_cmd, tau_dis_hat and dq_hat in q order. ``lu`` (6, 6) and
    ``rhs`` (6,) are scratch. Returns the bits THRUST_FLOOR | TILT_LIMIT | SINGULAR | U_NOT_FINITE."""
    flags = 0
    input_matrix(PN, q[3], q[4], q[5], B)
    for k in range(6):                       # the zeta sample into q_last, which _observe reads
        zbuf[4, k] = q[_ZETA[k]]
    _observe(zbuf, zcoef, zbuf[4])
    _observe(sbuf, scoef, q[4:6])
    for k in range(6):
        dq_hat[_ZETA[k]] = zbuf[5, k]
    dq_hat[4] = sbuf[5, 0]
    dq_hat[5] = sbuf[5, 1]
    # eq:tau (zeta)
    _command(zbuf, zcoef, dd)
    tz = zbuf[7]
    # eq:sigmad (attitude.SigmaReference.step / sigma_reference)
    if tz[2] < min_thrust:
        flags |= THRUST_FLOOR
    thrust = max(tz[2], min_thrust)
    c, s = math.cos(q[3]), math.sin(q[3])
    sigma_r[0] = (c * tz[0] + s * tz[1]) / thrust
    sigma_r[1] = (s * tz[0] - c * tz[1]) / thrust
    if max_tilt > 0.0 and max(abs(sigma_r[0]), abs(sigma_r[1])) > max_tilt:
        flags |= TILT_LIMIT
        for k in range(2):
            sigma_r[k] = min(max(sigma_r[k], -max_tilt), max_tilt)
    # attitude.ReferenceFilter.step: rows y, dy, out, dout
    if rf_enabled:
        for k in range(2):
            y, dy = rf_buf[0, k], rf_buf[1, k]
            rf_buf[2, k] = y
            rf_buf[3, k] = dy
            x = sigma_r[k]
            rf_buf[0, k] = rf_coef[0] * y + rf_coef[1] * dy + rf_coef[4] * x
            rf_buf[1, k] = rf_coef[2] * y + rf_coef[3] * dy + rf_coef[5] * x
    else:
        rf_buf[2, 0] = sigma_r[0]
        rf_buf[2, 1] = sigma_r[1]
    # eq:K_sig (attitude.AttitudePD.step)
    for k in range(2):
        dds[k] = (rf_buf[2, k] - q[4 + k]) * kp[k] - kd[k] * sbuf[5, k]
    # eq:tau (sigma)
    _command(sbuf, scoef, dds)
    ts = sbuf[7]
    # eq:ufinal (allocation.Allocator.step): B_6 u = [tz(3), tz(4), ts(1), ts(2), tz(5), tz(6)]
    rhs[0] = tz[2]
    rhs[1] = tz[3]
    rhs[2] = ts[0]
    rhs[3] = ts[1]
    rhs[4] = tz[4]
    rhs[5] = tz[5]
    for r in range(6):
        for k in range(6):
            lu[r, k] = B[2 + r, k]
    singular = False
    for j in range(6):                       # LU with partial pivoting (dgetf2)
        p = j
        best = abs(lu[j, j])
        for r in range(j + 1, 6):
            a = abs(lu[r, j])
            if a > best:
                best = a
                p = r
        if lu[p, j] == 0.0:
            singular = True
            break
        if p != j:
            for k in range(6):
                tmp = lu[j, k]
                lu[j, k] = lu[p, k]
                lu[p, k] = tmp
            tmp = rhs[j]
            rhs[j] = rhs[p]
            rhs[p] = tmp
        inv = 1.0 / lu[j, j]
        for r in range(j + 1, 6):
            lu[r, j] *= inv
        for r in range(j + 1, 6):
            f = lu[r, j]
            for k in range(j + 1, 6):
                lu[r, k] -= f * lu[j, k]
    if singular:
        flags |= SINGULAR
        for k in range(6):
            alloc_u[k] = math.nan
            saturated[k] = False
    else:
        for r in range(6):                   # L y = P rhs (unit diagonal)
            acc = rhs[r]
            for k in range(r):
                acc -= lu[r, k] * rhs[k]
            rhs[r] = acc
        for r in range(5, -1, -1):           # U x = y
            acc = rhs[r]
            for k in range(r + 1, 6):
                acc -= lu[r, k] * rhs[k]
            rhs[r] = acc / lu[r, r]
        for k in range(6):
            alloc_u[k] = rhs[k]
            low = rhs[k] < u_min[k]
            high = rhs[k] > u_max[k]
            clip_low[k] += low
            clip_high[k] += high
            saturated[k] = low or high
    finite = not singular
    if finite:
        for k in range(6):
            if not math.isfinite(alloc_u[k]):
                finite = False
    if finite:
        for k in range(6):
            u[k] = alloc_u[k]
            u_safe[k] = alloc_u[k]
    else:
        flags |= U_NOT_FINITE
        for k in range(6):
            u[k] = u_safe[k]
    for k in range(6):
        tau_cmd[_ZETA[k]] = tz[k]
    tau_cmd[4] = ts[0]
    tau_cmd[5] = ts[1]
    # DObStage._apply: tau = B sat(u); the DObs are told what is delivered (anti-windup)
    for k in range(6):
        u_sat[k] = min(max(u[k], u_min[k]), u_max[k])
    for r in range(8):
        acc = 0.0
        for k in range(6):
            acc += B[r, k] * u_sat[k]
        tau[r] = acc
    for k in range(6):
        zt[k] = tz[k]
    for k in range(4):
        zt[2 + k] = tau[_Z_DELIVERED[k]]
    for k in range(6):                       # zeta_dob.override_command(zt)
        zbuf[7, k] = zt[k]
        zbuf[3, k] = zt[k] + zbuf[8, k]
    for k in range(2):                       # sigma_dob.override_command(tau[4:6])
        sbuf[7, k] = tau[4 + k]
        sbuf[3, k] = tau[4 + k] + sbuf[8, k]
    for k in range(6):
        tau_dis_hat[_ZETA[k]] = zbuf[6, k]
    tau_dis_hat[4] = sbuf[6, 0]
    tau_dis_hat[5] = sbuf[6, 1]
    return flags
