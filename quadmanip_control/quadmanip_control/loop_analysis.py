"""Discrete-time linear analysis of the control loops at hover (numpy/scipy, no rclpy).

The models below replay, sample for sample, the discrete algorithms of :mod:`.dob` (velocity
filter + ZOH low-pass DOb in velocity form), :mod:`.attitude` (eq:sigmad, eq:K_sig) and the PD part
of :mod:`.impedance` (eq:xe_des) around a plant discretised exactly (zero-order hold on the
actuator, as the simulator applies it). They are used by ``analysis/gain_analysis.py`` to choose the
gains and by the tests (``test_loop_analysis.py`` checks that a model reproduces the DOb class).

A model is a function ``tick(x, w) -> (x_next, y)`` that is linear in the state ``x`` and the
inputs ``w``; :func:`linearize` turns it into ``(A, B, C, D)`` by probing with unit vectors.
Everything is about the hover equilibrium (deviations from it), SI units, dt = 1 ms.

Inputs ``w`` of every model: ``[n (measurement noise of each measured coordinate) ..., d (generalized
disturbance force on the plant), r (position reference), v (loop-break injection)]``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple

import numpy as np
import scipy.linalg as sla

Tick = Callable[[np.ndarray, np.ndarray], Tuple[np.ndarray, np.ndarray]]

#: |z| below which a discrete pole is a pure delay (deadbeat state) and not reported.
DEADBEAT_Z = 1e-9


def linearize(tick: Tick, nx: int, nw: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of a linear ``tick``: x' = A x + B w, y = C x + D w."""
    x0 = np.zeros(nx)
    w0 = np.zeros(nw)
    _, y0 = tick(x0, w0)
    ny = len(y0)
    A = np.zeros((nx, nx))
    C = np.zeros((ny, nx))
    B = np.zeros((nx, nw))
    D = np.zeros((ny, nw))
    for i in range(nx):
        e = np.zeros(nx)
        e[i] = 1.0
        A[:, i], C[:, i] = tick(e, w0)
    for j in range(nw):
        e = np.zeros(nw)
        e[j] = 1.0
        B[:, j], D[:, j] = tick(x0, e)
    return A, B, C, D


def s_poles(A: np.ndarray, dt: float) -> np.ndarray:
    """Continuous-equivalent poles s = ln(z) / dt of the non-deadbeat eigenvalues z of A."""
    z = np.linalg.eigvals(A)
    z = z[np.abs(z) > DEADBEAT_Z]
    return np.log(z.astype(complex)) / dt


@dataclass
class PoleSummary:
    """Closed-loop pole figures of one discrete loop.

    Attributes:
        rho: spectral radius max |z| (< 1: stable).
        max_re: largest real part of the continuous-equivalent poles [1/s] (< 0: stable).
        min_zeta: smallest damping ratio -Re(s)/|s| among the oscillatory poles (1 if none).
        zeta_pole_wn: |s| [rad/s] of the pole with that damping.
        slowest: smallest -Re(s) among the poles (the settling-time pole) [1/s].
        poles: all continuous-equivalent poles (sorted by |s|).
    """

    rho: float
    max_re: float
    min_zeta: float
    zeta_pole_wn: float
    slowest: float
    poles: np.ndarray

    @property
    def stable(self) -> bool:
        return self.rho < 1.0


def summarize(A: np.ndarray, dt: float, ignore_integrators: bool = True) -> PoleSummary:
    """PoleSummary of A. With ``ignore_integrators``, poles at z = 1 (|s| < 1e-6, the free position
    of a loop that feeds back velocity only) are left out of ``slowest``."""
    z = np.linalg.eigvals(A)
    rho = float(np.max(np.abs(z)))
    s = s_poles(A, dt)
    s = s[np.argsort(np.abs(s))]
    osc = [c for c in s if abs(c.imag) > 1e-6 and abs(abs(c.imag) - np.pi / dt) > 1e-6]
    if osc:
        zs = np.array([-c.real / abs(c) for c in osc])
        i = int(np.argmin(zs))
        min_zeta, wn = float(zs[i]), float(abs(osc[i]))
    else:
        min_zeta, wn = 1.0, 0.0
    ss = [c for c in s if not (ignore_integrators and abs(c) < 1e-6)]
    slowest = float(min(-c.real for c in ss)) if ss else float('inf')
    return PoleSummary(rho, float(np.max(s.real)) if len(s) else -np.inf, min_zeta, wn, slowest, s)


@dataclass
class Margins:
    """Classical margins of a loop broken at one point (return ratio L = -G).

    Attributes:
        gain_margin_db: smallest upward gain factor (dB) that destabilises (inf if none).
        gain_margin_low_db: largest downward factor (dB, negative) that destabilises (-inf if none).
        phase_margin_deg: at the lowest gain crossover |L| = 1 [deg] (inf if no crossover).
        crossover: that crossover frequency [rad/s].
        delay_margin: phase margin / crossover [s].
    """

    gain_margin_db: float
    gain_margin_low_db: float
    phase_margin_deg: float
    crossover: float
    delay_margin: float


def loop_margins(A: np.ndarray, b: np.ndarray, c: np.ndarray, d: float, dt: float,
                 n_freq: int = 4000) -> Margins:
    """Margins of the discrete loop with G(z) = c (zI - A)^-1 b + d from the break-point injection
    to the signal that the controller would apply there; L = -G (negative-feedback convention).

    The frequency grid is logarithmic from 0.01 rad/s to just below Nyquist (pi / dt)."""
    w = np.logspace(-2, np.log10(0.999 * np.pi / dt), n_freq)
    z = np.exp(1j * w * dt)
    n = A.shape[0]
    L = np.empty(n_freq, dtype=complex)
    eye = np.eye(n)
    for k, zk in enumerate(z):
        L[k] = -(c @ np.linalg.solve(zk * eye - A, b) + d)
    mag = np.abs(L)
    ph = np.unwrap(np.angle(L))
    # gain crossover(s): |L| passes 1
    pm, wc = np.inf, np.nan
    idx = np.where(np.diff(np.sign(mag - 1.0)) != 0)[0]
    pms = []
    for i in idx:
        t = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        wi = w[i] + t * (w[i + 1] - w[i])
        phi = ph[i] + t * (ph[i + 1] - ph[i])
        m = np.degrees(np.angle(np.exp(1j * phi))) + 180.0  # distance from -180 deg
        m = (m + 180.0) % 360.0 - 180.0
        pms.append((m, wi))
    if pms:
        pm, wc = min(pms, key=lambda p: p[0])
    # phase crossovers: angle(L) = -180 (mod 360) -> L real negative
    gm_up, gm_low = np.inf, -np.inf
    re_neg = np.where((np.diff(np.sign(L.imag)) != 0))[0]
    for i in re_neg:
        t = -L.imag[i] / (L.imag[i + 1] - L.imag[i])
        Lr = L.real[i] + t * (L.real[i + 1] - L.real[i])
        if Lr < 0:
            gdb = -20.0 * np.log10(abs(Lr))
            if gdb > 0:
                gm_up = min(gm_up, gdb)
            else:
                gm_low = max(gm_low, gdb)
    delay = np.radians(pm) / wc if np.isfinite(pm) and wc > 0 else np.inf
    return Margins(float(gm_up), float(gm_low), float(pm), float(wc), float(delay))


def stationary_std(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray,
                   w_std: Sequence[float]) -> np.ndarray:
    """Stationary standard deviation of each output y = C x + D w for white inputs w of the given
    standard deviations (discrete Lyapunov equation). inf if A is unstable."""
    if np.max(np.abs(np.linalg.eigvals(A))) >= 1.0:
        return np.full(C.shape[0], np.inf)
    W = np.diag(np.asarray(w_std, dtype=float) ** 2)
    P = sla.solve_discrete_lyapunov(A, B @ W @ B.T)
    Y = C @ P @ C.T + D @ W @ D.T
    return np.sqrt(np.maximum(np.diag(Y), 0.0))


# ----------------------------------------------------------------------------------------------
# Building blocks, exactly as the cores compute them
# ----------------------------------------------------------------------------------------------

def lowpass_pole(bandwidth: float, dt: float) -> float:
    """a = exp(-g dt): pole of the ZOH-equivalent of g / (s + g) (:class:`.dob.LowPass`)."""
    return float(np.exp(-bandwidth * dt))


def zoh_double_integrator(mass: float, dt: float) -> Tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of mass * qdd = f: state [q, dq], input f."""
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([0.5 * dt * dt / mass, dt / mass])
    return A, B


@dataclass
class AxisGains:
    """One DOb axis with a PD outer loop (eq:ch_eq when S = D = 0).

    M: true inertia M_ii; Mn: nominal M_n_ii; g: DOb bandwidth; gv: velocity-filter bandwidth;
    S, D: outer-loop stiffness/damping per unit inertia (eq:xe_des mapped to the axis)."""

    M: float
    Mn: float
    g: float
    gv: float
    S: float
    D: float
    dt: float = 1e-3


def axis_model(p: AxisGains, break_loop: bool = False) -> Tuple[Tick, int, int]:
    """Single DOb axis on M qdd = tau - d, with the outer law a_des = S (r - q) - D dq_hat.

    State: [q, dq, q_prev, dq_hat, z (LPF state), w_prev (LPF input of the last tick)].
    Inputs: [n (measurement noise), d (disturbance force), r (reference), v (break injection)].
    Outputs: [tau (computed), q, tau_dis_hat, a_des].
    With ``break_loop`` the plant is driven by v instead of the computed tau (loop broken at the
    plant input), so that G = d tau / d v gives the return ratio L = -G.
    """
    av = lowpass_pole(p.gv, p.dt)
    a = lowpass_pole(p.g, p.dt)
    Ap, Bp = zoh_double_integrator(p.M, p.dt)
    Mn, g, dt = p.Mn, p.g, p.dt

    def tick(x: np.ndarray, w: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        q, v, q_prev, dqh, z, w_prev = x
        n, dist, r, inj = w
        y = q + n
        dqh_new = av * dqh + (1.0 - av) * (y - q_prev) / dt
        a_des = p.S * (r - y) - p.D * dqh_new
        z_new = a * z + (1.0 - a) * w_prev
        dis_hat = z_new - Mn * g * dqh_new
        tau = Mn * a_des + dis_hat
        w_new = tau + Mn * g * dqh_new
        f = (inj if break_loop else tau) - dist
        xp = Ap @ np.array([q, v]) + Bp * f
        return (np.array([xp[0], xp[1], y, dqh_new, z_new, w_new]),
                np.array([tau, q, dis_hat, a_des]))

    return tick, 6, 4


def ch_eq_poles(alpha: float, g: float, gv: float) -> np.ndarray:
    """Roots of eq:ch_eq, s^2 + g_v s + alpha g g_v."""
    return np.roots([1.0, gv, alpha * g * gv])


@dataclass
class XChannelGains:
    """The x (or y) channel through the attitude loop, as in paper-notes section 1.

    m: M_xx (total mass); Mn_x, g_x: x-DOb; Mth, Mn_th, g_th: pitch DOb (M_theta_theta true and
    nominal); kg_th: pendulum stiffness dG_theta/dtheta of the hanging arm [N m/rad]; Kp, Kd:
    eq:K_sig; S, D: eq:xe_des x gains; thrust: tau_z at hover [N] (eq:sigmad denominator) and the
    thrust that tilts into x (x'' = thrust theta / m); gv; dt.
    """

    m: float
    Mn_x: float
    g_x: float
    Mth: float
    Mn_th: float
    g_th: float
    Kp: float
    Kd: float
    S: float
    D: float
    thrust: float
    kg_th: float = 0.0
    gv: float = 100.0
    dt: float = 1e-3
    reference_bandwidth: float = 0.0   # 2nd-order prefilter on theta_r (0 = none)


def x_channel_model(p: XChannelGains, break_at: Optional[str] = None) -> Tuple[Tick, int, int]:
    """x-DOb -> eq:sigmad -> eq:K_sig PD -> pitch DOb -> pitch plant -> x'' = (T/m) theta.

    State: [x, dx, th, dth, x_prev, dx_hat, th_prev, dth_hat, zx, wx, zt, wt, f, df] (f, df: the
    optional critically damped prefilter on theta_r, :class:`.attitude.ReferenceFilter`).
    Inputs: [n_x, n_th, d_x (force on x), r_x, v (break injection)].
    Outputs: [tau_theta, x, theta, theta_r (after the prefilter), tau_x, theta_r (eq:sigmad)].
    ``break_at``: None (closed), 'plant' (pitch torque into the plant is v) or 'attitude'
    (theta_r fed to the PD is v; the computed, prefiltered theta_r is output 3).
    """
    dt, gv = p.dt, p.gv
    av = lowpass_pole(gv, dt)
    ax = lowpass_pole(p.g_x, dt)
    at = lowpass_pole(p.g_th, dt)
    # continuous pitch/x chain with pendulum stiffness: [x, dx, th, dth], input tau_theta
    Ac = np.array([[0.0, 1.0, 0.0, 0.0],
                   [0.0, 0.0, p.thrust / p.m, 0.0],
                   [0.0, 0.0, 0.0, 1.0],
                   [0.0, 0.0, -p.kg_th / p.Mth, 0.0]])
    Bc = np.array([[0.0, 0.0], [0.0, 1.0 / p.m], [0.0, 0.0], [1.0 / p.Mth, 0.0]])  # [tau_th, f_x]
    big = np.zeros((6, 6))
    big[:4, :4] = Ac * dt
    big[:4, 4:] = Bc * dt
    E = sla.expm(big)
    Ad, Bd = E[:4, :4], E[:4, 4:]
    wr = p.reference_bandwidth
    if wr > 0:
        big = np.zeros((3, 3))
        big[:2, :2] = np.array([[0.0, 1.0], [-wr * wr, -2.0 * wr]]) * dt
        big[:2, 2] = np.array([0.0, wr * wr]) * dt
        Ef = sla.expm(big)
        Af, Bf = Ef[:2, :2], Ef[:2, 2]

    def tick(s: np.ndarray, w: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        x, vx, th, om, x_prev, dxh, th_prev, dthh, zx, wx, zt, wt, f, df = s
        n_x, n_th, dist, r, inj = w
        yx, yth = x + n_x, th + n_th
        dxh2 = av * dxh + (1.0 - av) * (yx - x_prev) / dt
        dthh2 = av * dthh + (1.0 - av) * (yth - th_prev) / dt
        a_x = p.S * (r - yx) - p.D * dxh2
        zx2 = ax * zx + (1.0 - ax) * wx
        tau_x = p.Mn_x * a_x + zx2 - p.Mn_x * p.g_x * dxh2
        wx2 = tau_x + p.Mn_x * p.g_x * dxh2
        th_r = tau_x / p.thrust                                   # eq:sigmad at psi = 0
        if wr > 0:
            th_rf = f
            fn = Af @ np.array([f, df]) + Bf * th_r
        else:
            th_rf = th_r
            fn = np.array([0.0, 0.0])
        th_r_used = inj if break_at == 'attitude' else th_rf
        a_t = p.Kp * (th_r_used - yth) - p.Kd * dthh2             # eq:K_sig
        zt2 = at * zt + (1.0 - at) * wt
        tau_t = p.Mn_th * a_t + zt2 - p.Mn_th * p.g_th * dthh2
        wt2 = tau_t + p.Mn_th * p.g_th * dthh2
        u_plant = inj if break_at == 'plant' else tau_t
        xp = Ad @ np.array([x, vx, th, om]) + Bd @ np.array([u_plant, -dist])
        return (np.array([xp[0], xp[1], xp[2], xp[3], yx, dxh2, yth, dthh2, zx2, wx2, zt2, wt2, fn[0], fn[1]]),
                np.array([tau_t, x, th, th_rf, tau_x, th_r]))

    return tick, 14, 5


def attitude_model(Mth: float, Mn_th: float, g_th: float, Kp: float, Kd: float, kg_th: float = 0.0,
                   gv: float = 100.0, dt: float = 1e-3) -> Tuple[Tick, int, int]:
    """The pitch loop alone (eq:K_sig PD + sigma DOb on the pitch inertia), theta_r -> theta.

    State [th, dth, th_prev, dth_hat, z, w]; inputs [n, d, theta_r, v]; outputs [tau, th]."""
    av = lowpass_pole(gv, dt)
    a = lowpass_pole(g_th, dt)
    Ac = np.array([[0.0, 1.0], [-kg_th / Mth, 0.0]])
    Bc = np.array([0.0, 1.0 / Mth])
    big = np.zeros((3, 3))
    big[:2, :2] = Ac * dt
    big[:2, 2] = Bc * dt
    E = sla.expm(big)
    Ad, Bd = E[:2, :2], E[:2, 2]

    def tick(x: np.ndarray, w: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        th, om, th_prev, dthh, z, w_prev = x
        n, dist, r, inj = w
        y = th + n
        dthh2 = av * dthh + (1.0 - av) * (y - th_prev) / dt
        a_t = Kp * (r - y) - Kd * dthh2
        z2 = a * z + (1.0 - a) * w_prev
        tau = Mn_th * a_t + z2 - Mn_th * g_th * dthh2
        w2 = tau + Mn_th * g_th * dthh2
        xp = Ad @ np.array([th, om]) + Bd * (tau - dist)
        return np.array([xp[0], xp[1], y, dthh2, z2, w2]), np.array([tau, th])

    return tick, 6, 4


def frequency_response(A: np.ndarray, b: np.ndarray, c: np.ndarray, d: float, dt: float,
                       w: np.ndarray) -> np.ndarray:
    """G(e^{j w dt}) of the discrete SISO system (A, b, c, d) at the frequencies w [rad/s]."""
    eye = np.eye(A.shape[0])
    return np.array([c @ np.linalg.solve(np.exp(1j * wk * dt) * eye - A, b) + d for wk in w])


def bandwidth_3db(A: np.ndarray, b: np.ndarray, c: np.ndarray, d: float, dt: float,
                  w_max: Optional[float] = None) -> float:
    """Lowest frequency [rad/s] where |G| falls below |G(0)| / sqrt(2) (closed-loop bandwidth)."""
    w_max = 0.999 * np.pi / dt if w_max is None else w_max
    w = np.logspace(-3, np.log10(w_max), 3000)
    G = np.abs(frequency_response(A, b, c, d, dt, w))
    g0 = abs(frequency_response(A, b, c, d, dt, np.array([1e-4]))[0])
    below = np.where(G < g0 / np.sqrt(2.0))[0]
    return float(w[below[0]]) if len(below) else float('inf')


def step_response(tick: Tick, nx: int, nw: int, input_index: int, n_steps: int,
                  amplitude: float = 1.0) -> np.ndarray:
    """Outputs (n_steps, ny) of the linear model for a step on input ``input_index``."""
    x = np.zeros(nx)
    w = np.zeros(nw)
    w[input_index] = amplitude
    out = []
    for _ in range(n_steps):
        x, y = tick(x, w)
        out.append(y)
    return np.array(out)


def overshoot_and_settling(y: np.ndarray, final: float, dt: float, band: float = 0.05
                           ) -> Tuple[float, float]:
    """(overshoot fraction, 5 % settling time [s]) of a step response y towards ``final``."""
    if final == 0:
        return float('nan'), float('nan')
    e = y / final
    overshoot = max(0.0, float(np.max(e)) - 1.0)
    outside = np.where(np.abs(e - 1.0) > band)[0]
    settle = 0.0 if len(outside) == 0 else (outside[-1] + 1) * dt
    return overshoot, float(settle)


# ----------------------------------------------------------------------------------------------
# The whole 8-DOF loop at hover: real model + the real controller code
# ----------------------------------------------------------------------------------------------

def linearize_plant(dynamics, input_map, q0: np.ndarray, u0: np.ndarray, dt: float,
                    eps: float = 1e-6) -> Tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation (Phi (16,16), Gamma (16,6)) of eq:dyn_gen linearised at (q0, dq = 0,
    u0): x = [q; dq], M ddq + C dq + G = B(q) u + rotor gyroscopic torque (no wind, no contact)."""
    q0 = np.asarray(q0, dtype=float)

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        q, dq = x[:8], x[8:]
        tau = input_map.B(q) @ u + input_map.rotor_gyro(q, dq, u)
        return np.concatenate([dq, dynamics.forward(q, dq, tau)])

    x0 = np.concatenate([q0, np.zeros(8)])
    Ac = np.zeros((16, 16))
    Bc = np.zeros((16, 6))
    for i in range(16):
        e = np.zeros(16)
        e[i] = eps
        Ac[:, i] = (f(x0 + e, u0) - f(x0 - e, u0)) / (2 * eps)
    for j in range(6):
        e = np.zeros(6)
        e[j] = eps
        Bc[:, j] = (f(x0, u0 + e) - f(x0, u0 - e)) / (2 * eps)
    big = np.zeros((22, 22))
    big[:16, :16] = Ac * dt
    big[:16, 16:] = Bc * dt
    E = sla.expm(big)
    return E[:16, :16], E[:16, 16:]


class ClosedLoopLinearization:
    """Discrete closed loop (plant linearised exactly + the controller code differentiated
    numerically) at the hover equilibrium.

    State X = [dq_plant (16: q - q0, dq), controller state - its equilibrium]. Inputs: measurement
    noise (8) added to q_meas; for margins, an injection added to actuator j.

    Args:
        controller: a ``quadmanip_control.controller.Controller`` (its state is overwritten).
        q0: hover configuration; the reference is held at the hover end-effector pose.
    """

    def __init__(self, controller, q0: np.ndarray, eps: float = 1e-7) -> None:
        self.c = controller
        self.q0 = np.asarray(q0, dtype=float)
        self.dt = controller.cfg.dt
        self.eps = eps
        controller.reset(self.q0)
        chi0 = controller.kin.end_effector(self.q0)
        self.ref = (chi0, np.zeros(6), np.zeros(6))
        # run a few ticks at rest to land exactly on the equilibrium of the controller state
        for _ in range(5):
            self.u0 = controller.step(self.q0, self.ref).copy()
        self.xc0 = controller.state_vector().copy()
        self.nc = len(self.xc0)
        self.Phi, self.Gamma = linearize_plant(controller.dynamics, controller.input_map, self.q0,
                                               self.u0, self.dt)
        self.n = 16 + self.nc
        self._build()

    def _ctrl(self, dxc: np.ndarray, dq: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        c = self.c
        c.set_state_vector(self.xc0 + dxc)
        u = c.step(self.q0 + dq, self.ref).copy()
        return c.state_vector() - self.xc0, u - self.u0

    def _build(self) -> None:
        n, nc, h = self.n, self.nc, self.eps
        # controller Jacobians w.r.t. its state and the measured q
        Acc = np.zeros((nc, nc))
        Dcc = np.zeros((6, nc))
        Acq = np.zeros((nc, 8))
        Dcq = np.zeros((6, 8))
        z8 = np.zeros(8)
        for i in range(nc):
            e = np.zeros(nc)
            e[i] = h
            xp, up = self._ctrl(e, z8)
            xm, um = self._ctrl(-e, z8)
            Acc[:, i] = (xp - xm) / (2 * h)
            Dcc[:, i] = (up - um) / (2 * h)
        zc = np.zeros(nc)
        for i in range(8):
            e = np.zeros(8)
            e[i] = h
            xp, up = self._ctrl(zc, e)
            xm, um = self._ctrl(zc, -e)
            Acq[:, i] = (xp - xm) / (2 * h)
            Dcq[:, i] = (up - um) / (2 * h)
        self.c.set_state_vector(self.xc0)
        A = np.zeros((n, n))
        # plant: x+ = Phi x + Gamma u, u = Dcq q + Dcc xc (+ injection)
        A[:16, :16] = self.Phi + self.Gamma @ Dcq @ np.hstack([np.eye(8), np.zeros((8, 8))])
        A[:16, 16:] = self.Gamma @ Dcc
        A[16:, :8] = Acq
        A[16:, 16:] = Acc
        self.A = A
        # noise input (added to q_meas)
        Bn = np.zeros((n, 8))
        Bn[:16] = self.Gamma @ Dcq
        Bn[16:] = Acq
        self.B_noise = Bn
        # u = Cu X + Du n
        Cu = np.zeros((6, n))
        Cu[:, :8] = Dcq
        Cu[:, 16:] = Dcc
        self.C_u = Cu
        self.D_u = Dcq
        self.Dcq, self.Dcc, self.Acq, self.Acc = Dcq, Dcc, Acq, Acc

    def summary(self) -> PoleSummary:
        return summarize(self.A, self.dt)

    def input_margins(self, n_freq: int = 1500) -> list:
        """Loop-at-a-time margins at each actuator input (the other five loops closed)."""
        out = []
        n = self.n
        for j in range(6):
            # break actuator j: plant gets v instead of u_j; output the computed u_j
            A = self.A.copy()
            A[:16, :] -= np.outer(self.Gamma[:, j], self.C_u[j])
            b = np.zeros(n)
            b[:16] = self.Gamma[:, j]
            out.append(loop_margins(A, b, self.C_u[j], 0.0, self.dt, n_freq))
        return out

    def noise_std(self, sigma: float = 5e-3) -> np.ndarray:
        """Stationary std of u (6,) for white measurement noise of std sigma on all 8 coordinates."""
        return stationary_std(self.A, self.B_noise, self.C_u, self.D_u, [sigma] * 8)

    def state_noise_std(self, sigma: float = 5e-3) -> np.ndarray:
        """Stationary std of the true q (8,) under that noise."""
        C = np.zeros((8, self.n))
        C[:, :8] = np.eye(8)
        return stationary_std(self.A, self.B_noise, C, np.zeros((8, 8)), [sigma] * 8)

    def unstable_modes(self, top: int = 6) -> list:
        """[(s, dominant plant coordinates)] of the least stable modes (for diagnosis)."""
        z, V = np.linalg.eig(self.A)
        order = np.argsort(-np.abs(z))
        names = ['x', 'y', 'z', 'psi', 'theta', 'phi', 'theta1', 'theta2']
        res = []
        for k in order[:top]:
            if abs(z[k]) < DEADBEAT_Z:
                continue
            s = np.log(complex(z[k])) / self.dt
            v = np.abs(V[:8, k])
            v = v / (v.max() + 1e-300)
            res.append((s, {names[i]: round(float(v[i]), 3) for i in np.argsort(-v)[:3]}))
        return res
