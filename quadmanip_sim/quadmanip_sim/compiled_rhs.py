"""The plant's RK4 tick in one compiled call (numba): eq:dyn_gen with the inputs of ``plant._Forces``.

``plant._Forces`` evaluates the right-hand side in Python: B u (eq:H, from the held body wrench),
rotor gyroscopics, wind (eq:Fwxy), contact (eq:Tl or the unilateral surface, through chi_e and
J_chi of eq:xedot) and then ``pin.aba``. Four of those per RK4 step cost ~130 µs a tick, nearly all
of it Python call overhead. ``rk4_tick`` does the same sums in the same order on the compiled
kernels of ``quadmanip_model.compiled`` (articulated-body algorithm and end-effector Jacobian read off
the same Pinocchio model). The tests hold it equal to the Python path to round-off
(quadmanip_sim/test/test_compiled_rhs.py); ``QUADMANIP_COMPILED=0`` selects the Python path.

The held inputs travel in one float64 vector (``pack`` writes it; layout ``P_*`` below), so a tick is
one call with no Python in between.
"""
from __future__ import annotations

import math

import numpy as np

from quadmanip_model.compiled import aba, frame_jacobian, njit
from quadmanip_model.environment import LinearContact, SurfaceContact

# layout of the packed input vector
P_WRENCH = 0          # [0:8] body wrench of the held input [F_B (N), M_B (N m), tau_m (N m)]
P_H = 8               # rotor angular momentum along z_b [kg m^2/s] (0: no gyroscopics)
P_WIND = 9            # 1.0: wind on
P_WIND_C = 10         # [10:14] f_wx1, f_wx2, f_wy1, f_wy2 [N/m^2] (eq:Fwxy)
P_CONTACT = 14        # 0 none, 1 linear (eq:Tl), 2 unilateral surface
P_STIFF = 15          # [15:21] S_c diagonal (linear)
P_DAMP = 21           # [21:27] D_c diagonal (linear)
P_POINT = 27          # [27:30] surface point [m]
P_NORMAL = 30         # [30:33] surface unit normal
P_K = 33              # surface stiffness [N/m]
P_D = 34              # surface damping [N s/m]
P_SCALE = 35          # inertia scale s_M
P_MODE = 36           # 0 'all' (tau / s_M through ABA), 1 'mass_matrix' (ABA(tau) / s_M)
P_SIZE = 37

CONTACT_NONE, CONTACT_LINEAR, CONTACT_SURFACE = 0, 1, 2
_SINGULAR_COS = 1e-9    # quadmanip_model.kinematics.EULER_SINGULAR_COS


def pack(forces, P: np.ndarray) -> np.ndarray:
    """Write the held inputs of a ``plant._Forces`` into ``P`` (P_SIZE,) and return it."""
    P[P_WRENCH:P_WRENCH + 8] = forces._wB
    P[P_H] = forces._h
    if forces.wind is None:
        P[P_WIND] = 0.0
    else:
        P[P_WIND] = 1.0
        P[P_WIND_C:P_WIND_C + 4] = forces._wind_coeff
    c = forces.contact
    if c is None:
        P[P_CONTACT] = CONTACT_NONE
    elif isinstance(c, LinearContact):
        P[P_CONTACT] = CONTACT_LINEAR
        P[P_STIFF:P_STIFF + 6] = c.stiffness
        P[P_DAMP:P_DAMP + 6] = c.damping
    elif isinstance(c, SurfaceContact):
        P[P_CONTACT] = CONTACT_SURFACE
        P[P_POINT:P_POINT + 3] = c.point
        P[P_NORMAL:P_NORMAL + 3] = c.normal
        P[P_K] = c.stiffness
        P[P_D] = c.damping
    else:
        raise TypeError(f'contact model {type(c).__name__}: not handled by the compiled tick')
    P[P_SCALE] = forces.inertia_scale
    if forces.inertia_mode == 'all':
        P[P_MODE] = 0.0
    elif forces.inertia_mode == 'mass_matrix':
        P[P_MODE] = 1.0
    else:
        raise ValueError(f'inertia_mode = {forces.inertia_mode!r}: allowed all, mass_matrix')
    return P


#: layout of the ground-truth record of ``truth_terms`` (the buffers of ``Plant.truth``): name, size
TRUTH_LAYOUT = (('ddq', 8), ('chi_e', 6), ('dchi_e', 6), ('F_e', 6), ('tau_l', 8), ('F_w', 3), ('tau_w', 8),
                ('tau_gyro', 8))
TRUTH_SIZE = sum(n for _, n in TRUTH_LAYOUT)
_T_DDQ, _T_CHI, _T_DCHI, _T_FE, _T_TAUL, _T_FW, _T_TAUW, _T_GYRO = 0, 8, 14, 20, 26, 34, 37, 45


@njit(cache=True)
def _rhs(ch, ws, P, x, out, counts, tau, ddq, p_e, R_e, Jv, Jc, chi, dchi, F):
    """out = dx/dt for x = [q; dq] (the sums of ``plant._Forces.external`` and ``accel``)."""
    _accel(ch, ws, P, x, counts, tau, ddq, p_e, R_e, Jv, Jc, chi, dchi, F, False, out)
    n = 8
    for j in range(n):
        out[j] = x[n + j]
        out[n + j] = ddq[j]


@njit(cache=True)
def truth_terms(ch, ws, P, x, rec):
    """The ground truth of ``Plant.truth`` at x = [q; dq] under the held inputs P, into rec
    (TRUTH_LAYOUT): ddq and the terms ``plant._Forces.external`` records (chi_e, dchi_e and, with a
    contact, F_e and tau_l; F_w, tau_w, tau_gyro)."""
    counts = np.zeros(2, dtype=np.int64)
    _accel(ch, ws, P, x, counts, np.empty(8), np.empty(8), np.empty(3), np.empty((3, 3)), np.empty((6, 8)),
           np.empty((6, 8)), np.empty(6), np.empty(6), np.empty(6), True, rec)


@njit(cache=True)
def _accel(ch, ws, P, x, counts, tau, ddq, p_e, R_e, Jv, Jc, chi, dchi, F, record, rec):
    """ddq of eq:dyn_gen at x = [q; dq] into ddq (tau: the generalized force on the right); with
    ``record`` also ddq and the individual terms into rec (TRUTH_LAYOUT)."""
    n = 8
    q = x[:n]
    dq = x[n:]
    fx, fy, fz = P[0], P[1], P[2]
    mx, my, mz = P[3], P[4], P[5]
    z, psi, th, ph = q[2], q[3], q[4], q[5]
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(th), math.sin(th)
    cph, sph = math.cos(ph), math.sin(ph)
    r00, r01, r02 = cps * cth, cps * sth * sph - sps * cph, cps * sth * cph + sps * sph
    r10, r11, r12 = sps * cth, sps * sth * sph + cps * cph, sps * sth * cph - cps * sph
    r20, r21, r22 = -sth, cth * sph, cth * cph
    Fx = r00 * fx + r01 * fy + r02 * fz
    Fy = r10 * fx + r11 * fy + r12 * fz
    Fz = r20 * fx + r21 * fy + r22 * fz
    Mx = r00 * mx + r01 * my + r02 * mz
    My = r10 * mx + r11 * my + r12 * mz
    Mz = r20 * mx + r21 * my + r22 * mz
    h = P[P_H]
    gx = gy = gz = 0.0
    if h != 0.0:
        dpsi, dth, dph = dq[3], dq[4], dq[5]
        wx = -sps * dth + cps * cth * dph
        wy = cps * dth + sps * cth * dph
        wz = dpsi - sth * dph
        zx, zy, zz = h * r02, h * r12, h * r22
        gx = -(wy * zz - wz * zy)
        gy = -(wz * zx - wx * zz)
        gz = -(wx * zy - wy * zx)
        Mx += gx
        My += gy
        Mz += gz
    Fwx = Fwy = 0.0
    if P[P_WIND] != 0.0:
        z2 = z * z
        Fwx = z2 * (P[P_WIND_C] * sth + P[P_WIND_C + 1] * cth)
        Fwy = z2 * (P[P_WIND_C + 2] * sph + P[P_WIND_C + 3] * cph)
        Fx += Fwx
        Fy += Fwy
    tau[0] = Fx
    tau[1] = Fy
    tau[2] = Fz
    tau[3] = Mz
    tau[4] = -sps * Mx + cps * My
    tau[5] = cps * cth * Mx + sps * cth * My - sth * Mz
    tau[6] = P[6]
    tau[7] = P[7]
    if record:
        for j in range(n):
            rec[_T_GYRO + j] = 0.0
            rec[_T_TAUW + j] = 0.0
            rec[_T_TAUL + j] = 0.0
        rec[_T_GYRO + 3] = gz
        rec[_T_GYRO + 4] = -sps * gx + cps * gy
        rec[_T_GYRO + 5] = cps * cth * gx + sps * cth * gy - sth * gz
        rec[_T_FW] = Fwx
        rec[_T_FW + 1] = Fwy
        rec[_T_FW + 2] = 0.0
        rec[_T_TAUW] = -Fwx
        rec[_T_TAUW + 1] = -Fwy
        for r in range(6):
            rec[_T_FE + r] = 0.0
    kind = int(P[P_CONTACT])
    if kind != CONTACT_NONE or record:
        frame_jacobian(ch, q, p_e, R_e, Jv, ws)
        # chi_e = [p_e, ZYX(R_e)] (eq:pe, eq:Re_cpct); zyx_from_rot
        hyp = math.hypot(R_e[0, 0], R_e[1, 0])
        the = math.atan2(-R_e[2, 0], hyp)
        if hyp < 1e-12:
            pse = math.atan2(-R_e[0, 1], R_e[1, 1])
            phe = 0.0
        else:
            pse = math.atan2(R_e[1, 0], R_e[0, 0])
            phe = math.atan2(R_e[2, 1], R_e[2, 2])
        chi[0], chi[1], chi[2] = p_e[0], p_e[1], p_e[2]
        chi[3], chi[4], chi[5] = pse, the, phe
        # J_chi = blkdiag(I3, T(Phi_e)^-1) J_v (eq:xedot)
        cpe, spe, cte, ste = math.cos(pse), math.sin(pse), math.cos(the), math.sin(the)
        if abs(cte) < _SINGULAR_COS:
            raise ValueError('ZYX Euler-rate map singular at the end-effector (cos theta_e = 0)')
        tt = ste / cte
        for j in range(n):
            Jc[0, j] = Jv[0, j]
            Jc[1, j] = Jv[1, j]
            Jc[2, j] = Jv[2, j]
            w0, w1, w2 = Jv[3, j], Jv[4, j], Jv[5, j]
            Jc[3, j] = cpe * tt * w0 + spe * tt * w1 + w2
            Jc[4, j] = -spe * w0 + cpe * w1
            Jc[5, j] = (cpe / cte) * w0 + (spe / cte) * w1
        for r in range(6):
            acc = 0.0
            for j in range(n):
                acc += Jc[r, j] * dq[j]
            dchi[r] = acc
        if record:
            for r in range(6):
                rec[_T_CHI + r] = chi[r]
                rec[_T_DCHI + r] = dchi[r]
    if kind != CONTACT_NONE:
        if kind == CONTACT_LINEAR:
            for r in range(6):
                F[r] = P[P_STIFF + r] * chi[r] + P[P_DAMP + r] * dchi[r]
        else:
            nx, ny, nz = P[P_NORMAL], P[P_NORMAL + 1], P[P_NORMAL + 2]
            delta = ((P[P_POINT] - chi[0]) * nx + (P[P_POINT + 1] - chi[1]) * ny
                     + (P[P_POINT + 2] - chi[2]) * nz)
            f = 0.0
            if delta > 0.0:
                rate = -(dchi[0] * nx + dchi[1] * ny + dchi[2] * nz)
                f = max(0.0, P[P_K] * delta + P[P_D] * rate)
            F[0], F[1], F[2] = -f * nx, -f * ny, -f * nz
            F[3] = F[4] = F[5] = 0.0
            counts[0] += 1
            if F[0] != 0.0 or F[1] != 0.0 or F[2] != 0.0:
                counts[1] += 1
        for j in range(n):      # tau_l = J_chi^T F_e
            acc = 0.0
            for r in range(6):
                acc += Jc[r, j] * F[r]
            tau[j] -= acc
            if record:
                rec[_T_TAUL + j] = acc
        if record:
            for r in range(6):
                rec[_T_FE + r] = F[r]
    s = P[P_SCALE]
    if s == 1.0:
        aba(ch, q, dq, tau, ddq, ws)
    elif P[P_MODE] == 0.0:
        for j in range(n):
            tau[j] /= s
        aba(ch, q, dq, tau, ddq, ws)
    else:
        aba(ch, q, dq, tau, ddq, ws)
        for j in range(n):
            ddq[j] /= s
    if record:
        for j in range(n):
            rec[_T_DDQ + j] = ddq[j]


@njit(cache=True)
def latch_input(u, gyro, lower, upper, scale, clip_low, clip_high, u_command, u_clipped, u_applied, PN,
                act_scale, kf, spin, Ir, wB, P):
    """``Actuators.apply`` then ``_Forces.set_input`` for a finite command u (6,): the clip counts,
    u_command, u_clipped = clip(u), u_applied = scale u_clipped; the body wrench wB = PN u_applied
    (also into P) and, with ``gyro``, the rotor momentum h = Ir sum_j spin_j Omega_j (eq:thrust:
    Omega_j = sqrt(max(F_j act_scale_j, 0) / KF_j); into P). Returns h."""
    for i in range(6):
        v = u[i]
        u_command[i] = v
        if v < lower[i]:
            clip_low[i] += 1
        if v > upper[i]:
            clip_high[i] += 1
        c = min(max(v, lower[i]), upper[i])
        u_clipped[i] = c
        u_applied[i] = c * scale[i]
    for r in range(8):
        acc = 0.0
        for c in range(6):
            acc += PN[r, c] * u_applied[c]
        wB[r] = acc
        P[P_WRENCH + r] = acc
    h = 0.0
    if gyro:
        acc = 0.0
        for j in range(4):
            acc += spin[j] * math.sqrt(max(u_applied[j] * act_scale[j], 0.0) / kf[j])
        h = Ir * acc
    P[P_H] = h
    return h


@njit(cache=True)
def rk4_tick(ch, ws, P, x, h, substeps, counts):
    """Advance x = [q; dq] (16,) in place by h [s] in ``substeps`` classic RK4 steps (the arithmetic
    of ``integrator.RK4.step``); ``counts`` [evaluations, evaluations in contact] of a surface contact
    are incremented."""
    m = x.shape[0]
    k1 = np.empty(m)
    k2 = np.empty(m)
    k3 = np.empty(m)
    k4 = np.empty(m)
    xs = np.empty(m)
    tau = np.empty(8)
    ddq = np.empty(8)
    p_e = np.empty(3)
    R_e = np.empty((3, 3))
    Jv = np.empty((6, 8))
    Jc = np.empty((6, 8))
    chi = np.empty(6)
    dchi = np.empty(6)
    F = np.empty(6)
    if substeps < 1:
        return
    hs = h / substeps
    for _ in range(substeps):
        _rhs(ch, ws, P, x, k1, counts, tau, ddq, p_e, R_e, Jv, Jc, chi, dchi, F)
        for i in range(m):
            xs[i] = k1[i] * (0.5 * hs) + x[i]
        _rhs(ch, ws, P, xs, k2, counts, tau, ddq, p_e, R_e, Jv, Jc, chi, dchi, F)
        for i in range(m):
            xs[i] = k2[i] * (0.5 * hs) + x[i]
        _rhs(ch, ws, P, xs, k3, counts, tau, ddq, p_e, R_e, Jv, Jc, chi, dchi, F)
        for i in range(m):
            xs[i] = k3[i] * hs + x[i]
        _rhs(ch, ws, P, xs, k4, counts, tau, ddq, p_e, R_e, Jv, Jc, chi, dchi, F)
        for i in range(m):
            x[i] += ((k2[i] + k3[i]) * 2.0 + k1[i] + k4[i]) * (hs / 6.0)

