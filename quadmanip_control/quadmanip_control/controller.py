"""One control cycle, split as the nodes run it (docs/architecture.md section 2, the paper's
"Details of the proposed control system" figure):

1. :class:`ImpedanceStage` (impedance node): measured q, the end-effector reference and the
   contact-wrench estimate -> ddzeta_des, via eq:xe_des (impedance law) and eq:qdd_des (task->joint).
2. :class:`DObStage` (DOb node): measured q and ddzeta_des -> zeta DOb (eq:tau) -> sigma reference
   (eq:sigmad) -> attitude PD (eq:K_sig) -> sigma DOb (eq:tau) -> allocation (eq:ufinal) -> u.

:class:`Controller` chains both for the in-process engine and the tests.

Every stage has explicit state (filters, last good values) in preallocated arrays, exposes its
state as a vector (:meth:`state_vector`, for the linear analysis) and follows one NaN policy: a
non-finite component of q_meas is replaced by its prediction q_last + dt dq_hat (the filters never
see a NaN); any other non-finite input (reference, wrench estimate, ddzeta_des) or a non-finite
result makes the stage output its last safe value (DObStage: the last safe u, initially the hover
command); every such tick is counted in ``faults`` (and the reason in ``last_fault``). u is never
NaN.

Settings beyond the parameter schema (read from ``params.extras``, defaults below, all [chosen] and
explained in docs/deviations.md, "Control"):

* ``control.attitude.reference_bandwidth`` [rad/s]: critically damped 2nd-order prefilter on
  sigma_b,r (0 = off, the paper). Default 40.
* ``control.attitude.max_tilt`` [rad]: limit on sigma_b,r (0 = none). Default 0.6.
* ``control.impedance.sigma_mode``: how sigma enters eq:xedot/eq:qdd_des -- ``"smoothed"``
  (sigma through a critically damped 2nd-order low-pass of ``sigma_bandwidth``, whose rate and
  acceleration feed eq:qdd_des) or ``"measured"`` (the paper as printed: measured sigma, its filtered
  rate, and ddsigma = the previous tick's ddsigma_des). Default ``"smoothed"``.
* ``control.impedance.sigma_bandwidth`` [rad/s]. Default 2.0.
* ``control.impedance.quadratic_velocity_bandwidth`` [rad/s]: bandwidth of the second velocity
  filter whose output feeds the rate-quadratic terms of eq:qdd_des (dJ dq). Default 10.
* ``control.impedance.inversion``: ``"decoupled"`` or ``"full"`` (eq:qdd_des as printed); see
  :class:`.impedance.TaskToJoint`. Default ``"decoupled"``.
* ``control.dob.hold_stiffness`` [1/s^2], ``control.dob.hold_damping`` [1/s] (6,) each, zeta order:
  the PD of the DOb's failsafe position hold (below). Defaults: the impedance gains S_c,d, D_c,d mapped
  to the joint that moves each end-effector coordinate (x, y, z, psi from x_e, y_e, z_e, psi_e;
  theta1 from phi_e, theta2 from theta_e): [20, 20, 30, 50, 500, 100], [15, 15, 25, 100, 100, 100].

Failsafe behaviour (docs/integration.md, "Failsafe chain"; the watchdogs that decide it live in
`quadmanip_model.supervision`, the nodes only wire them):

* ``ImpedanceStage.step(None, ...)`` (measurement stale): the last ddzeta_des is held, status
  HOLD | MEASUREMENT_STALE; ``ref=None`` (reference stale): the last good pose with zero rate and
  acceleration, status REFERENCE_STALE; ``estimate_stale=True``: a zero contact wrench, status
  ESTIMATE_STALE.
* ``DObStage.step(None, ...)`` (measurement stale): the last command (u, tau, tau_dis_hat) is held,
  status HOLD | MEASUREMENT_STALE; ``ddzeta_des=None`` (command stale): position hold, the stage
  computes ddzeta_des = K_p (zeta_hold - zeta) - K_d dzeta_hat itself, zeta_hold latched at the first
  such tick (re-latched after the command came back and went away again), status FAILSAFE_HOLD.

``status`` (bits of `quadmanip_model.supervision`) describes the last step of each stage.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional, Tuple

import numpy as np

from quadmanip_model import compiled
from quadmanip_model.compiled import all_finite
from quadmanip_model.filters import VelocityFilter
from quadmanip_model.kinematics import SIGMA_IDX, ZETA_IDX
from quadmanip_model.supervision import (STATUS_DAMPED, STATUS_ESTIMATE_STALE, STATUS_FAILSAFE_HOLD, STATUS_HOLD,
                                         STATUS_MEASUREMENT_STALE, STATUS_REFERENCE_STALE)

from . import compiled_dob as _compiled_dob
from . import compiled_impedance as _compiled_imp
from .allocation import Allocator
from .attitude import AttitudePD, ReferenceFilter, SigmaReference
from .dob import DOb
from .impedance import ImpedanceLaw, TaskToJoint

#: the stages' ``last_fault`` texts (also set by the engine's fused block, quadmanip_bringup.compiled_engine)
FAULT_EULER_SINGULAR = 'end-effector Euler angles singular'
FAULT_DD_NOT_FINITE = 'ddzeta_des not finite'
FAULT_U_NOT_FINITE = 'u not finite (B6 singular or non-finite tau)'

#: rows of B(q) u delivered on the zeta axes z, psi, theta1, theta2 (tau_zeta[2:6]), in q order
_Z_DELIVERED = np.array([2, 3, 6, 7])

__all__ = ['ControllerConfig', 'ImpedanceStage', 'DObStage', 'Controller', 'ZETA_NAMES', 'SIGMA_NAMES']

ZETA_NAMES = ('x', 'y', 'z', 'psi', 'theta1', 'theta2')
SIGMA_NAMES = ('theta', 'phi')

_EXTRA_DEFAULTS = {
    'control.attitude.reference_bandwidth': 40.0,
    'control.attitude.max_tilt': 0.6,
    'control.attitude.min_thrust': 0.1,
    'control.impedance.sigma_mode': 'smoothed',
    'control.impedance.sigma_bandwidth': 2.0,
    'control.impedance.inversion': 'decoupled',
    'control.impedance.quadratic_velocity_bandwidth': 10.0,
    'control.dob.hold_stiffness': [20.0, 20.0, 30.0, 50.0, 500.0, 100.0],
    'control.dob.hold_damping': [15.0, 15.0, 25.0, 100.0, 100.0, 100.0],
}


@dataclass
class ControllerConfig:
    """Resolved controller numbers (SI). Build with :meth:`from_params`."""

    dt: float
    Mn_zeta: np.ndarray
    g_zeta: np.ndarray
    Mn_sigma: np.ndarray
    g_sigma: np.ndarray
    gv: float
    kp: np.ndarray
    kd: np.ndarray
    S: np.ndarray
    D: np.ndarray
    jacobian_damping_threshold: float
    reference_bandwidth: float = 40.0
    max_tilt: float = 0.6
    min_thrust: float = 0.1
    sigma_mode: str = 'smoothed'
    sigma_bandwidth: float = 2.0
    inversion: str = 'decoupled'
    quadratic_velocity_bandwidth: float = 10.0
    hold_stiffness: np.ndarray = field(default_factory=lambda: np.array(_EXTRA_DEFAULTS['control.dob.hold_stiffness']))
    hold_damping: np.ndarray = field(default_factory=lambda: np.array(_EXTRA_DEFAULTS['control.dob.hold_damping']))
    extras_used: dict = field(default_factory=dict)

    @classmethod
    def from_params(cls, params: Any, **overrides: Any) -> 'ControllerConfig':
        c = params.control
        extras = dict(getattr(params, 'extras', {}) or {})
        ex = {k: extras.get(k, v) for k, v in _EXTRA_DEFAULTS.items()}
        cfg = cls(
            dt=float(c.dt),
            Mn_zeta=np.array(c.dob.zeta_nominal_inertia, dtype=float),
            g_zeta=np.array(c.dob.zeta_bandwidth, dtype=float),
            Mn_sigma=np.array(c.dob.sigma_nominal_inertia, dtype=float),
            g_sigma=np.array(c.dob.sigma_bandwidth, dtype=float),
            gv=float(c.dob.velocity_filter_bandwidth),
            kp=np.array(c.attitude.kp, dtype=float),
            kd=np.array(c.attitude.kd, dtype=float),
            S=np.array(c.impedance.stiffness, dtype=float),
            D=np.array(c.impedance.damping, dtype=float),
            jacobian_damping_threshold=float(c.impedance.jacobian_damping_threshold),
            reference_bandwidth=float(ex['control.attitude.reference_bandwidth']),
            max_tilt=float(ex['control.attitude.max_tilt']),
            min_thrust=float(ex['control.attitude.min_thrust']),
            sigma_mode=str(ex['control.impedance.sigma_mode']),
            sigma_bandwidth=float(ex['control.impedance.sigma_bandwidth']),
            inversion=str(ex['control.impedance.inversion']),
            quadratic_velocity_bandwidth=float(ex['control.impedance.quadratic_velocity_bandwidth']),
            hold_stiffness=np.array(ex['control.dob.hold_stiffness'], dtype=float),
            hold_damping=np.array(ex['control.dob.hold_damping'], dtype=float),
            extras_used=ex,
        )
        for k, v in overrides.items():
            if not hasattr(cfg, k):
                raise ValueError(f'ControllerConfig: unknown override {k!r}')
            setattr(cfg, k, np.array(v, dtype=float) if isinstance(v, (list, tuple)) else v)
        if cfg.sigma_mode not in ('smoothed', 'measured'):
            raise ValueError(f"control.impedance.sigma_mode = {cfg.sigma_mode!r}: must be 'smoothed' or 'measured'")
        if cfg.sigma_mode == 'smoothed' and not cfg.sigma_bandwidth > 0:
            raise ValueError(f'control.impedance.sigma_bandwidth = {cfg.sigma_bandwidth!r}: must be > 0 [rad/s]')
        for key, unit in (('hold_stiffness', '1/s^2'), ('hold_damping', '1/s')):
            v = np.asarray(getattr(cfg, key), dtype=float)
            if v.shape != (6,) or not (np.isfinite(v).all() and (v > 0).all()):
                raise ValueError(f'parameter control.dob.{key} = {v.tolist()!r}: must be 6 finite values > 0 [{unit}] '
                                 '(zeta order x, y, z, psi, theta1, theta2)')
            setattr(cfg, key, v)
        return cfg


def _sanitize_q(q_meas: np.ndarray, q_last: np.ndarray, dq_hat: np.ndarray, dt: float, out: np.ndarray,
                primed: bool) -> bool:
    """out = q_meas with non-finite components predicted; returns True if any was replaced."""
    q = np.asarray(q_meas, dtype=float)
    if q.shape != (8,):
        if not primed:
            raise ValueError(f'q_meas has shape {q.shape}, expected (8,)')
        np.multiply(dq_hat, dt, out=out)
        out += q_last
        return True
    if all_finite(q):
        out[:] = q
        return False
    bad = ~np.isfinite(q)
    if not primed:
        raise ValueError('the first measurement after reset must be finite')
    out[:] = np.where(bad, q_last + dt * dq_hat, q)
    return True


#: the longest gap filled tick by tick (ticks). Of a longer one only the last MAX_CATCH_UP ticks are
#: filled, and the first of them still spans the rest of the gap (a velocity over-estimate, as with
#: no catch-up); the failsafes act long before (the measurement timeouts are 20 ms).
MAX_CATCH_UP = 200
#: the longest gap over which the DObs (and the estimator) catch up (ticks): the plant's realtime
#: command watchdog (`realtime_command_timeout`, 0.05 s) trips after that long without a command and
#: the plant then applies its failsafe (the last command for `command_hold`, then the hover input),
#: not the held command the catch-up would assume. Told the held command over a stall of 150 ms, the
#: observers took the difference for a disturbance and the vehicle diverged in 2 of 3 seeded 300 s
#: engine runs (150 ms stalls every 5 s, 55 % of the ticks computed, 4 ms p50 / 26 ms p99 delay);
#: with this cap all 3 flew (docs/performance.md, "Realtime effects in the engine"). Over a longer gap
#: the observers step once, as before catch-up existed. The velocity filters of the impedance stage
#: do not depend on the command and keep catching up (MAX_CATCH_UP).
DOB_CATCH_UP_MAX_GAP = 50


def _advance_over_gap(q_last: np.ndarray, q_meas: np.ndarray, gap: int, tick) -> int:
    """Call ``tick(q_i)`` for the gap - 1 uncomputed ticks i = 1 .. gap-1 between the last computed
    sample ``q_last`` (tick 0) and ``q_meas`` (tick gap), q_i linear between them; leaves ``q_last``
    at the last q_i. Nothing for gap <= 1 or a non-finite ``q_meas``. Returns the ticks advanced."""
    gap = int(gap)
    if gap <= 1:
        return 0
    q1 = np.asarray(q_meas, dtype=float)
    if q1.shape != q_last.shape or not np.isfinite(q1).all():
        return 0
    q0 = q_last.copy()
    dq = q1 - q0
    first = max(1, gap - MAX_CATCH_UP)
    qi = q0
    for i in range(first, gap):
        qi = q0 + dq * (i / gap)
        tick(qi)
    q_last[:] = qi
    return gap - first


class ImpedanceStage:
    """eq:xe_des + eq:qdd_des: ``step(q_meas, ref, F_e_hat, ddsigma=None) -> ddzeta_des`` (6,).

    Args:
        cfg: :class:`ControllerConfig`.
        kinematics: ``quadmanip_model.kinematics.Kinematics``.

    ``ref`` is a tuple (chi_r, dchi_r, ddchi_r) of (6,) arrays [m, rad, /s, /s^2]; F_e_hat (6,)
    [N, N m] (None = zero). ``ddsigma`` is used in sigma_mode "measured" only (the previous tick's
    ddsigma_des from the DOb stage; None = 0).

    ``q_meas=None``: the measurement is stale -- the last ddzeta_des is held (nothing is stepped);
    ``ref=None``: the reference is stale -- the last good pose is held with zero rate and acceleration;
    ``estimate_stale=True``: the wrench estimate is stale -- a zero wrench is used this tick.

    Attributes (read-only views, updated every tick): chi_e, dchi_e (the pose and rate fed back),
    ddchi_des, ddzeta_des, dq_hat, sigma_s (2,), faults, last_fault, singular_count, status (bits).
    """

    def __init__(self, cfg: ControllerConfig, kinematics: Any) -> None:
        self.cfg = cfg
        self.kin = kinematics
        self.dt = cfg.dt
        self.vf = VelocityFilter(cfg.gv, cfg.dt, 8)
        self.vf_quad = VelocityFilter(cfg.quadratic_velocity_bandwidth, cfg.dt, 8)
        self.law = ImpedanceLaw(cfg.S, cfg.D)
        self.t2j = TaskToJoint(kinematics, cfg.jacobian_damping_threshold, cfg.inversion)
        self.smoother = ReferenceFilter(cfg.sigma_bandwidth if cfg.sigma_mode == 'smoothed' else 0.0, cfg.dt, 2)
        # the per-tick vectors, views of three buffers (rows: compiled_impedance.BUF8_ROWS, BUF6_ROWS;
        # [sigma_s, ddsigma]) so that the compiled tick takes them as three arguments
        self.buf8 = np.zeros((len(_compiled_imp.BUF8_ROWS), 8))
        self.q, self.q_last, self.dq_hat, self.dq_quad, self.q_fb, self.dq_fb, self.dq_quad_fb = self.buf8
        self.buf6 = np.zeros((len(_compiled_imp.BUF6_ROWS), 6))
        self.chi_e, self.dchi_e, self.ddchi_des, self.ddzeta_des, self._v6 = self.buf6
        self.buf2 = np.zeros((2, 2))
        self.sigma_s, self.ddsigma = self.buf2
        from quadmanip_model.kinematics import EULER_SINGULAR_COS, KinematicState
        self._ks = KinematicState()      # kinematics of this tick (Kinematics.evaluate)
        self.last_tick: Optional[int] = None   # catch_up_to: the tick of the last computed measurement
        self._ref_good = (np.zeros(6), np.zeros(6), np.zeros(6))
        self._F_good = np.zeros(6)
        self._F_zero = np.zeros(6)
        self._zero6 = np.zeros(6)
        self.faults = 0
        self.last_fault = ''
        self.status = 0
        self._primed = False
        self._zero2 = np.zeros(2)
        self._dds_in = np.zeros(2)
        #: the compiled normal tick (compiled_impedance.tick) over the cores' own arrays; None: the
        #: Python path only (numba missing, QUADMANIP_COMPILED=0, or a core on its Python path)
        self._kernel_args: Optional[tuple] = None
        if compiled.enabled() and self.t2j._compiled and getattr(kinematics, '_compiled', False):
            t, sm = self.t2j, self.smoother
            self._kernel_args = (
                cfg.sigma_mode == 'smoothed', self.vf.state, self.vf.a, self.vf._gain, self.vf_quad.state,
                self.vf_quad.a, self.vf_quad._gain, self.buf8, self.buf6, sm.buf, sm.coef, float(sm.bandwidth),
                self.buf2, self._ks.buf, float(kinematics.L0), float(kinematics.L1), float(kinematics.L2),
                float(EULER_SINGULAR_COS), self.law.S, self.law.D, self.law.buf, t.inversion == 'decoupled',
                t.epsilon, t.J_used, t._rhs, t._x, t._out)
            self._warm_kernel()

    def _warm_kernel(self) -> None:
        """Compile or load compiled_impedance.tick now (never in a tick), on copies of the state."""
        z6 = np.zeros(6)
        _compiled_imp.tick(z6, z6, z6, z6, self._zero2, *compiled.warm_copies(self._kernel_args))     # numba compiles every branch

    @property
    def singular_count(self) -> int:
        return self.t2j.singular_count

    @property
    def primed(self) -> bool:
        """True once reset (explicitly or by the first step) with a starting measurement."""
        return self._primed

    def reset(self, q0: np.ndarray, ref0: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]] = None) -> None:
        """Start at rest at q0 (8,); ref0 the reference to hold if the first one is bad."""
        q0 = np.asarray(q0, dtype=float)
        self.vf.reset(q0, 0.0)
        self.vf_quad.reset(q0, 0.0)
        self.q_last[:] = q0
        self.dq_hat[:] = 0.0
        self.dq_quad[:] = 0.0
        self.smoother.reset(q0[SIGMA_IDX])
        self.ddzeta_des[:] = 0.0
        if ref0 is None:
            chi0 = self.kin.end_effector(q0)
            ref0 = (chi0, np.zeros(6), np.zeros(6))
        self._ref_good = tuple(np.array(r, dtype=float) for r in ref0)
        self._F_good[:] = 0.0
        self.faults = 0
        self.last_fault = ''
        self.last_tick = None
        self._primed = True

    def _fault(self, why: str) -> None:
        self.faults += 1
        self.last_fault = why

    def catch_up_to(self, tick: int, q_meas: np.ndarray) -> int:
        """``catch_up`` over the ticks since the one last given here (nothing the first time after
        construction or ``reset``): for callers that know each measurement's tick. Returns the ticks
        advanced."""
        last, self.last_tick = self.last_tick, int(tick)
        return self.catch_up(q_meas, self.last_tick - last) if last is not None else 0

    def catch_up(self, q_meas: np.ndarray, gap: int) -> int:
        """The ``gap - 1`` ticks before this one were not computed (realtime: backlog skipped or
        measurements late). Advance the velocity filters (and the sigma smoother) over them with q
        linear from the last computed sample to ``q_meas``, as they would have run had they seen
        every tick; call before ``step(q_meas, ...)``. Without it one step over a gap of n ticks
        differences n ticks of motion in one dt: n times the velocity. Returns the ticks advanced."""
        return _advance_over_gap(self.q_last, q_meas, gap, self._catch_up_tick) if self._primed else 0

    def _catch_up_tick(self, qi: np.ndarray) -> None:
        self.vf.step(qi)
        self.vf_quad.step(qi)
        if self.cfg.sigma_mode == 'smoothed':
            self.smoother.step(qi[4:6].tolist())

    def step(self, q_meas: Optional[np.ndarray], ref: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]],
             F_e_hat: Optional[np.ndarray] = None, ddsigma: Optional[np.ndarray] = None,
             estimate_stale: bool = False) -> np.ndarray:
        """ddzeta_des (6,) [m/s^2, rad/s^2] for this tick (array updated in place)."""
        if q_meas is None:                      # measurement stale: hold the last command
            if not self._primed:
                raise ValueError('ImpedanceStage.step: no measurement yet to start from')
            self.status = STATUS_HOLD | STATUS_MEASUREMENT_STALE
            return self.ddzeta_des
        if not self._primed:
            self.reset(np.asarray(q_meas, dtype=float))
        faults0, sing0 = self.faults, self.t2j.singular_count
        status = 0
        if _sanitize_q(q_meas, self.q_last, self.dq_hat, self.dt, self.q, self._primed):
            self._fault('q_meas not finite')
        chi_r, dchi_r, ddchi_r, F_used, status = self._inputs(ref, F_e_hat, estimate_stale, status)
        if self._kernel_args is not None and self.vf._primed and self.vf_quad._primed:
            dds = self._dds_in
            if self.cfg.sigma_mode != 'smoothed':
                dds = self._measured_ddsigma(ddsigma)
            code = _compiled_imp.tick(chi_r, dchi_r, ddchi_r, F_used, dds, *self._kernel_args)
            if code == _compiled_imp.EULER_SINGULAR:
                self._fault(FAULT_EULER_SINGULAR)
                self.status = status | STATUS_HOLD
                return self.ddzeta_des
            t2j = self.t2j                     # TaskToJoint.solve's bookkeeping
            t2j.singular = t2j._out[0] != 0.0
            t2j.s_min = float(t2j._out[1])
            if t2j.singular:
                t2j.singular_count += 1
            t2j.ddzeta_des[:] = t2j._x
            if code == _compiled_imp.NOT_FINITE:
                self._fault(FAULT_DD_NOT_FINITE)
        else:
            if not self._step_python(chi_r, dchi_r, ddchi_r, F_used, ddsigma):
                self.status = status | STATUS_HOLD
                return self.ddzeta_des
        if self.t2j.singular_count != sing0:
            status |= STATUS_DAMPED
        if self.faults != faults0:
            status |= STATUS_HOLD
        self.status = status
        return self.ddzeta_des

    def _inputs(self, ref, F_e_hat, estimate_stale: bool, status: int) -> tuple:
        """(chi_r, dchi_r, ddchi_r, F_used, status) of this tick by the stage's NaN and staleness
        policy: float64 C-contiguous (6,) arrays."""
        if ref is None:                         # stale: hold the last good pose, at rest
            status |= STATUS_REFERENCE_STALE
            chi_r, dchi_r, ddchi_r = self._ref_good[0], self._zero6, self._zero6
        else:
            try:
                chi_r, dchi_r, ddchi_r = (np.ascontiguousarray(r, dtype=float) for r in ref)
                ok = (chi_r.shape == (6,) and dchi_r.shape == (6,) and ddchi_r.shape == (6,)
                      and all_finite(chi_r) and all_finite(dchi_r) and all_finite(ddchi_r))
            except (TypeError, ValueError):
                ok = False
            if ok:
                self._ref_good = (chi_r, dchi_r, ddchi_r)
            else:
                self._fault('reference not finite')
                chi_r, dchi_r, ddchi_r = self._ref_good
        # wrench estimate
        F_used = self._F_good
        if estimate_stale:                      # stale: continue with a zero contact wrench (degraded)
            status |= STATUS_ESTIMATE_STALE
            F_used = self._F_zero
        elif F_e_hat is not None:
            F = np.asarray(F_e_hat, dtype=float)
            if F.shape == (6,) and all_finite(F):
                self._F_good[:] = F
            else:
                self._fault('F_e_hat not finite')
        return chi_r, dchi_r, ddchi_r, F_used, status

    def _measured_ddsigma(self, ddsigma) -> np.ndarray:
        """sigma_mode "measured": the previous tick's ddsigma_des (None or not finite: 0)."""
        if ddsigma is None:
            return self._zero2
        dd = np.asarray(ddsigma, dtype=float)
        if dd.shape == (2,) and all_finite(dd):
            self._dds_in[:] = dd
            return self._dds_in
        return self._zero2

    def _step_python(self, chi_r, dchi_r, ddchi_r, F_used, ddsigma) -> bool:
        """The tick after the input selection, in Python (compiled_impedance.tick's reference).
        False when the end-effector Euler angles are singular (nothing after the kinematics done)."""
        self.dq_hat[:] = self.vf.step(self.q)
        self.dq_quad[:] = self.vf_quad.step(self.q)
        self.q_last[:] = self.q
        # sigma in the task-space feedback (eq:xedot, eq:qdd_des)
        self.q_fb[:] = self.q
        self.dq_fb[:] = self.dq_hat
        self.dq_quad_fb[:] = self.dq_quad
        if self.cfg.sigma_mode == 'smoothed':
            s = self.smoother
            w = s.bandwidth
            sig = self.q[4:6].tolist()                         # sigma = q[SIGMA_IDX], SIGMA_IDX = [4, 5]
            self.sigma_s[:] = s.step(sig)                      # y_k (state at t_k), rate in s.dout
            self.q_fb[4:6] = self.sigma_s
            self.dq_fb[4:6] = s.dout
            self.dq_quad_fb[4:6] = s.dout
            ww, w2 = w * w, 2.0 * w
            self.ddsigma[:] = [ww * (a - b) - w2 * c for a, b, c in zip(sig, self.sigma_s.tolist(), s.dout.tolist())]
        else:
            self.sigma_s[:] = self.q[SIGMA_IDX]
            self.ddsigma[:] = self._measured_ddsigma(ddsigma)
        # one kinematics pass at (q_fb, dq_quad_fb): chi_e (eq:pe, eq:Re_cpct), J_v (eq:vediv, q order),
        # Q_e, Q_e^-1 (eq:xedot), dJ_v and dQ_e along the quadratic-term rate
        ks = self._ks
        try:
            self.kin.evaluate(self.q_fb, self.dq_quad_fb, ks)
        except ValueError:                                           # theta_e = +-90 deg (ZYX singular)
            self.chi_e[:] = ks.chi_e
            self._fault(FAULT_EULER_SINGULAR)
            return False
        self.chi_e[:] = ks.chi_e
        np.dot(ks.Q_e_inv, np.dot(ks.J_v, self.dq_fb, out=self._v6), out=self.dchi_e)
        self.law.step(chi_r, dchi_r, ddchi_r, self.chi_e, self.dchi_e, F_used)         # eq:xe_des
        self.ddchi_des[:] = self.law.ddchi_des
        out = self.t2j.solve(ks.J_v, ks.dJ_v, ks.Q_e, ks.dQ_e, self.dq_fb,
                             self.ddchi_des, dchi_r, self.ddsigma, self.dq_quad_fb)       # eq:qdd_des
        if all_finite(out):
            self.ddzeta_des[:] = out
        else:
            self._fault(FAULT_DD_NOT_FINITE)
        return True

    # state vector: [q_last, dq_hat (vf), dq_quad (vf_quad), smoother y, dy]
    def state_vector(self) -> np.ndarray:
        return np.concatenate([self.q_last, self.dq_hat, self.dq_quad, self.smoother.state_vector()])

    def set_state_vector(self, x: np.ndarray) -> None:
        self.q_last[:] = x[0:8]
        self.dq_hat[:] = x[8:16]
        self.dq_quad[:] = x[16:24]
        self.vf.reset(self.q_last, self.dq_hat)
        self.vf_quad.reset(self.q_last, self.dq_quad)
        self.smoother.set_state_vector(x[24:24 + self.smoother.state_size])
        self._primed = True


class DObStage:
    """Both DObs, eq:sigmad, eq:K_sig and eq:ufinal:
    ``step(q_meas, ddzeta_des) -> (u (6,), tau (8,), tau_dis_hat (8,))``.

    Args:
        cfg: :class:`ControllerConfig`.
        input_map: ``quadmanip_model.input_map.InputMap`` (B, B6).
        plant_inertia: diag M(q) (8,) of the real model at the nominal configuration, for the
            eq:gi_gv start-up check (ValueError naming the axis when violated).
        u_min, u_max: actuator limits (6,) (reporting only; nothing is clipped).
        u_hover: the initial safe command (6,).

    Outputs (arrays updated in place): ``u`` the command (never NaN); ``tau`` (8,) the generalized
    force the actuators deliver for it, B(q) sat(u) (what eq:dyn_gen's right-hand side gets; the
    estimator's regression target); ``tau_dis_hat`` (8,) in q order (x, y from the zeta DOb, theta,
    phi from the sigma DOb); ``tau_cmd`` (8,) the DObs' own commands (x, y virtual). Also
    ``sigma_r`` (eq:sigmad), ``sigma_r_filtered``, ``ddsigma_des`` (eq:K_sig).

    Anti-windup: the DObs are told the generalized force actually delivered (B(q) sat(u) on the
    axes z, psi, theta, phi, theta1, theta2; equal to their command when nothing saturates), so a
    saturated actuator does not wind the observers up.

    Failsafes: ``q_meas=None`` holds the last command (u, tau, tau_dis_hat; nothing is stepped);
    ``ddzeta_des=None`` is the position hold: ddzeta_des = K_p (zeta_hold - zeta) - K_d dzeta_hat
    (``cfg.hold_stiffness``, ``cfg.hold_damping``; the yaw error wrapped; dzeta_hat the zeta DOb's
    velocity estimate), zeta_hold = the measured zeta of the first such tick (``holding``,
    ``zeta_hold``). ``status``: bits of the last step.
    """

    def __init__(self, cfg: ControllerConfig, input_map: Any, plant_inertia: Optional[np.ndarray],
                 u_min: np.ndarray, u_max: np.ndarray, u_hover: np.ndarray) -> None:
        self.cfg = cfg
        self.dt = cfg.dt
        self.input_map = input_map
        Mz = None if plant_inertia is None else np.asarray(plant_inertia, dtype=float)[ZETA_IDX]
        Ms = None if plant_inertia is None else np.asarray(plant_inertia, dtype=float)[SIGMA_IDX]
        self.zeta_dob = DOb(cfg.Mn_zeta, cfg.g_zeta, cfg.gv, cfg.dt, Mz, ZETA_NAMES)
        self.sigma_dob = DOb(cfg.Mn_sigma, cfg.g_sigma, cfg.gv, cfg.dt, Ms, SIGMA_NAMES)
        self.sigma_ref = SigmaReference(cfg.min_thrust, cfg.max_tilt)
        self.ref_filter = ReferenceFilter(cfg.reference_bandwidth, cfg.dt, 2)
        self.pd = AttitudePD(cfg.kp, cfg.kd)
        self.alloc = Allocator(input_map, u_min, u_max)
        self.u_min = np.asarray(u_min, dtype=float).copy()
        self.u_max = np.asarray(u_max, dtype=float).copy()
        self.u_hover = np.asarray(u_hover, dtype=float).copy()
        self.u = self.u_hover.copy()
        self.u_safe = self.u_hover.copy()
        self.tau = np.zeros(8)
        self.tau_cmd = np.zeros(8)
        self.tau_dis_hat = np.zeros(8)
        self.q = np.zeros(8)
        self.q_last = np.zeros(8)
        self.dq_hat = np.zeros(8)
        self._u_sat = np.zeros(6)
        self._zt = np.zeros(6)
        self.ddzeta_hold = np.zeros(6)
        self.zeta_hold = np.zeros(6)
        self.last_tick: Optional[int] = None   # catch_up_to: the tick of the last computed measurement
        self._held = (np.zeros(6), np.zeros(2), np.zeros(2))   # catch_up: what the actuators held
        self.catch_up_max_gap = DOB_CATCH_UP_MAX_GAP
        self.holding = False
        self.hold_ticks = 0
        self.faults = 0
        self.last_fault = ''
        self.status = 0
        self._primed = False
        #: the compiled normal tick (compiled_dob.tick) over the cores' own state arrays; None: the
        #: Python path only (numba missing or QUADMANIP_COMPILED=0)
        self._kernel_args: Optional[tuple] = None
        if compiled.enabled() and getattr(input_map, '_compiled', False):
            self._kernel_args = self._bind_kernel()
            self._warm_kernel()

    def _bind_kernel(self) -> tuple:
        """The arrays compiled_dob.tick works on, after q and ddzeta_des: the cores' state itself."""
        sr, rf, pd, al = self.sigma_ref, self.ref_filter, self.pd, self.alloc
        return (self.input_map._PN, np.zeros((8, 6)), self.zeta_dob.buf, self.zeta_dob.coef,
                self.sigma_dob.buf, self.sigma_dob.coef, rf.buf, rf.coef, rf.enabled, sr.min_thrust,
                0.0 if sr.max_tilt is None else sr.max_tilt, pd.kp, pd.kd, pd.ddsigma_des, sr.sigma_r,
                al.u, al.would_clip_low, al.would_clip_high, al.saturated, self.u_min, self.u_max,
                self.u, self.u_safe, self._u_sat, self.tau, self.tau_cmd, self.tau_dis_hat, self.dq_hat,
                self._zt, np.zeros((6, 6)), np.zeros(6))

    def _warm_kernel(self) -> None:
        """Compile or load compiled_dob.tick now (never in a tick), on copies of the state."""
        _compiled_dob.tick(np.zeros(8), np.zeros(6), *compiled.warm_copies(self._kernel_args))

    def _count_kernel_flags(self, flags: int) -> None:
        if flags & _compiled_dob.THRUST_FLOOR:
            self.sigma_ref.thrust_floor_count += 1
        if flags & _compiled_dob.TILT_LIMIT:
            self.sigma_ref.tilt_limit_count += 1
        if flags & _compiled_dob.SINGULAR:
            self.alloc.singular_count += 1
        if flags & _compiled_dob.U_NOT_FINITE:
            self._fault(FAULT_U_NOT_FINITE)

    @property
    def primed(self) -> bool:
        """True once reset (explicitly or by the first step) with a starting measurement."""
        return self._primed

    @property
    def sigma_r(self) -> np.ndarray:
        return self.sigma_ref.sigma_r

    @property
    def sigma_r_filtered(self) -> np.ndarray:
        return self.ref_filter.out

    @property
    def ddsigma_des(self) -> np.ndarray:
        return self.pd.ddsigma_des

    def reset(self, q0: np.ndarray, tau_dis0: Optional[np.ndarray] = None) -> None:
        """Start at rest at q0 with the disturbance estimates tau_dis0 (8,) (e.g. G(q0) for hover)."""
        q0 = np.asarray(q0, dtype=float)
        d0 = np.zeros(8) if tau_dis0 is None else np.asarray(tau_dis0, dtype=float)
        self.zeta_dob.reset(q0[ZETA_IDX], None, d0[ZETA_IDX])
        self.sigma_dob.reset(q0[SIGMA_IDX], None, d0[SIGMA_IDX])
        self.ref_filter.reset(q0[SIGMA_IDX])
        self.q_last[:] = q0
        self.dq_hat[:] = 0.0
        self.u[:] = self.u_hover
        self.u_safe[:] = self.u_hover
        self.holding = False
        self.faults = 0
        self.last_fault = ''
        self.last_tick = None
        self._primed = True

    def _fault(self, why: str) -> None:
        self.faults += 1
        self.last_fault = why

    def catch_up_to(self, tick: int, q_meas: np.ndarray) -> int:
        """``catch_up`` over the ticks since the one last given here (nothing the first time after
        construction or ``reset``): for callers that know each measurement's tick. Returns the ticks
        advanced."""
        last, self.last_tick = self.last_tick, int(tick)
        return self.catch_up(q_meas, self.last_tick - last) if last is not None else 0

    def catch_up(self, q_meas: np.ndarray, gap: int) -> int:
        """The ``gap - 1`` ticks before this one were not computed (realtime). Over them the
        actuators held the last command, so each DOb observes q linear from the last computed sample
        to ``q_meas`` and is told the held generalized force (exactly its input w had it run), and
        the sigma reference filter sees the held sigma_r. Call before ``step(q_meas, ...)``.
        Nothing over a gap longer than ``catch_up_max_gap`` (default DOB_CATCH_UP_MAX_GAP): there
        the plant no longer held the command. Returns the ticks advanced."""
        if not self._primed or int(gap) > self.catch_up_max_gap:
            return 0
        tz, ts, sig_r = self._held
        tz[:] = self.zeta_dob.tau
        ts[:] = self.sigma_dob.tau
        sig_r[:] = self.sigma_ref.sigma_r
        return _advance_over_gap(self.q_last, q_meas, gap, self._catch_up_tick)

    def _catch_up_tick(self, qi: np.ndarray) -> None:
        tz, ts, sig_r = self._held
        zd, sd = self.zeta_dob, self.sigma_dob
        zd.observe(qi[ZETA_IDX])
        zd.override_command(tz)
        sd.observe(qi[SIGMA_IDX])
        sd.override_command(ts)
        self.ref_filter.step(sig_r)

    def _position_hold(self, zeta: np.ndarray, dzeta: np.ndarray) -> np.ndarray:
        """ddzeta_des of the failsafe position hold (PD toward the pose latched at the trip)."""
        if not self.holding:
            self.zeta_hold[:] = zeta
            self.holding = True
        e = self.ddzeta_hold
        np.subtract(self.zeta_hold, zeta, out=e)
        e[3] = (float(e[3]) + math.pi) % (2.0 * math.pi) - math.pi     # yaw error wrapped to [-pi, pi)
        e *= self.cfg.hold_stiffness
        e -= self.cfg.hold_damping * dzeta
        self.hold_ticks += 1
        return e

    def _apply(self, u: np.ndarray, B: Optional[np.ndarray] = None) -> None:
        """tau = B(q) sat(u); tell the DObs what is delivered (anti-windup). ``B``: B(q) of this
        tick if already evaluated."""
        np.clip(u, self.u_min, self.u_max, out=self._u_sat)
        np.dot(self.input_map.B(self.q) if B is None else B, self._u_sat, out=self.tau)
        zt = self._zt
        zt[:] = self.zeta_dob.tau
        zt[2:6] = self.tau.take(_Z_DELIVERED)               # z, psi, theta1, theta2
        self.zeta_dob.override_command(zt)
        self.sigma_dob.override_command(self.tau[4:6])      # SIGMA_IDX = [4, 5]

    def step(self, q_meas: Optional[np.ndarray],
             ddzeta_des: Optional[np.ndarray]) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One tick. Returns (u, tau, tau_dis_hat) (arrays updated in place)."""
        if q_meas is None:                      # measurement stale: hold the last command
            if not self._primed:
                raise ValueError('DObStage.step: no measurement yet to start from')
            self.status = STATUS_HOLD | STATUS_MEASUREMENT_STALE
            return self.u, self.tau, self.tau_dis_hat
        if not self._primed:
            self.reset(np.asarray(q_meas, dtype=float))
        faults0 = self.faults
        status = 0
        if _sanitize_q(q_meas, self.q_last, self.dq_hat, self.dt, self.q, self._primed):
            self._fault('q_meas not finite')
        q = self.q
        self.q_last[:] = q
        zd, sd = self.zeta_dob, self.sigma_dob
        if ddzeta_des is not None and self._kernel_args is not None and zd._vf._primed and sd._vf._primed:
            dd = np.asarray(ddzeta_des, dtype=float)
            if dd.shape == (6,) and all_finite(dd):          # the normal tick, in one compiled call
                self.holding = False
                flags = _compiled_dob.tick(q, dd, *self._kernel_args)
                if flags:
                    self._count_kernel_flags(flags)
                self.status = STATUS_HOLD if self.faults != faults0 else 0
                return self.u, self.tau, self.tau_dis_hat
        zeta = q[ZETA_IDX]
        sigma = q[SIGMA_IDX]
        B = self.input_map.B(q)                    # B(q) of this tick: allocation and delivered tau
        self.dq_hat[ZETA_IDX] = zd.observe(zeta)
        dsig = sd.observe(sigma)
        self.dq_hat[SIGMA_IDX] = dsig
        if ddzeta_des is None:                     # command stale: failsafe position hold
            dd = self._position_hold(zeta, zd.dq_hat)
            status |= STATUS_FAILSAFE_HOLD
        else:
            self.holding = False
            dd = np.asarray(ddzeta_des, dtype=float)
        dd_ok = dd.shape == (6,) and all_finite(dd)
        if dd_ok:
            tau_z = zd.command(dd)                                        # eq:tau (zeta)
            sig_r = self.sigma_ref.step(tau_z, float(q[3]))               # eq:sigmad
            sig_rf = self.ref_filter.step(sig_r)
            dds = self.pd.step(sig_rf, sigma, dsig)                       # eq:K_sig
            tau_s = sd.command(dds)                                       # eq:tau (sigma)
            u = self.alloc.step(q, tau_z, tau_s, B[2:8])                  # eq:ufinal
            if all_finite(u):
                self.u[:] = u
                self.u_safe[:] = u
            else:
                self._fault(FAULT_U_NOT_FINITE)
                self.u[:] = self.u_safe
        else:
            self._fault(FAULT_DD_NOT_FINITE)
            zd.command(np.zeros(6))
            sd.command(np.zeros(2))
            self.u[:] = self.u_safe
        self.tau_cmd[ZETA_IDX] = zd.tau
        self.tau_cmd[SIGMA_IDX] = sd.tau
        self._apply(self.u, B)
        self.tau_dis_hat[ZETA_IDX] = zd.tau_dis_hat
        self.tau_dis_hat[SIGMA_IDX] = sd.tau_dis_hat
        if self.faults != faults0:
            status |= STATUS_HOLD
        self.status = status
        return self.u, self.tau, self.tau_dis_hat

    # state vector: [q_last, zeta DOb, sigma DOb, reference filter]
    def state_vector(self) -> np.ndarray:
        return np.concatenate([self.q_last, self.zeta_dob.state_vector(), self.sigma_dob.state_vector(),
                               self.ref_filter.state_vector()])

    def set_state_vector(self, x: np.ndarray) -> None:
        self.q_last[:] = x[0:8]
        i = 8
        self.zeta_dob.set_state_vector(x[i:i + 24])
        i += 24
        self.sigma_dob.set_state_vector(x[i:i + 8])
        i += 8
        self.ref_filter.set_state_vector(x[i:i + self.ref_filter.state_size])
        self.dq_hat[ZETA_IDX] = self.zeta_dob.dq_hat
        self.dq_hat[SIGMA_IDX] = self.sigma_dob.dq_hat
        self._primed = True


class Controller:
    """The whole cycle (ImpedanceStage then DObStage), as the in-process engine runs it.

    Args:
        params: ``quadmanip_model.params.Params``.
        kinematics, input_map, dynamics: model objects (built from params.robot if None).
        q_nominal: configuration for the eq:gi_gv check and the hover command (default: level hover
            at the origin, arm hanging).
        check_bandwidths: run the eq:gi_gv start-up check (ValueError naming the axis).
        **overrides: :class:`ControllerConfig` fields to override (analysis, tests).
    """

    def __init__(self, params: Any, kinematics: Any = None, input_map: Any = None, dynamics: Any = None,
                 q_nominal: Optional[np.ndarray] = None, check_bandwidths: bool = True, **overrides: Any) -> None:
        from quadmanip_model.dynamics import Dynamics
        from quadmanip_model.input_map import InputMap, hover_input
        from quadmanip_model.kinematics import Kinematics
        self.params = params
        self.cfg = ControllerConfig.from_params(params, **overrides)
        robot = params.robot
        self.kin = kinematics if kinematics is not None else Kinematics(robot)
        self.input_map = input_map if input_map is not None else InputMap(robot)
        self.dynamics = dynamics if dynamics is not None else Dynamics(robot)
        qn = np.zeros(8) if q_nominal is None else np.asarray(q_nominal, dtype=float)
        self.plant_inertia = np.diag(self.dynamics.mass_matrix(qn)).copy()
        tmax = np.asarray(robot.arm.torque_max, dtype=float)
        u_min = np.r_[np.full(4, float(robot.rotors.thrust_min)), -tmax]
        u_max = np.r_[np.full(4, float(robot.rotors.thrust_max)), tmax]
        self.u_hover = hover_input(params, self.input_map)
        self.impedance = ImpedanceStage(self.cfg, self.kin)
        self.dob = DObStage(self.cfg, self.input_map, self.plant_inertia if check_bandwidths else None,
                            u_min, u_max, self.u_hover)

    def reset(self, q0: np.ndarray, ref0: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]] = None) -> None:
        """Start at rest at q0 with the DOb estimates initialised to the gravity G(q0) (hover)."""
        q0 = np.asarray(q0, dtype=float)
        G = self.dynamics.gravity(q0)
        self.impedance.reset(q0, ref0)
        self.dob.reset(q0, G)

    def step(self, q_meas: np.ndarray, ref: Tuple[np.ndarray, np.ndarray, np.ndarray],
             F_e_hat: Optional[np.ndarray] = None) -> np.ndarray:
        """One control tick: u (6,) [N x4, N m x2] (array updated in place; copy to keep)."""
        dds = self.dob.ddsigma_des if self.cfg.sigma_mode == 'measured' else None
        ddzeta = self.impedance.step(q_meas, ref, F_e_hat, dds)
        u, _, _ = self.dob.step(q_meas, ddzeta)
        return u

    @property
    def faults(self) -> int:
        return self.impedance.faults + self.dob.faults

    def state_vector(self) -> np.ndarray:
        return np.concatenate([self.impedance.state_vector(), self.dob.state_vector(),
                               self.dob.ddsigma_des])

    def set_state_vector(self, x: np.ndarray) -> None:
        n1 = len(self.impedance.state_vector())
        n2 = len(self.dob.state_vector())
        self.impedance.set_state_vector(x[:n1])
        self.dob.set_state_vector(x[n1:n1 + n2])
        self.dob.pd.ddsigma_des[:] = x[n1 + n2:n1 + n2 + 2]
