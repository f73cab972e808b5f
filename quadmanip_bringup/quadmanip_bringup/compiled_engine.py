"""The engine's nominal ticks, many in one compiled call (numba): ``Engine.run`` without recording,
outages, realtime effects or a per-tick callback.

Why: after sessions of compiling the cores, a tick of the in-process engine was ~37 µs of compiled
arithmetic inside ~80 µs of Python: the stages' input selection and NaN checks, their status
bookkeeping, the plant's step around its kernel, the engine loop, and ~90 ns of argument passing per
array for ~150 kernel arguments a tick (docs/performance.md, "Session 11"). ``run_block`` runs up to
``n`` ticks in one call: for each, the measurement, the reference (``compiled_reference.fill``), the
impedance stage (``compiled_impedance.tick``), the DOb stage (``compiled_dob.tick``), the estimator
(``compiled_estimator.tick``) and the plant's step (``compiled_rhs.latch_input`` and ``rk4_tick``),
the same kernels on the same arrays in the same order as the per-tick Python path, and the
bookkeeping those Python wrappers do (status bits, fault and skip counts, the FTRLS information
matrix swap) in integer counters that ``FusedTicks`` hands back to the Python objects after the
block. The result is therefore bit for bit the per-tick engine's (and so the ROS graph's in lockstep):
quadmanip_bringup/test/test_compiled_engine.py compares every attribute of every core.

What stays in Python: tick 0 (it builds the reference and resets the stages), every tick whose
inputs the NaN policy would have to repair (a non-finite measurement, reference or estimate: the block
stops *before* such a tick and the Python path runs it), the plant's scheduled events (a block ends at
the tick of the next one), and any run with recording, outages, realtime effects or ``on_tick``.
The measurement noise is drawn in Python for the whole block beforehand (``Generator.standard_normal``
of (n, 8): the same stream as n draws of 8); a block that stops early rewinds the generator and redraws
only what its ticks used.

Units: as the cores (m, rad, s, N, N m).
"""
from __future__ import annotations

import math

import numpy as np

from quadmanip_control import compiled_dob as _dob
from quadmanip_control import compiled_impedance as _imp
from quadmanip_control.compiled_reference import fill as _ref_fill
from quadmanip_control.controller import FAULT_DD_NOT_FINITE, FAULT_EULER_SINGULAR, FAULT_U_NOT_FINITE
from quadmanip_estimation import compiled_estimator as _est
from quadmanip_estimation.compiled_ftrls import ACCEPTED, SKIP_REASONS
from quadmanip_estimation.estimator import SKIP_NONFINITE_MEASUREMENT, SKIP_NONFINITE_TARGET
from quadmanip_model.compiled import _finite_1d as _finite  # the NaN policy's check (1-D float64)
from quadmanip_model.compiled import njit
from quadmanip_sim import compiled_rhs as _rhs
from quadmanip_sim.plant import REFINE

#: why ``run_block`` returned (``stop[0]``)
DONE = 0                  # all n ticks run
STOP_INPUT = 1            # before tick stop[1]: a non-finite measurement, reference or estimate
DIVERGED = 2              # in the plant step of tick stop[1]: the state not finite (Plant raises)
TUMBLED = 3               # in the plant step of tick stop[1]: |cos(pitch)| < 1e-3 (Plant raises)
BAD_DD = 4                # ddzeta_des not finite at the DOb stage (impossible: the impedance keeps the last)
BAD_U = 5                 # u not finite at the plant (impossible: the DOb stage falls back to u_safe)

#: rows of the integer counters ``cnt`` (what the Python wrappers would have counted)
C_IMP_FAULTS = 0          # ImpedanceStage.faults
C_IMP_LAST_FAULT = 1      # 0 none, 1 Euler angles singular, 2 ddzeta_des not finite
C_IMP_SINGULAR = 2        # TaskToJoint.singular_count
C_IMP_STATUS = 3          # ImpedanceStage.status of the last tick
C_DOB_FAULTS = 4          # DObStage.faults (u not finite)
C_THRUST_FLOOR = 5        # SigmaReference.thrust_floor_count
C_TILT_LIMIT = 6          # SigmaReference.tilt_limit_count
C_ALLOC_SINGULAR = 7      # Allocator.singular_count
C_DOB_STATUS = 8          # DObStage.status of the last tick
C_EST_TICKS = 9           # ContactEstimator.ticks
C_EST_SKIPPED = 10        # FTRLS.skipped
C_EST_LAST_SKIP = 11      # 0 none; FTRLS code (1..6); 101 non-finite measurement; 102 tau_dis_hat non-finite
C_EST_UPDATES = 12        # FTRLS.updates
C_EST_ACCEPTED = 13       # ContactEstimator.accepted of the last tick (0/1)
C_FTRLS_SWAPS = 14        # accepted updates in the block (the parity of the R_inv / Pn swap)
C_PLANT_TICK = 15         # Plant._tick
C_REFINED = 16            # Plant.refined_ticks
C_EVALS = 17              # RK4.evaluations
C_N_EVALS = 18            # _Forces.n_evals (switching contact, the last tick)
C_N_ACTIVE = 19           # _Forces.n_active
C_T2J_SOLVED = 20         # 1 once a tick of the block ran eq:qdd_des (TaskToJoint.singular, s_min to update)
C_SIZE = 21
EST_NONFINITE_MEASUREMENT = 101
EST_NONFINITE_TARGET = 102
#: ``status_ticks`` has one row per u_status value below this
N_STATUS = 256


@njit(cache=True)
def run_block(n, k0, dt, z, noise_on, std, mean, noise, x, q_meas,
              ref_params, wp_t, wp_x, chi0, ref_out, ref_good,
              imp_args, imp_q, imp_F_good, imp_dds, t2j_x, t2j_out, t2j_dd,
              dob_args, dob_q, dob_q_last, dd, u, tau, tau_dis_hat,
              est_static, est_ftrls, est_x, est_xn, est_dob_target, est_warmup, F_e_hat,
              h, R_inv, Pn, chol_n, chol, ftrls_out, acc_out,
              latch_args, gyro, rhs_ch, rhs_ws, rhs_P, rhs_counts, substeps, refine, switching, x_start,
              status_damped, status_hold, status_propagated, cnt, status_ticks, stop):
    """Up to ``n`` ticks k0, k0 + 1, ... of ``Engine.run`` (nominal path). ``z`` (n, 8) standard
    normals (row j: the noise drawn after tick k0 + j's step); ``x`` the plant state (16,);
    ``q_meas`` (8,) scratch for the measurement, ``ref_out`` (3, 6) for the reference, ``ref_good``
    (3, 6) the last reference used. The ``*_args`` tuples are the stages' own kernel
    arguments (``ImpedanceStage._kernel_args``, ``DObStage._kernel_args``, the estimator's static and
    FTRLS parts, ``Plant._latch_args``); h ... chol are the FTRLS arrays in the order the estimator
    passes them (``chol`` the factor not passed, swapped with ``chol_n`` on each accepted update);
    ``ftrls_out`` the FTRLS kernel's [eta, beta, |r|^2] (the last element of ``est_ftrls``), copied into
    ``acc_out`` on each accepted update; u, tau, tau_dis_hat the DOb stage's outputs (arrays inside
    ``dob_args``). ``cnt`` (C_SIZE,) int64: C_EST_TICKS and C_PLANT_TICK hold the absolute counts on entry, the other counters start at 0.
    Writes ``stop`` = [reason, tick] and returns the number of ticks completed."""
    stop[0] = DONE
    stop[1] = k0 + n
    for j in range(n):
        k = k0 + j
        # 1. the measurement y_k = q(t_k) + n_k; 2. the reference at t_k
        for i in range(8):
            q_meas[i] = x[i] + noise[i]
        _ref_fill(k * dt, ref_params, wp_t, wp_x, chi0, ref_out)
        chi_r, dchi_r, ddchi_r = ref_out[0], ref_out[1], ref_out[2]
        if not (_finite(q_meas) and _finite(chi_r) and _finite(dchi_r) and _finite(ddchi_r)
                and _finite(F_e_hat)):
            stop[0] = STOP_INPUT
            stop[1] = k
            return j
        for r in range(3):
            for i in range(6):
                ref_good[r, i] = ref_out[r, i]
        # 3. impedance (ImpedanceStage.step: sanitised q, the reference and F_e_hat of tick k-1)
        for i in range(8):
            imp_q[i] = q_meas[i]
        for i in range(6):
            imp_F_good[i] = F_e_hat[i]
        code = _imp.tick(chi_r, dchi_r, ddchi_r, imp_F_good, imp_dds, *imp_args)
        if code == _imp.EULER_SINGULAR:
            cnt[C_IMP_FAULTS] += 1
            cnt[C_IMP_LAST_FAULT] = 1
            acc_status = status_hold
        else:
            acc_status = 0
            cnt[C_T2J_SOLVED] = 1
            if t2j_out[0] != 0.0:
                cnt[C_IMP_SINGULAR] += 1
                acc_status |= status_damped
            for i in range(6):
                t2j_dd[i] = t2j_x[i]
            if code == _imp.NOT_FINITE:
                cnt[C_IMP_FAULTS] += 1
                cnt[C_IMP_LAST_FAULT] = 2
                acc_status |= status_hold
        cnt[C_IMP_STATUS] = acc_status
        # 4. DOb (DObStage.step, the compiled normal tick)
        for i in range(8):
            dob_q[i] = q_meas[i]
            dob_q_last[i] = q_meas[i]
        if not _finite(dd):
            stop[0] = BAD_DD
            stop[1] = k
            return j
        flags = _dob.tick(dob_q, dd, *dob_args)
        dob_status = 0
        if flags & _dob.THRUST_FLOOR:
            cnt[C_THRUST_FLOOR] += 1
        if flags & _dob.TILT_LIMIT:
            cnt[C_TILT_LIMIT] += 1
        if flags & _dob.SINGULAR:
            cnt[C_ALLOC_SINGULAR] += 1
        if flags & _dob.U_NOT_FINITE:
            cnt[C_DOB_FAULTS] += 1
            dob_status = status_hold
        cnt[C_DOB_STATUS] = dob_status
        u_status = dob_status | (acc_status & status_propagated)
        status_ticks[u_status] += 1
        # 5. FTRLS (ContactEstimator.step, the compiled normal tick)
        tgt = tau_dis_hat if est_dob_target else tau
        if not _finite(tau):
            cnt[C_EST_SKIPPED] += 1
            cnt[C_EST_LAST_SKIP] = EST_NONFINITE_MEASUREMENT
            cnt[C_EST_ACCEPTED] = 0
        elif est_dob_target and not _finite(tau_dis_hat):
            cnt[C_EST_SKIPPED] += 1
            cnt[C_EST_LAST_SKIP] = EST_NONFINITE_TARGET
            cnt[C_EST_ACCEPTED] = 0
        else:
            do_update = cnt[C_EST_TICKS] * dt >= est_warmup
            ecode = _est.tick(q_meas, tgt, do_update, est_x, est_xn, *est_static, h, R_inv, Pn, chol_n,
                              *est_ftrls)
            cnt[C_EST_ACCEPTED] = 0
            if do_update:
                if ecode == ACCEPTED:
                    R_inv, Pn = Pn, R_inv
                    chol, chol_n = chol_n, chol
                    cnt[C_FTRLS_SWAPS] += 1
                    cnt[C_EST_UPDATES] += 1
                    cnt[C_EST_ACCEPTED] = 1
                    for i in range(acc_out.shape[0]):
                        acc_out[i] = ftrls_out[i]
                else:
                    cnt[C_EST_SKIPPED] += 1
                    cnt[C_EST_LAST_SKIP] = ecode
            cnt[C_EST_TICKS] += 1
        # 6. plant (Plant.step with the compiled latch and RK4 tick)
        if not _finite(u):
            stop[0] = BAD_U
            stop[1] = k
            return j
        _rhs.latch_input(u, gyro, *latch_args)
        if switching:
            for i in range(x.shape[0]):
                x_start[i] = x[i]
            cnt[C_N_EVALS] = 0
            cnt[C_N_ACTIVE] = 0
        rhs_counts[0] = 0
        rhs_counts[1] = 0
        _rhs.rk4_tick(rhs_ch, rhs_ws, rhs_P, x, dt, substeps, rhs_counts)
        cnt[C_EVALS] += 4 * substeps
        if switching:
            cnt[C_N_EVALS] += rhs_counts[0]
            cnt[C_N_ACTIVE] += rhs_counts[1]
            if 0 < cnt[C_N_ACTIVE] < cnt[C_N_EVALS]:
                for i in range(x.shape[0]):
                    x[i] = x_start[i]
                rhs_counts[0] = 0
                rhs_counts[1] = 0
                _rhs.rk4_tick(rhs_ch, rhs_ws, rhs_P, x, dt, substeps * refine, rhs_counts)
                cnt[C_EVALS] += 4 * substeps * refine
                cnt[C_N_EVALS] += rhs_counts[0]
                cnt[C_N_ACTIVE] += rhs_counts[1]
                cnt[C_REFINED] += 1
        if not _finite(x):
            stop[0] = DIVERGED
            stop[1] = k
            return j
        if abs(math.cos(x[4])) < 1e-3:
            stop[0] = TUMBLED
            stop[1] = k
            return j
        cnt[C_PLANT_TICK] += 1
        if noise_on:
            for i in range(8):
                noise[i] = z[j, i] * std[i]
                noise[i] += mean[i]
    return n


# ---------------------------------------------------------------------------------------- Python side
_IMP_FAULTS = {1: FAULT_EULER_SINGULAR, 2: FAULT_DD_NOT_FINITE}
_EST_SKIPS = {**SKIP_REASONS, EST_NONFINITE_MEASUREMENT: SKIP_NONFINITE_MEASUREMENT,
              EST_NONFINITE_TARGET: SKIP_NONFINITE_TARGET}


class FusedTicks:
    """``run_block`` bound to one engine's cores: the arrays they own, passed once per block, and the
    bookkeeping handed back to them after it. Build with ``FusedTicks.bind`` (None when a core has no
    compiled kernel, e.g. ``QUADMANIP_COMPILED=0``); ``ready()`` says whether the stages are past the
    states only their Python paths handle (not primed yet); ``run(k, n, gen)`` flies ticks k .. k + n - 1
    or fewer and returns how many; ``warm()`` loads the kernel."""

    BLOCK = 1000          # ticks per call at most (the engine shows progress between calls)

    def __init__(self, plant, ctrl, est):
        from quadmanip_model.supervision import STATUS_DAMPED, STATUS_HOLD, STATUS_PROPAGATED
        self.plant, self.ctrl, self.est = plant, ctrl, est
        imp = ctrl.impedance
        self._q_meas = np.zeros(8)
        self._ref_out = np.zeros((3, 6))
        self._ref_good = np.zeros((3, 6))
        self._acc_out = np.zeros(3)
        self._cnt = np.zeros(C_SIZE, dtype=np.int64)
        self._status_ticks = np.zeros(N_STATUS, dtype=np.int64)
        self._stop = np.zeros(2, dtype=np.int64)
        self._status = (STATUS_DAMPED, STATUS_HOLD, STATUS_PROPAGATED)
        self._dds = imp._dds_in if imp.cfg.sigma_mode == 'smoothed' else imp._zero2
        self._dob_target = est.cfg.target == 'dob'
        self._warmup = float(est.cfg.warmup_time)
        self._refine = int(REFINE)
        ch, ws, P, counts = plant._tick_kernel
        self._rhs = (ch, ws, P, counts)

    @classmethod
    def bind(cls, plant, ctrl, est) -> "FusedTicks | None":
        imp, dob = ctrl.impedance, ctrl.dob
        if (imp._kernel_args is None or dob._kernel_args is None or est._kernel_static is None
                or plant._tick_kernel is None or plant._latch_args is None
                or (plant.sensor.random and not isinstance(plant.sensor.rng, np.random.Generator))):
            return None
        return cls(plant, ctrl, est)

    def warm(self) -> None:
        """Compile ``run_block`` or load it from numba's cache now (zero ticks: nothing changes), so
        that a timed run does not pay for it at its first block."""
        self._call(0, 0, np.zeros((0, 8)), np.zeros(16), np.zeros(2), np.zeros((2, 3)), np.zeros(6))

    def _call(self, n, k, z, ref_params, wp_t, wp_x, chi0) -> int:
        plant, imp, dob, est = self.plant, self.ctrl.impedance, self.ctrl.dob, self.est
        ft, f, sensor, t2j = est.ftrls, plant._forces, plant.sensor, imp.t2j
        ch, ws, P, counts = self._rhs
        return run_block(
            n, k, plant.dt, z, sensor.random, sensor.std, sensor.mean, sensor.noise,
            plant._x, self._q_meas,
            ref_params, wp_t, wp_x, chi0, self._ref_out, self._ref_good,
            imp._kernel_args, imp.q, imp._F_good, self._dds, t2j._x, t2j._out, t2j.ddzeta_des,
            dob._kernel_args, dob.q, dob.q_last, imp.ddzeta_des, dob.u, dob.tau, dob.tau_dis_hat,
            est._kernel_static, est._kernel_ftrls, est._svf.x, est._svf._xn, self._dob_target, self._warmup,
            est.F_e_hat, ft.h, ft.R_inv, ft._Pn, ft._chol_n, ft._chol, ft._out, self._acc_out,
            plant._latch_args, bool(f.gyro), ch, ws, P, counts, plant.substeps, self._refine, bool(f.switching),
            plant._x_start, *self._status, self._cnt, self._status_ticks, self._stop)

    def ready(self) -> bool:
        """The stages would all take their compiled normal tick now (primed filters, initialised
        estimator)."""
        imp, dob, est = self.ctrl.impedance, self.ctrl.dob, self.est
        return (imp._primed and imp.vf._primed and imp.vf_quad._primed and dob._primed
                and dob.zeta_dob._vf._primed and dob.sigma_dob._vf._primed and est._chi_init
                and est._svf.initialised)

    def run(self, k: int, n: int, gen) -> tuple[int, int]:
        """Ticks k .. at most k + n - 1 (n >= 1; at most BLOCK, not past the plant's next event) with
        the reference ``gen`` (a compiled ``HelixQuinticReference``). Returns (ticks done, stop
        reason); DIVERGED / TUMBLED raise FloatingPointError as ``Plant.step`` does, after the state
        is handed back."""
        if not getattr(gen, '_compiled', False):
            raise TypeError(f'fused ticks need a compiled HelixQuinticReference, got {type(gen).__name__}')
        plant, sensor = self.plant, self.plant.sensor
        nxt = plant.schedule.next_tick
        if nxt != -1:
            n = min(n, nxt - plant._tick)
        n = max(1, min(n, self.BLOCK))
        rng_state = None
        if sensor.random:
            rng_state = sensor.rng.bit_generator.state
            z = sensor.rng.standard_normal((n, 8))
        else:
            z = np.zeros((0, 8))
        cnt = self._cnt
        cnt[:] = 0
        cnt[C_EST_TICKS] = self.est.ticks
        cnt[C_PLANT_TICK] = plant._tick
        self._status_ticks[:] = 0
        _rhs.pack(plant._forces, self._rhs[2])      # the held inputs in force (an event may have changed them)
        done = self._call(n, k, z, gen._kparams, gen.wp_t, gen.wp_x, gen.chi0)
        reason = int(self._stop[0])
        if rng_state is not None and done < n:      # rewind: only the rows of the completed ticks drawn
            sensor.rng.bit_generator.state = rng_state
            if done:
                sensor.rng.standard_normal((done, 8))
        self._hand_back(done, z)
        if reason in (DIVERGED, TUMBLED):
            plant.check_state()             # raises Plant.step's error on the same state
            raise AssertionError(f'run_block stopped with reason {reason}, the state passes check_state')
        if reason in (BAD_DD, BAD_U):
            raise RuntimeError(f'fused engine tick {int(self._stop[1])}: '
                               f'{"ddzeta_des" if reason == BAD_DD else "u"} not finite, which the stages '
                               'never hand on (a bug): run with fused=False to get the per-tick path')
        return done, reason

    def status_ticks(self) -> dict[int, int]:
        """u_status -> ticks of the last block."""
        return {int(s): int(c) for s, c in enumerate(self._status_ticks) if c}

    def _hand_back(self, done: int, z: np.ndarray) -> None:
        """The Python objects' bookkeeping after a block (what their step methods would have set)."""
        c = self._cnt.tolist()
        plant, imp, dob, est = self.plant, self.ctrl.impedance, self.ctrl.dob, self.est
        ft, f, t2j = est.ftrls, plant._forces, imp.t2j
        # impedance
        imp.faults += c[C_IMP_FAULTS]
        if c[C_IMP_LAST_FAULT]:
            imp.last_fault = _IMP_FAULTS[c[C_IMP_LAST_FAULT]]
        t2j.singular_count += c[C_IMP_SINGULAR]
        if c[C_T2J_SOLVED]:
            t2j.singular = t2j._out[0] != 0.0
            t2j.s_min = float(t2j._out[1])
        if done:
            imp.status = c[C_IMP_STATUS]
            g = self._ref_good
            imp._ref_good = (g[0].copy(), g[1].copy(), g[2].copy())
        # DOb
        dob.faults += c[C_DOB_FAULTS]
        if c[C_DOB_FAULTS]:
            dob.last_fault = FAULT_U_NOT_FINITE
        dob.sigma_ref.thrust_floor_count += c[C_THRUST_FLOOR]
        dob.sigma_ref.tilt_limit_count += c[C_TILT_LIMIT]
        dob.alloc.singular_count += c[C_ALLOC_SINGULAR]
        if done:
            dob.status = c[C_DOB_STATUS]
            dob.holding = False
        # estimator and FTRLS
        est.ticks = c[C_EST_TICKS]
        ft.skipped += c[C_EST_SKIPPED]
        if c[C_EST_LAST_SKIP]:
            code = c[C_EST_LAST_SKIP]
            ft.last_skip_reason = _EST_SKIPS[code]
        if c[C_FTRLS_SWAPS] % 2:
            ft.R_inv, ft._Pn = ft._Pn, ft.R_inv
            ft._chol, ft._chol_n = ft._chol_n, ft._chol
        if c[C_EST_UPDATES]:
            ft.updates += c[C_EST_UPDATES]
            ft._chol_ok = True
            eta, beta, rn2 = self._acc_out.tolist()
            ft.forgetting_factor = eta
            ft.forgetting_rate = beta
            ft.residual_norm = math.sqrt(rn2)
        if done:
            est.accepted = bool(c[C_EST_ACCEPTED])
        # plant
        plant._tick = c[C_PLANT_TICK]
        plant._truth_tick = -1
        plant.refined_ticks += c[C_REFINED]
        plant._rk4.evaluations += c[C_EVALS]
        if f.switching and done:
            f.n_evals = c[C_N_EVALS]
            f.n_active = c[C_N_ACTIVE]
        f._h = float(self._rhs[2][_rhs.P_H])
        f._wBl = f._wB.tolist()
        if plant.sensor.random and done:
            plant.sensor._z[:] = z[done - 1]
        sch = plant.schedule
        if sch.next_tick != -1 and sch.next_tick <= plant._tick:
            # the block ended at an event's tick (``run`` cuts it there): applied as Plant.step does. The
            # tick's noise is drawn already (Plant.step draws it after the events): no event kind
            # touches the sensor or its generator
            plant._apply_events()
