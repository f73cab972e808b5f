#!/usr/bin/env python3
"""Gain analysis of the control loops at hover (the evidence behind the [chosen] control gains).

Run (from the repository root)::

    PYTHONPATH=quadmanip_model:quadmanip_control /tmp/qv/bin/python quadmanip_control/analysis/gain_analysis.py

It prints Markdown tables (the ones copied into docs/deviations.md, "Control"):

A. plant numbers at hover: M_ii of the real model (Pinocchio), alpha = M_n/M_ii for the Table's and
   the chosen M_n, the eq:gi_gv bound on g;
B. eq:ch_eq: eigenvalues of the discrete DOb loop (1 ms, the code's filters) against the roots of
   s^2 + g_v s + alpha g g_v mapped by z = exp(s dt);
C. single-axis loops z, psi, theta1, theta2 (DOb + the Table's impedance gains mapped to the axis):
   poles, margins at the plant input, noise on the command (white 5e-3 on the measurement, the
   paper's "Simulation Environment"), step overshoot/settling;
D. the x channel through the attitude loop (paper-notes section 1, redone with the real M_ii,
   the pendulum stiffness of the hanging arm, discrete time and the code's filters);
E. the whole 8-DOF loop: the real model linearised exactly and the real controller code
   (``quadmanip_control.controller.Controller``) differentiated numerically -- the paper literally,
   and the chosen set with each of its structural choices undone in turn.

All models use dt = 1 ms, zero-order hold on the actuators, the velocity filter g_v/(s+g_v) after a
backward difference, and the ZOH low-pass of the DOb, exactly as the cores do.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
import warnings

import numpy as np

from quadmanip_model.dynamics import Dynamics
from quadmanip_model.params import Params

from quadmanip_control.controller import SIGMA_NAMES, ZETA_NAMES, Controller
from quadmanip_control.loop_analysis import (AxisGains, ClosedLoopLinearization, XChannelGains,
                                             attitude_model, axis_model, bandwidth_3db, ch_eq_poles,
                                             linearize, loop_margins, overshoot_and_settling,
                                             stationary_std, step_response, summarize, x_channel_model)

warnings.filterwarnings('ignore')
DT = 1e-3
NOISE = 5e-3
TABLE_MN_ZETA = np.array([0.02, 0.02, 2.0, 0.05, 0.01, 0.01])
TABLE_MN_SIGMA = np.array([0.05, 0.05])
TABLE_S = np.array([20.0, 20.0, 30.0, 50.0, 100.0, 500.0])
TABLE_D = np.array([15.0, 15.0, 25.0, 100.0, 100.0, 100.0])
# which task-space row drives each single axis at hover: z <- z_e, psi <- psi_e, theta1 <- phi_e,
# theta2 <- theta_e (J_zeta is the identity on these pairs at hover)
AXIS_TASK_ROW = {'z': 2, 'psi': 3, 'theta1': 5, 'theta2': 4}


def fmt(v, nd=2):
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return '-'
    if isinstance(v, float) and math.isinf(v):
        return 'inf' if v > 0 else '-inf'
    return f'{v:.{nd}f}'


def table(header, rows):
    out = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    out += ['| ' + ' | '.join(str(c) for c in r) + ' |' for r in rows]
    return '\n'.join(out)


def plant_numbers(params):
    dyn = Dynamics(params.robot)
    q0 = np.zeros(8)
    q0[2] = 1.0
    M = np.diag(dyn.mass_matrix(q0))
    eps = 1e-6
    kg = []
    for i in (4, 5):
        e = np.zeros(8)
        e[i] = eps
        kg.append((dyn.gravity(q0 + e)[i] - dyn.gravity(q0 - e)[i]) / (2 * eps))
    return dyn, q0, M, np.array(kg)


# --------------------------------------------------------------------------------------------
def section_a(params, M):
    c = params.control
    gv = c.dob.velocity_filter_bandwidth
    names = list(ZETA_NAMES) + list(SIGMA_NAMES)
    Mi = np.r_[M[[0, 1, 2, 3, 6, 7]], M[[4, 5]]]
    Mn_t = np.r_[TABLE_MN_ZETA, TABLE_MN_SIGMA]
    Mn_c = np.r_[c.dob.zeta_nominal_inertia, c.dob.sigma_nominal_inertia]
    g_c = np.r_[c.dob.zeta_bandwidth, c.dob.sigma_bandwidth]
    rows = []
    for i, n in enumerate(names):
        at, ac = Mn_t[i] / Mi[i], Mn_c[i] / Mi[i]
        rows.append([n, f'{Mi[i]:.4g}', f'{Mn_t[i]:.4g}', fmt(at, 3), f'{0.5 * gv / at:.4g}',
                     f'{Mn_c[i]:.4g}', fmt(ac, 3), fmt(g_c[i], 1), fmt(ac * g_c[i] / gv, 3)])
    return table(['axis', 'M_ii (hover)', 'M_n Table', 'alpha Table', 'eq:gi_gv g max (Table)',
                  'M_n chosen', 'alpha chosen', 'g chosen', 'alpha g / g_v (<= 0.5)'], rows)


def section_b(params, M):
    c = params.control
    gv = c.dob.velocity_filter_bandwidth
    names = list(ZETA_NAMES) + list(SIGMA_NAMES)
    Mi = np.r_[M[[0, 1, 2, 3, 6, 7]], M[[4, 5]]]
    Mn = np.r_[c.dob.zeta_nominal_inertia, c.dob.sigma_nominal_inertia]
    gs = np.r_[c.dob.zeta_bandwidth, c.dob.sigma_bandwidth]
    rows = []
    cases = [(n, Mi[i], Mn[i], gs[i]) for i, n in enumerate(names)]
    cases += [('z (Table M_n, g at bound)', Mi[2], 2.0, 0.5 * gv * Mi[2] / 2.0)]
    for n, m, mn, g in cases:
        t, nx, nw = axis_model(AxisGains(m, mn, g, gv, 0.0, 0.0, DT))
        A, *_ = linearize(t, nx, nw)
        z = np.linalg.eigvals(A)
        z = z[np.abs(z) > 1e-9]
        z = z[np.abs(z - 1.0) > 1e-9]                  # the free position/velocity integrators
        zc = np.exp(ch_eq_poles(mn / m, g, gv) * DT)
        err = max(min(abs(zz - zc_i) for zz in z) / abs(1 - zc_i) for zc_i in zc)
        sc = ch_eq_poles(mn / m, g, gv)
        zeta = -sc[0].real / abs(sc[0]) if abs(sc[0].imag) > 0 else 1.0
        rows.append([n, fmt(mn / m * g, 2), ' '.join(f'{x.real:.1f}{x.imag:+.1f}j' for x in sc), fmt(zeta, 3),
                     ' '.join(f'{np.log(x).real / DT:.1f}{np.log(x).imag / DT:+.1f}j' for x in z[:2]),
                     f'{100 * err:.1f} %'])
    return table(['axis', 'alpha g', 'eq:ch_eq roots [1/s]', 'zeta', 'discrete loop (ln z / dt)',
                  'max |z - z_ch| / |1 - z_ch|'], rows)


def axis_eval(p: AxisGains):
    t, nx, nw = axis_model(p)
    A, B, C, D = linearize(t, nx, nw)
    s = summarize(A, DT)
    if s.rho >= 1:
        return s, None, None, None, None
    to, _, _ = axis_model(p, True)
    Ao, Bo, Co, Do = linearize(to, nx, nw)
    m = loop_margins(Ao, Bo[:, 3], Co[0], Do[0, 3], DT, 1500)
    sd = stationary_std(A, B, C, D, [NOISE, 0, 0, 0])
    y = step_response(t, nx, nw, 2, 10000)[:, 1]
    ov, ts = overshoot_and_settling(y, 1.0, DT)
    return s, m, sd, ov, ts


def section_c(params, M):
    c = params.control
    gv = c.dob.velocity_filter_bandwidth
    Mz = dict(zip(ZETA_NAMES, M[[0, 1, 2, 3, 6, 7]]))
    chosen_Mn = dict(zip(ZETA_NAMES, c.dob.zeta_nominal_inertia))
    chosen_g = dict(zip(ZETA_NAMES, c.dob.zeta_bandwidth))
    table_Mn = dict(zip(ZETA_NAMES, TABLE_MN_ZETA))
    rows = []
    for ax in ('z', 'psi', 'theta1', 'theta2'):
        k = AXIS_TASK_ROW[ax]
        m = Mz[ax]
        gmax_t = 0.5 * gv * m / table_Mn[ax]
        cases = [('Table M_n, g = bound/4', table_Mn[ax], 0.25 * gmax_t),
                 ('Table M_n, g = bound', table_Mn[ax], gmax_t),
                 ('M_n = M_ii, g = 10', m, 10.0),
                 ('chosen', chosen_Mn[ax], chosen_g[ax])]
        for lab, mn, g in cases:
            s, mg, sd, ov, ts = axis_eval(AxisGains(m, mn, g, gv, TABLE_S[k], TABLE_D[k], DT))
            if mg is None:
                rows.append([ax, lab, fmt(mn / m, 3), fmt(g, 2), f'UNSTABLE (max Re s = {s.max_re:+.1f})',
                             '-', '-', '-', '-', '-'])
                continue
            rows.append([ax, lab, fmt(mn / m, 3), fmt(g, 2), f'{s.min_zeta:.2f} @ {s.zeta_pole_wn:.0f}',
                         f'{mg.gain_margin_db:.1f}', f'{mg.phase_margin_deg:.1f} @ {mg.crossover:.0f}',
                         f'{1e3 * mg.delay_margin:.1f}', f'{sd[0]:.3g}', f'{100 * ov:.0f} % / {ts:.1f} s'])
    return table(['axis', 'case', 'alpha', 'g [rad/s]', 'min zeta @ |s|', 'GM [dB]', 'PM [deg] @ w_c',
                  'delay margin [ms]', 'std tau (noise) [N, N m]', 'overshoot / 5 % settling (unit step)'], rows)


def x_eval(p: XChannelGains):
    t, nx, nw = x_channel_model(p)
    A, B, C, D = linearize(t, nx, nw)
    s = summarize(A, DT)
    if s.rho >= 1:
        return s, None
    tp, _, _ = x_channel_model(p, 'plant')
    Ap, Bp, Cp, Dp = linearize(tp, nx, nw)
    mp = loop_margins(Ap, Bp[:, 4], Cp[0], Dp[0, 4], DT, 1200)
    ta, _, _ = x_channel_model(p, 'attitude')
    Aa, Ba, Ca, Da = linearize(ta, nx, nw)
    ma = loop_margins(Aa, Ba[:, 4], Ca[3], Da[3, 4], DT, 1200)
    sd = stationary_std(A, B, C, D, [NOISE, NOISE, 0, 0, 0])
    bw_x = bandwidth_3db(A, B[:, 3], C[1], D[1, 3], DT)
    return s, dict(mp=mp, ma=ma, sd=sd, bw_x=bw_x)


def attitude_bandwidth(Mth, Mn_th, g_th, kp, kd, kg, gv):
    t, nx, nw = attitude_model(Mth, Mn_th, g_th, kp, kd, kg, gv, DT)
    A, B, C, D = linearize(t, nx, nw)
    if summarize(A, DT).rho >= 1:
        return float('nan')
    return bandwidth_3db(A, B[:, 2], C[1], D[1, 2], DT)


def section_d(params, M, kg):
    c = params.control
    gv = c.dob.velocity_filter_bandwidth
    m, Mth = M[0], M[4]
    thrust = m * params.robot.gravity
    kp_c, kd_c = float(c.attitude.kp[0]), float(c.attitude.kd[0])
    ch = dict(Mn_x=float(c.dob.zeta_nominal_inertia[0]), g_x=float(c.dob.zeta_bandwidth[0]),
              Mn_th=float(c.dob.sigma_nominal_inertia[0]), g_th=float(c.dob.sigma_bandwidth[0]))
    from quadmanip_control.controller import ControllerConfig
    wr = ControllerConfig.from_params(params).reference_bandwidth
    gth_t = 0.5 * 0.5 * gv * Mth / TABLE_MN_SIGMA[0]   # half the eq:gi_gv bound
    cases = []
    for gx in (200.0, 800.0, 1500.0, 3000.0):
        cases.append((f'Kp = Kd = 20 (literal), Table M_n, g_x = {gx:.0f}',
                      dict(Mn_x=0.02, g_x=gx, Mn_th=0.05, g_th=gth_t, Kp=20.0, Kd=20.0, wr=0.0)))
    for gx in (800.0, 3000.0):
        cases.append((f'Kp/Kd = 20 (Kp 800, Kd 40), Table M_n, g_x = {gx:.0f}',
                      dict(Mn_x=0.02, g_x=gx, Mn_th=0.05, g_th=gth_t, Kp=800.0, Kd=40.0, wr=0.0)))
    cases.append(('Kp/Kd = 20, chosen M_n and g, no prefilter', dict(ch, Kp=kp_c, Kd=kd_c, wr=0.0)))
    cases.append(('chosen (Kp 800, Kd 40, prefilter %.0f rad/s)' % wr, dict(ch, Kp=kp_c, Kd=kd_c, wr=wr)))
    rows = []
    for lab, d in cases:
        p = XChannelGains(m, d['Mn_x'], d['g_x'], Mth, d['Mn_th'], d['g_th'], d['Kp'], d['Kd'],
                          TABLE_S[0], TABLE_D[0], thrust, kg[0], gv, DT, d['wr'])
        s, r = x_eval(p)
        bw_att = attitude_bandwidth(Mth, d['Mn_th'], d['g_th'], d['Kp'], d['Kd'], kg[0], gv)
        if r is None:
            rows.append([lab, f'UNSTABLE (max Re s = {s.max_re:+.2f})', '-', '-', '-', '-', fmt(bw_att, 1), '-'])
            continue
        rows.append([lab, f'{s.min_zeta:.2f} @ {s.zeta_pole_wn:.0f}',
                     f"{r['mp'].gain_margin_db:.1f} / {r['mp'].phase_margin_deg:.1f}",
                     f"{r['ma'].gain_margin_db:.1f} / {r['ma'].phase_margin_deg:.1f} @ {r['ma'].crossover:.1f}",
                     f"{r['sd'][0]:.3g}", f"{r['sd'][3]:.3g}", fmt(bw_att, 1), fmt(r['bw_x'], 2)])
    return table(['case', 'min zeta @ |s|', 'pitch-torque GM [dB] / PM [deg]',
                  'tilt-reference GM [dB] / PM [deg] @ w_c', 'std tau_theta [N m]', 'std theta_r used [rad]',
                  'attitude bw [rad/s]', 'x bw [rad/s]'], rows)


# --------------------------------------------------------------------------------------------
def mimo_sets(params, M):
    c = params.control
    gv = c.dob.velocity_filter_bandwidth
    Mz = M[[0, 1, 2, 3, 6, 7]]
    Ms = M[[4, 5]]
    half_bound_z = 0.25 * gv * Mz / TABLE_MN_ZETA
    half_bound_s = 0.25 * gv * Ms / TABLE_MN_SIGMA
    paper = dict(Mn_zeta=TABLE_MN_ZETA, g_zeta=half_bound_z, Mn_sigma=TABLE_MN_SIGMA, g_sigma=half_bound_s,
                 kp=[20.0, 20.0], kd=[20.0, 20.0], reference_bandwidth=0.0, sigma_mode='measured',
                 inversion='full', quadratic_velocity_bandwidth=gv)
    paper_ratio = dict(paper, kp=[800.0, 800.0], kd=[40.0, 40.0])
    return [
        ('paper literally: Table M_n, g = half the eq:gi_gv bound, Kp = Kd = 20, full eq:qdd_des', paper),
        ('same with Kp/Kd = 20 read as ratio (Kp 800, Kd 40)', paper_ratio),
        ('chosen, but full J_zeta inverse in eq:qdd_des', dict(inversion='full')),
        ('chosen, but measured sigma in eq:xedot/eq:qdd_des', dict(sigma_mode='measured')),
        ('chosen, but no sigma_r prefilter', dict(reference_bandwidth=0.0)),
        ('chosen, but one rate filter for dJ dq (g_v)', dict(quadratic_velocity_bandwidth=gv)),
        ('chosen', {}),
    ]


def section_e(params, q0, M, with_margins=True):
    rows = []
    for lab, ov in mimo_sets(params, M):
        ctrl = Controller(params, check_bandwidths=False, **ov)
        L = ClosedLoopLinearization(ctrl, q0)
        s = L.summary()
        if s.rho >= 1:
            mode = L.unstable_modes(1)[0]
            rows.append([lab, f'UNSTABLE: s = {mode[0].real:+.1f}{mode[0].imag:+.1f}j ({", ".join(mode[1])})',
                         '-', '-', '-', '-'])
            continue
        std = L.noise_std(NOISE)
        if with_margins:
            mg = L.input_margins(800)
            rot = mg[:4]
            gm_r = min(m.gain_margin_db for m in rot)
            pm_r = min(m.phase_margin_deg for m in rot)
            dm_r = min(m.delay_margin for m in rot) * 1e3
            srv = mg[4:]
            gm_s = min(m.gain_margin_db for m in srv)
            pm_s = min(m.phase_margin_deg for m in srv)
            dm_s = min(m.delay_margin for m in srv) * 1e3
            mtxt_r = f'{gm_r:.1f} / {pm_r:.1f} / {dm_r:.0f}'
            mtxt_s = f'{gm_s:.1f} / {pm_s:.1f} / {dm_s:.1f}'
        else:
            mtxt_r = mtxt_s = '-'
        rows.append([lab, f'stable, min zeta {s.min_zeta:.2f} @ {s.zeta_pole_wn:.0f} rad/s, slowest {s.slowest:.2f} 1/s',
                     mtxt_r, mtxt_s, f'{std[:4].max():.2f}', f'{std[4]:.3f} / {std[5]:.3f}'])
    return table(['8-DOF loop at hover', 'closed-loop poles', 'rotors GM [dB] / PM [deg] / DM [ms] (worst)',
                  'servos GM / PM / DM (worst)', 'std rotor thrust [N] (worst)', 'std servo torque [N m]'], rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--params', default=None, help='parameter file (default: the package file)')
    ap.add_argument('--no-margins', action='store_true', help='skip the (slow) 8-DOF margins')
    args = ap.parse_args(argv)
    params = Params.load(args.params)
    dyn, q0, M, kg = plant_numbers(params)
    t0 = time.time()
    print('## A. Plant numbers at hover and eq:gi_gv\n')
    print(section_a(params, M))
    print(f'\nPendulum stiffness of the hanging arm dG/dtheta, dG/dphi = {kg[0]:.3f}, {kg[1]:.3f} N m/rad.\n')
    print('## B. eq:ch_eq against the discrete DOb loop (S = D = 0)\n')
    print(section_b(params, M))
    print('\n## C. Single axes with the Table impedance gains (noise: white 5e-3 on the measurement)\n')
    print(section_c(params, M))
    print('\n## D. x channel through the attitude loop (S = 20, D = 15)\n')
    print(section_d(params, M, kg))
    print('\n## E. Whole 8-DOF loop: real model + real controller code, linearised at hover\n')
    print(section_e(params, q0, M, not args.no_margins))
    print(f'\n(analysis time {time.time() - t0:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
