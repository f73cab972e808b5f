"""ContactEstimator: measured q + DOb outputs -> filtered states -> regressor -> FTRLS -> F_e_hat.

One call of :meth:`ContactEstimator.step` per control tick (dt = 1 ms), after the DOb of the same
tick (docs/architecture section 2, step 4). No rclpy, no clock, no random numbers.

Regression target (decision, docs/deviations.md "Estimation")
--------------------------------------------------------------
The target of eq:reg_tot is the *applied* generalized force tau = B u of the DOb command
(``target="applied"``, default): eq:dyn_gen says M ddq + C dq + G + tau_w + tau_l = tau exactly, with
no observer dynamics in between. The alternative tau_dis_hat + M_n ddq (``target="dob"``) equals tau
only after the DOb's own low-pass Q(s) (per-axis bandwidths 15..800 rad/s that would all have to be
mirrored on the regressor), and it adds the DOb's velocity-filter noise (g_v = 100 rad/s). Both are
selectable; with "dob" the same state-variable filter is applied to tau_dis_hat and M_n a_bar is added.

State estimation (``regression_filter``)
----------------------------------------
- ``"svf"`` (default): a 3rd-order state-variable filter W = g^3/(s+g)^3 (g = ``svf_bandwidth``) is
  applied to q and to the target; the regressor is evaluated on its states (x_bar, v_bar = s x_bar,
  a_bar = s^2 x_bar), so W[tau] = Y(x_bar, v_bar, a_bar, chi_e(x_bar), dchi_e(x_bar, v_bar)) h holds
  up to the commutator of W with the slow nonlinearities: the filter lag cancels, nothing is
  differentiated numerically, and the noise reaching Y is that of a g-bandwidth filter.
- ``"naive"``: q raw, dq and ddq from first-order filters (g_v, the paper's velocity filter), tau raw
  -- the straightforward reading of the paper, kept as a baseline.

Input effectiveness (``input_effectiveness``, default true; docs/deviations.md "End to end")
-----------------------------------------------------------------------------------------------
One more FTRLS parameter c with the (filtered) target itself as its column: tau_applied = (1 - c) B u.
With nominal rigid-body parameters a thrust loss (the paper's 10 % input step) can otherwise only be
explained as contact. A 10 % inertia increase folds into it too (c -> 1 - 0.9/1.1, h_l -> h_l/1.1).
Needs ``inertial_parameters = 'none'`` (else c is the overall scale of h, not identifiable). Cost: c
trades against S_z on a slow trajectory, so the steady z estimate is noisier (measured in the tests).

Per-block forgetting (``block_forgetting_scale``, default [1, 1, 1]; docs/deviations.md "End to end")
----------------------------------------------------------------------------------------------------
Multipliers of the FTRLS forgetting rate for the [contact (S_hat, D_hat), wind, input-effectiveness c]
parameter blocks (the rigid-body block, when estimated, keeps 1): ftrls.py "Per-parameter forgetting".
[1, 1, 1] (default) is the paper's single rate, bit for bit. A slow contact block and a fast c (e.g.
[0.1, 1, 5]) keep the weakly excited contact directions from absorbing the paper's 15 s step (F_z error
8.2 -> 0.39 N, z sag 0.29 -> 0.165 m on the engine), but they resolve the near-collinearity of c m g
and S_z z_e by the prior instead of the data: the constant z contact force is then read as a thrust
loss (F_z_hat ~ 0, c biased by ~F_z/(m g)), and the noise-free identification of S_z is lost (the
synthetic tests fail). Hence opt-in, not the default.

Output (eq:SPRLS_thl): F_e_hat = Y_e(chi_hat, dchi_hat) h_l_hat, with chi_hat, dchi_hat from a second
SVF on chi_e(q_meas) (``output_bandwidth``), lag-compensated (exact for a quadratic chi_e(t)). Its
noise reaches F_e_hat through S_c and D_c only.
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from quadmanip_model import compiled
from quadmanip_model.compiled import all_finite
from quadmanip_model.kinematics import Kinematics
from quadmanip_model.regressor import Regressor

from . import compiled_estimator as _compiled_est
from .ftrls import _NO_RATE_SCALE, FTRLS
from .state_filter import FirstOrderChain, StateVariableFilter

try:
    from quadmanip_model.params import ParameterError
except Exception:  # pragma: no cover
    ParameterError = ValueError  # type: ignore[misc,assignment]

__all__ = ['ContactEstimator', 'EstimatorConfig', 'NQ']

NQ = 8
#: ``FTRLS.last_skip_reason`` of a tick the estimator skips before the update (also set by the
#: engine's fused block, quadmanip_bringup.compiled_engine)
SKIP_NONFINITE_MEASUREMENT = 'non-finite measurement'
SKIP_NONFINITE_TARGET = 'tau_dis_hat missing or non-finite'

# name: (default, kind, check) -- every key lives under `estimation.` in the parameter file
_DEFAULTS: dict[str, tuple[Any, str]] = {
    'regression_filter': ('svf', 'str'),
    'svf_bandwidth': (5.0, 'pos'),
    'svf_order': (3, 'int'),
    'output_bandwidth': (10.0, 'pos'),
    'naive_velocity_bandwidth': (100.0, 'pos'),
    'target': ('applied', 'str'),
    'forgetting_mode': ('rate', 'str'),
    'forgetting_period': (1.0e-3, 'pos'),
    'information_floor': (1.0e-6, 'nonneg'),
    'initial_information': (1.0e-2, 'pos'),
    'inertial_parameters': ('none', 'str'),
    'estimate_wind': (True, 'bool'),
    'warmup_time': (2.0, 'nonneg'),
    'input_effectiveness': (True, 'bool'),
    'block_forgetting_scale': ((1.0, 1.0, 1.0), 'scale3'),
}
_CHOICES = {'regression_filter': ('svf', 'naive'), 'target': ('applied', 'dob'),
            'inertial_parameters': ('all', 'gravity', 'none'),
            'forgetting_mode': ('factor', 'rate')}


#: the longest gap ``catch_up`` fills (ticks): the plant's realtime command watchdog (0.05 s) trips
#: after that long, and from then on it applies its failsafe, not the held command that the
#: regression target assumes (quadmanip_control.controller.DOB_CATCH_UP_MAX_GAP gives the evidence)
CATCH_UP_MAX_GAP = 50


class EstimatorConfig:
    """The estimator's settings, read from ``params.estimation`` (schema fields) or, for keys the
    model's schema does not know yet, from ``params.extras['estimation.<key>']``; else the default."""

    def __init__(self, params: Any, **overrides: Any) -> None:
        est = getattr(params, 'estimation', None)
        extras = getattr(params, 'extras', {}) or {}
        self.eta_min = float(getattr(est, 'min_forgetting_factor', 0.8))
        self.gamma_g = float(getattr(est, 'forgetting_gain', 5.0))
        for name, (default, kind) in _DEFAULTS.items():
            key = f'estimation.{name}'
            if name in overrides:
                raw = overrides.pop(name)
            elif est is not None and hasattr(est, name):
                raw = getattr(est, name)
            else:
                raw = extras.get(key, default)
            setattr(self, name, self._check(key, raw, kind, name))
        if overrides:
            raise ParameterError(f'estimation: unknown override(s) {sorted(overrides)}')
        if self.input_effectiveness and self.inertial_parameters != 'none':
            raise ParameterError(
                "parameter 'estimation.input_effectiveness' = true needs 'estimation.inertial_parameters' = "
                f"'none' (got {self.inertial_parameters!r}): with estimated rigid-body parameters the input "
                'scale c is not identifiable (c and the overall scale of h are one direction)')

    @staticmethod
    def _check(key: str, raw: Any, kind: str, name: str) -> Any:
        if kind == 'str':
            if raw not in _CHOICES[name]:
                raise ParameterError(f'parameter {key!r} = {raw!r}: must be one of {_CHOICES[name]}')
            return raw
        if kind == 'scale3':
            try:
                v3 = np.asarray(raw, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                v3 = np.empty(0)
            if isinstance(raw, (str, bool)) or v3.shape != (3,) or not np.all(np.isfinite(v3)) or np.any(v3 < 0.0):
                raise ParameterError(f'parameter {key!r} = {raw!r}: must be 3 finite numbers >= 0 '
                                     '([contact, wind, input_effectiveness])')
            return v3.copy()
        if kind == 'bool':
            if not isinstance(raw, (bool, np.bool_)):
                raise ParameterError(f'parameter {key!r} = {raw!r}: must be true or false')
            return bool(raw)
        if isinstance(raw, bool) or not isinstance(raw, (int, float, np.integer, np.floating)):
            raise ParameterError(f'parameter {key!r} = {raw!r}: must be a number')
        v = float(raw)
        if not math.isfinite(v):
            raise ParameterError(f'parameter {key!r} = {raw!r}: must be finite')
        if kind == 'int':
            if v != int(v) or not 1 <= v <= 6:
                raise ParameterError(f'parameter {key!r} = {raw!r}: must be an integer in 1..6')
            return int(v)
        if kind == 'pos' and not v > 0.0:
            raise ParameterError(f'parameter {key!r} = {raw!r}: must be > 0')
        if kind == 'nonneg' and not v >= 0.0:
            raise ParameterError(f'parameter {key!r} = {raw!r}: must be >= 0')
        return v


class ContactEstimator:
    """FTRLS contact-wrench estimator (eq:reg_tot .. eq:SPRLS_thl) for the full system.

    Outputs after each :meth:`step` (preallocated arrays, overwritten every tick -- copy to keep):
    ``F_e_hat`` (6) [N, N m], ``stiffness`` (6), ``damping`` (6), ``wind`` (4) [N/m^2], ``h`` (n_h),
    ``chi_hat``, ``dchi_hat`` (6) (the states F_e_hat is evaluated at); scalars
    ``forgetting_factor``, ``residual_norm``, ``accepted`` (last FTRLS update), ``skipped``.
    """

    def __init__(self, params: Any, regressor: Optional[Regressor] = None,
                 kinematics: Optional[Kinematics] = None, dt: Optional[float] = None,
                 h0: Optional[np.ndarray] = None, **overrides: Any) -> None:
        self.cfg = cfg = EstimatorConfig(params, **overrides)
        self.dt = float(dt if dt is not None else getattr(params.control, 'dt', 1e-3))
        self.regressor = regressor if regressor is not None else Regressor(params.robot)
        self.kinematics = kinematics if kinematics is not None else Kinematics(params.robot)
        reg = self.regressor
        self.sl_i, self.sl_l, self.sl_w = reg.sl_i, reg.sl_l, reg.sl_w
        # optional column n_h: the target itself, coefficient c = 1 - kappa (kappa: the actuators'
        # effectiveness relative to the nominal B u, e.g. a thrust loss); see the module docstring
        self._n_reg = reg.n_h
        self.n_h = reg.n_h + (1 if cfg.input_effectiveness else 0)

        # initial estimate: nominal rigid-body parameters, no contact, no wind
        if h0 is None:
            h0 = np.zeros(self.n_h)
            h0[self.sl_i] = reg.h_i(params.robot)
        elif h0.size != self.n_h:
            raise ValueError(f'h0 has {h0.size} entries; the estimator has {self.n_h} parameters')
        mask = np.ones(self.n_h, dtype=bool)
        names_i = reg.column_names[self.sl_i]
        if cfg.inertial_parameters == 'none':
            mask[self.sl_i] = False
        elif cfg.inertial_parameters == 'gravity':
            # mass and first moments (the columns gravity acts on): absorb a thrust/mass scale error
            mask[self.sl_i] = [n.split('.')[1].startswith(('m_', 'mc')) or n.split('.')[1] == 'm'
                               for n in names_i]
        mask[self.sl_w] = cfg.estimate_wind
        # per-block forgetting-rate multipliers (module docstring): rigid-body 1, contact, wind, c
        rate_scale = np.ones(self.n_h)
        rate_scale[self.sl_l] = cfg.block_forgetting_scale[0]
        rate_scale[self.sl_w] = cfg.block_forgetting_scale[1]
        if cfg.input_effectiveness:
            rate_scale[self._n_reg] = cfg.block_forgetting_scale[2]
        self.ftrls = FTRLS(self.n_h, cfg.eta_min, cfg.gamma_g, self.dt, cfg.initial_information, h0,
                           mask=mask, mode=cfg.forgetting_mode, forgetting_period=cfg.forgetting_period,
                           floor=cfg.information_floor, rate_scale=rate_scale)

        self._Mn = np.zeros(NQ)
        if cfg.target == 'dob':
            dob = params.control.dob
            self._Mn[[0, 1, 2, 3, 6, 7]] = dob.zeta_nominal_inertia
            self._Mn[[4, 5]] = dob.sigma_nominal_inertia

        # One SVF bank (exact ZOH, one einsum per tick) carries every filtered signal:
        #   [0:8] q, [8:16] target, [16:22] chi_e(q)  at svf_bandwidth   (regression, eq:reg_tot)
        #   [22:28] chi_e(q)                          at output_bandwidth (F_e_hat, eq:SPRLS_thl)
        # Filtering chi_e(q) itself (not J dq) gives s W chi_e = W dchi_e exactly (linear filter).
        if cfg.regression_filter == 'svf' and cfg.svf_order < 3:
            raise ParameterError(f"parameter 'estimation.svf_order' = {cfg.svf_order}: "
                                 'must be >= 3 (the regressor needs a_bar = s^2 W q)')
        order = cfg.svf_order if cfg.regression_filter == 'svf' else 3
        bw = np.empty(28)
        bw[:22] = cfg.svf_bandwidth
        bw[22:] = cfg.output_bandwidth
        self._svf = StateVariableFilter(bw, self.dt, 28, order)
        self._naive = FirstOrderChain(cfg.naive_velocity_bandwidth, self.dt, NQ) \
            if cfg.regression_filter == 'naive' else None

        self._u = np.empty(28)              # inputs of the SVF bank
        self._chi_m = np.zeros(6)           # chi_e(q_meas), Euler angles unwrapped (continuous)
        self._chi_init = False
        self.last_tick: Optional[int] = None   # catch_up_to: the tick of the last computed step
        self.catch_up_max_gap = CATCH_UP_MAX_GAP
        self._Y = np.empty((NQ, self.n_h))
        self._tau_f = np.empty(NQ)
        self.F_e_hat = np.zeros(6)
        self.chi_hat = np.zeros(6)
        self.dchi_hat = np.zeros(6)
        self.stiffness = self.ftrls.h[self.sl_l][:6]   # views into h
        self.damping = self.ftrls.h[self.sl_l][6:]
        self.wind = self.ftrls.h[self.sl_w]
        self.accepted = False
        self.ticks = 0
        #: the compiled normal tick (compiled_estimator.tick); None: the Python path only (numba
        #: missing, QUADMANIP_COMPILED=0, the naive filter, or a core on its Python path)
        self._kernel_static: Optional[tuple] = None
        ft = self.ftrls
        if (compiled.enabled() and self._naive is None and reg._kernel is not None
                and getattr(self.kinematics, '_compiled', False) and ft._compiled):
            from quadmanip_model.kinematics import EULER_SINGULAR_COS, KinematicState
            rk = reg._kernel
            kin = self.kinematics
            svf = self._svf
            self._ks = KinematicState()
            self._kernel_static = (
                cfg.target == 'dob', self._Mn, self._ks.buf, float(kin.L0), float(kin.L1), float(kin.L2),
                float(EULER_SINGULAR_COS), self._chi_m, self._u, svf._Phi, svf._Gam, svf._wq, svf._wv,
                rk[0], rk[1], rk[2], self._Y, self._Y[:, :self._n_reg], rk[3], rk[4], rk[5], rk[6], rk[7], rk[8],
                self._n_reg, self.n_h > self._n_reg, self._tau_f, self.chi_hat, self.dchi_hat, self.stiffness,
                self.damping, self.F_e_hat, self.dt)
            self._kernel_ftrls = (
                ft._Ye, ft._r, ft._g, ft._x, ft.estimated, ft._all,
                math.nan if ft.fixed_eta is None else ft.fixed_eta, ft.eta_min, ft.gamma_g, ft.mode == 'rate',
                ft.forgetting_period, ft.floor, _NO_RATE_SCALE if ft.rate_scale is None else ft.rate_scale,
                ft.max_condition, ft._out)
            self._warm_kernel()

    def _kernel_args(self, q: np.ndarray, tgt: np.ndarray, do_update: bool, x: np.ndarray, xn: np.ndarray,
                     h: np.ndarray, R_inv: np.ndarray, Pn: np.ndarray, chol: np.ndarray) -> tuple:
        return (q, tgt, do_update, x, xn, *self._kernel_static, h, R_inv, Pn, chol, *self._kernel_ftrls)

    def _warm_kernel(self) -> None:
        """Compile or load compiled_estimator.tick now (never in a tick), on copies of the state."""
        args = self._kernel_args(np.zeros(NQ), np.zeros(NQ), True, self._svf.x, self._svf._xn, self.ftrls.h,
                                 self.ftrls.R_inv, self.ftrls._Pn, self.ftrls._chol_n)
        copied = list(compiled.warm_copies(args))
        iY = next(i for i, a in enumerate(args) if a is self._Y)
        copied[iY + 1] = copied[iY][:, :self._n_reg]    # the column view of Y, on the copy (its layout)
        _compiled_est.tick(*copied)

    # ---------------------------------------------------------------- read-only views
    @property
    def h(self) -> np.ndarray:
        return self.ftrls.h

    @property
    def forgetting_factor(self) -> float:
        return self.ftrls.forgetting_factor

    @property
    def residual_norm(self) -> float:
        return self.ftrls.residual_norm

    @property
    def skipped(self) -> int:
        return self.ftrls.skipped

    # ---------------------------------------------------------------- the tick
    def catch_up_to(self, tick: int, q_meas: np.ndarray) -> int:
        """``catch_up`` over the ticks since the one last given here (nothing the first time): for
        callers that know each measurement's tick. Returns the ticks advanced."""
        last, self.last_tick = self.last_tick, int(tick)
        return self.catch_up(q_meas, self.last_tick - last) if last is not None else 0

    def catch_up(self, q_meas: np.ndarray, gap: int, max_ticks: int = 200) -> int:
        """The ``gap - 1`` ticks before this one were not computed (realtime: no DOb output came for
        them). Advance the state-variable filters over them as if they had run: q and chi_e linear
        from the last computed sample to ``q_meas``, the regression target held (the actuators held
        the last command); no FTRLS update (no data). Without it the filters' time base slips by a
        tick per missed tick. At most the last ``max_ticks`` ticks of a gap are filled. Nothing over
        a gap longer than ``catch_up_max_gap`` ticks (default 50, as the DOb stage's: there the
        plant's watchdog had replaced the held command by its failsafe). Call before
        ``step(q_meas, ...)``; returns the ticks advanced."""
        gap = int(gap)
        q1 = np.asarray(q_meas, dtype=float)
        if gap <= 1 or gap > self.catch_up_max_gap or not self._chi_init or q1.shape != (NQ,) or not np.isfinite(q1).all():
            return 0
        u = self._u
        q0 = u[0:8].copy()
        c0 = self._chi_m.copy()
        c1 = np.array(self.kinematics.end_effector(q1), dtype=float)
        c1[3:6] = c0[3:6] + np.mod(c1[3:6] - c0[3:6] + math.pi, 2.0 * math.pi) - math.pi
        first = max(1, gap - int(max_ticks))
        for i in range(first, gap):
            f = i / gap
            u[0:8] = q0 + (q1 - q0) * f
            u[16:22] = c0 + (c1 - c0) * f
            u[22:28] = u[16:22]
            self._svf.step(u)
            if self._naive is not None:
                self._naive.step(u[0:8])
        self._chi_m[:] = u[16:22]
        self.ticks += gap - first
        return gap - first

    def step(self, q_meas: np.ndarray, tau: np.ndarray, tau_dis_hat: Optional[np.ndarray] = None) -> np.ndarray:
        """One tick: q_meas (8) [m, rad], tau (8) applied generalized force B u [N, N m],
        tau_dis_hat (8) the DOb's disturbance estimate (needed for target "dob" only).
        Returns F_e_hat (6) (the preallocated array)."""
        cfg = self.cfg
        if not (all_finite(q_meas) and all_finite(tau)):
            # the filters would be poisoned for ever: hold everything, count as a skipped update
            self.ftrls.skipped += 1
            self.ftrls.last_skip_reason = SKIP_NONFINITE_MEASUREMENT
            self.accepted = False
            return self.F_e_hat
        kin, reg = self.kinematics, self.regressor
        if cfg.target == 'applied':
            tgt = tau
        else:
            if tau_dis_hat is None or not all_finite(tau_dis_hat):
                self.ftrls.skipped += 1
                self.ftrls.last_skip_reason = SKIP_NONFINITE_TARGET
                self.accepted = False
                return self.F_e_hat
            tgt = tau_dis_hat
        if self._kernel_static is not None and self._chi_init and self._svf.initialised:
            # the normal tick in one compiled call (compiled_estimator.tick)
            q = np.ascontiguousarray(q_meas, dtype=np.float64)
            tg = np.ascontiguousarray(tgt, dtype=np.float64)
            if q.shape == (NQ,) and tg.shape == (NQ,):
                ft, svf = self.ftrls, self._svf
                do_update = self.ticks * self.dt >= cfg.warmup_time
                code = _compiled_est.tick(*self._kernel_args(q, tg, do_update, svf.x, svf._xn, ft.h, ft.R_inv,
                                                             ft._Pn, ft._chol_n))
                self.accepted = ft._finish_compiled(code) if do_update else False
                self.ticks += 1
                return self.F_e_hat

        # --- measured task-space pose, Euler angles unwrapped so the filters see no 2 pi jumps
        chi_w = kin.end_effector(q_meas)
        cm = self._chi_m
        if self._chi_init:
            # d = mod(chi_w - cm + pi, 2 pi) - pi on the angles, elementwise on floats (the same
            # operations as numpy's; np.mod and Python's % agree); cm += d
            pi, two_pi = math.pi, 2.0 * math.pi
            w = chi_w.tolist()
            c = cm.tolist()
            cm[:] = (w[0], w[1], w[2], *(ci + ((wi - ci + pi) % two_pi - pi) for wi, ci in zip(w[3:6], c[3:6])))
        else:
            cm[:] = chi_w
            self._chi_init = True

        # --- one step of the SVF bank
        u = self._u
        u[0:8] = q_meas
        u[8:16] = tgt
        u[16:22] = cm
        u[22:28] = cm
        x = self._svf.step(u)

        # --- regression (eq:reg_tot on W-filtered signals, or the naive baseline)
        if self._naive is None:
            qb, vb, ab = x[0, 0:8], x[1, 0:8], x[2, 0:8]
            chi, dchi = x[0, 16:22], x[1, 16:22]
            np.copyto(self._tau_f, x[0, 8:16])
        else:
            self._naive.step(q_meas)
            qb, vb, ab = q_meas, self._naive.dq, self._naive.ddq
            chi, dchi = cm, kin.ee_rate(q_meas, vb)
            np.copyto(self._tau_f, tgt)
        if cfg.target == 'dob':
            self._tau_f += self._Mn * ab
        if self.ticks * self.dt >= cfg.warmup_time:
            # after the SVF's start transient (its initial state assumes constant signals before
            # t = 0, which the dynamics do not satisfy), so that it never enters the estimate
            Y = self._Y
            reg.Y(qb, vb, ab, chi, dchi, out=Y[:, :self._n_reg])
            if self.n_h > self._n_reg:
                Y[:, self._n_reg] = self._tau_f
            self.accepted = self.ftrls.update(Y, self._tau_f)
        else:
            self.accepted = False

        # --- output states: lag-compensated SVF on chi_e (+ the dt/2 delay of the exact ZOH)
        self._svf.compensated(self.chi_hat, self.dchi_hat, slice(22, 28))
        self.chi_hat += (0.5 * self.dt) * self.dchi_hat
        # eq:SPRLS_thl: F_e_hat = Y_e h_l = S_hat chi + D_hat dchi (Y_e = [diag chi, diag dchi])
        np.multiply(self.stiffness, self.chi_hat, out=self.F_e_hat)
        self.F_e_hat += self.damping * self.dchi_hat
        self.ticks += 1
        return self.F_e_hat

    def tau_l_hat(self, q: np.ndarray) -> np.ndarray:
        """eq:SPRLS_thl, first line: tau_l_hat = Y_l h_l_hat = J_chi(q)^T F_e_hat (8,)."""
        return self.kinematics.task_jacobian(q).T @ self.F_e_hat
