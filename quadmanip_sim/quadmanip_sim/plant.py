"""The simulated plant: eq:dyn_gen integrated at the 1 kHz tick, with actuators, sensors, wind,
contact and the scheduled events of a scenario. Pure numpy + Pinocchio (via quadmanip_model), no rclpy.

Forward dynamics (eq:dyn_gen, sign convention of docs/design.md)::

    s_M (M(q) ddq + C(q, dq) dq + G(q)) + tau_w(q) + tau_l(q, dq) = B(q) u_applied + tau_gyro(q, dq, u_applied)

* ``M, C, G`` -- ``quadmanip_model.dynamics.Dynamics`` (Pinocchio ABA); ``s_M`` the inertia scale of
  the uncertainty step (1 nominal, 1.1 after it), applied to every rigid-body mass and inertia, so M, C
  and G scale together and ``ddq = ABA(q, dq, tau / s_M)`` exactly;
* ``B`` and ``tau_gyro`` -- ``quadmanip_model.input_map.InputMap`` (eq:N, eq:H);
* ``u_applied = s_N * clip(u)`` -- :mod:`quadmanip_sim.actuators` (saturation counted; s_N the losses);
* ``tau_w = -[F_w; 0]`` with ``F_w = [F_wx, F_wy, 0]`` of eq:Fwxy at the base CoM
  (``quadmanip_model.environment.Wind.generalized``);
* ``tau_l = J_chi(q)^T F_e`` with ``F_e`` the contact wrench of eq:Tl (``LinearContact``) or of the
  unilateral ``SurfaceContact`` at ``(chi_e, dchi_e = J_chi dq)`` (``quadmanip_model.kinematics``).

One tick: the command is latched (zero-order hold), the state ``x = [q; dq]`` is advanced by dt with
``substeps`` classic RK4 steps (:mod:`quadmanip_sim.integrator`), the tick counter moves on, the events
due at the new tick are applied, and the measurement noise of the new tick is drawn. A tick in which a
unilateral surface contact switches on or off (some RK4 stages in contact, some not) is re-integrated
from its start with ``REFINE`` times the substeps (counted in ``refined_ticks``).

The right-hand side is evaluated in one pass (``_Forces.external``: one Pinocchio frame-Jacobian call
and scalar formulas for eq:Rb, eq:Tb, eq:H, eq:Fwxy), about 13x cheaper than calling the public model
API term by term; ``_Forces.external_reference`` is that term-by-term sum and the tests hold the two
equal to 1e-12.

Scenario dict: the ``plant`` section of a scenario (or a whole scenario, whose ``plant`` section is
then used). Plain data; an unknown key raises ScenarioError (a typo must not pass silently):

* ``start_position`` (3) [m], default [0, 0, 1]; ``start_yaw`` [rad], default 0: the default initial
  state is hover there, level, arm extended (theta1 = theta2 = 0, hanging along -z_b), at rest;
* ``q0`` (8), ``dq0`` (8): an explicit initial state instead (``reset`` arguments override both);
* ``substeps`` (int >= 1), default :data:`DEFAULT_SUBSTEPS` (docs/deviations.md, "Simulator");
* ``noise`` (bool), default true: false gives noise-free measurements (mean 0, std 0);
* ``events`` (list): see :mod:`quadmanip_sim.events`.

Time of tick k is ``t = k dt`` (integer tick, no accumulated rounding), dt = 1 / ``sensors.rate``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pinocchio as pin

from quadmanip_model import compiled
from quadmanip_model.dynamics import Dynamics
from quadmanip_model.environment import LinearContact, SurfaceContact, Wind
from quadmanip_model.input_map import InputMap
from quadmanip_model.kinematics import Kinematics, euler_rate_matrix_inv, zyx_from_rot

from . import compiled_rhs
from .actuators import Actuators
from .events import Event, EventSchedule, ScenarioError, _fail
from .integrator import RK4
from .sensors import PositionSensor

NQ: int = 8
NX: int = 2 * NQ
NU: int = 6
DEFAULT_SUBSTEPS: int = 1
"""RK4 substeps per 1 ms tick. One is enough for the smooth models (wind, eq:Tl): over a 2 s open-loop
flight the largest q error against 32 substeps is 1.1e-10 (m or rad), 7 orders of magnitude below the
5e-3 sensor noise; errors fall by 16 per halving (docs/deviations.md, ``python -m quadmanip_sim.convergence``)."""
REFINE: int = 16
"""Substep multiplier for a tick in which a switching (surface) contact turns on or off."""
DEFAULT_START_POSITION: tuple[float, float, float] = (0.0, 0.0, 1.0)
SCENARIO_KEYS: tuple[str, ...] = ('start_position', 'start_yaw', 'q0', 'dq0', 'substeps', 'noise', 'events')


@dataclass(frozen=True)
class Truth:
    """Ground truth at the instant t of tick k (fresh arrays; SI units).

    The command reported is the one held at t (the last ``step`` input; zeros after ``reset``), as the
    actuators apply it under the model in force from t on; ``ddq`` is the acceleration at t under that
    held command and model, so that eq:dyn_gen holds exactly for the reported tuple
    ``inertia_scale (M ddq + C dq + G) + tau_w + tau_l = B u_applied + tau_gyro`` (inertia_mode 'all';
    ``inertia_scale M ddq + C dq + G + ...`` for 'mass_matrix').
    """

    t: float                    #: [s]
    tick: int                   #: k
    q: np.ndarray               #: (8,) [m, rad]
    dq: np.ndarray              #: (8,) [m/s, rad/s]
    ddq: np.ndarray             #: (8,) [m/s^2, rad/s^2]
    chi_e: np.ndarray           #: (6,) end-effector pose [m, rad] (ZYX)
    dchi_e: np.ndarray          #: (6,) its rate
    F_e: np.ndarray             #: (6,) wrench the end-effector exerts on the environment (eq:Tl) [N, N m]
    tau_l: np.ndarray           #: (8,) J_chi^T F_e
    F_w: np.ndarray             #: (3,) wind force on the base, world (eq:Fwxy) [N]
    tau_w: np.ndarray           #: (8,) -[F_w; 0]
    tau_gyro: np.ndarray        #: (8,) rotor gyroscopic generalized force
    u_command: np.ndarray       #: (6,) held command as received
    u_applied: np.ndarray       #: (6,) after clipping and losses
    clip_low: np.ndarray        #: (6,) int, ticks clipped at the lower limit, per actuator
    clip_high: np.ndarray       #: (6,) int, ticks clipped at the upper limit
    inertia_scale: float        #: s_M of the uncertainty step
    inertia_mode: str           #: 'all' (M, C, G scaled) | 'mass_matrix' (M only)
    actuator_scale: np.ndarray  #: (6,) s_N
    contact_model: str          #: 'linear' | 'surface' | 'none'
    wind_enabled: bool


def _state_vector(key: str, value: Any) -> np.ndarray:
    try:
        v = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise _fail(key, value, f'must be a list of {NQ} numbers') from None
    if v.shape != (NQ,) or not np.all(np.isfinite(v)):
        raise _fail(key, value, f'must be {NQ} finite numbers')
    return v


class _Forces:
    """Right-hand side of eq:dyn_gen for the integrator, with its current (piecewise constant) inputs.

    Holds the model objects and, for the current tick, the applied input ``u`` (a reference to the
    actuators' buffer), the inertia scale, the wind and the contact model. Work arrays are reused.

    Fast path (``external``): one Pinocchio frame-Jacobian pass on a private ``Data`` gives p_e, R_e and
    the geometric Jacobian J_v of the end-effector frame of ``Dynamics.model``; chi_e = [p_e, ZYX(R_e)],
    J_chi = blkdiag(I3, T(Phi_e)^-1) J_v (eq:xedot). The input enters through the body wrench
    ``InputMap.body_wrench(u)`` (= P N u, computed once per tick since u is held): B u = [R_b F_B;
    T_b^T R_b M_B; tau_m] (eq:H). Rotor gyroscopics: with h = Ir sum_j spin_j Omega_j (held per tick)
    the world torque is -omega_b x (h z_b), mapped by T_b^T. ``external_reference`` evaluates the same
    sum through the public model API (InputMap.B, rotor_gyro, Wind.generalized, Kinematics); the tests
    hold the two equal to round-off.
    """

    def __init__(self, dyn: Dynamics, imap: InputMap, kin: Kinematics, u: np.ndarray) -> None:
        self.dyn = dyn
        self.imap = imap
        self.kin = kin
        self.u = u
        self.inertia_scale: float = 1.0
        self.inertia_mode: str = 'all'
        self._wind: Wind | None = None
        self._wind_coeff: list[float] = [0.0] * 4
        self.contact: Any = None
        self.switching: bool = False
        """True for a contact whose force switches on and off (the unilateral surface)."""
        self.n_evals: int = 0
        self.n_active: int = 0
        self.gyro: bool = True
        self._model = dyn.model
        self._kdata = dyn.model.createData()
        self._fid = dyn.ee_frame_id
        self._lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self._Ir = float(imap.robot.rotors.inertia)
        self._spin = np.asarray(imap.robot.rotors.spin, dtype=float)
        self._wB = np.zeros(NQ)          # body wrench of the held input [F_B, M_B, tau_m]
        self._wBl: list[float] = [0.0] * NQ
        self._h = 0.0                    # rotor angular momentum along z_b [kg m^2/s]
        self._tau = np.zeros(NQ)
        self._gyro = np.zeros(3)
        self._chi = np.zeros(6)
        self._dchi = np.zeros(6)
        self._Jchi = np.zeros((6, NQ))
        self._tmp8 = np.zeros(NQ)
        self._F = np.zeros(6)

    @property
    def wind(self) -> Wind | None:
        """The wind model in force (None: no wind)."""
        return self._wind

    @wind.setter
    def wind(self, wind: Wind | None) -> None:
        self._wind = wind
        self._wind_coeff = [0.0] * 4 if wind is None else [float(c) for c in wind.coefficients()]

    def set_input(self) -> None:
        """Latch the per-tick quantities of the held input ``u`` (call after every change of u)."""
        self._wB[:] = self.imap.body_wrench(self.u)
        self._wBl = self._wB.tolist()
        self._h = self._Ir * float(self._spin @ self.imap.rotor_speeds(self.u)) if self.gyro else 0.0

    def external(self, q: np.ndarray, dq: np.ndarray, rec: Mapping[str, np.ndarray] | None = None
                 ) -> np.ndarray:
        """Total generalized force on the right of ``M ddq = tau - C dq - G`` before the inertia
        scale: ``B u + tau_gyro - tau_w - tau_l`` (8,). With ``rec`` (truth buffers) also record the
        individual terms.

        The base terms are evaluated on Python floats (3x3 numpy products cost more in call overhead
        than in arithmetic): R_b of eq:Rb, T_b of eq:Tb, B u = [R_b F_B; T_b^T R_b M_B; tau_m] (eq:H),
        omega_b = T_b dPhi_b, F_w of eq:Fwxy.
        """
        tau = self._tau
        fx, fy, fz, mx, my, mz, t1, t2 = self._wBl
        _, _, z, psi, th, ph = q.tolist()[:6]
        cps, sps = math.cos(psi), math.sin(psi)
        cth, sth = math.cos(th), math.sin(th)
        cph, sph = math.cos(ph), math.sin(ph)
        # R_b = Rz(psi) Ry(theta) Rx(phi)  (eq:Rb)
        r00, r01, r02 = cps * cth, cps * sth * sph - sps * cph, cps * sth * cph + sps * sph
        r10, r11, r12 = sps * cth, sps * sth * sph + cps * cph, sps * sth * cph - cps * sph
        r20, r21, r22 = -sth, cth * sph, cth * cph
        # body force and moment in world axes
        Fx = r00 * fx + r01 * fy + r02 * fz
        Fy = r10 * fx + r11 * fy + r12 * fz
        Fz = r20 * fx + r21 * fy + r22 * fz
        Mx = r00 * mx + r01 * my + r02 * mz
        My = r10 * mx + r11 * my + r12 * mz
        Mz = r20 * mx + r21 * my + r22 * mz
        h = self._h
        gx = gy = gz = 0.0
        if h != 0.0:
            # omega_b = T_b dPhi_b (eq:Tb), world axes; gyroscopic torque -omega_b x (h z_b)
            dpsi, dth, dph = dq.tolist()[3:6]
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
        if self.wind is not None:
            # eq:Fwxy on the base CoM: tau_w = -[F_w; 0] on the left of eq:dyn_gen
            cw = self._wind_coeff
            z2 = z * z
            Fwx = z2 * (cw[0] * sth + cw[1] * cth)
            Fwy = z2 * (cw[2] * sph + cw[3] * cph)
            Fx += Fwx
            Fy += Fwy
        else:
            Fwx = Fwy = 0.0
        tau[0] = Fx
        tau[1] = Fy
        tau[2] = Fz
        # T_b^T (world moment): T_b = [[0, -s psi, c psi c th], [0, c psi, s psi c th], [1, 0, -s th]]
        tau[3] = Mz
        tau[4] = -sps * Mx + cps * My
        tau[5] = cps * cth * Mx + sps * cth * My - sth * Mz
        tau[6] = t1
        tau[7] = t2
        if rec is not None:
            g = rec['tau_gyro']
            g[:] = 0.0
            g[3] = gz
            g[4] = -sps * gx + cps * gy
            g[5] = cps * cth * gx + sps * cth * gy - sth * gz
            rec['F_w'][:] = (Fwx, Fwy, 0.0)
            rec['tau_w'][:] = 0.0
            rec['tau_w'][0:2] = (-Fwx, -Fwy)
        if self.contact is not None or rec is not None:
            Jv = pin.computeFrameJacobian(self._model, self._kdata, q, self._fid, self._lwa)
            oMf = self._kdata.oMf[self._fid]
            chi = self._chi
            chi[0:3] = oMf.translation                       # eq:pe
            chi[3:6] = zyx_from_rot(oMf.rotation)            # eq:Re_cpct, ZYX
            J = self._Jchi
            J[0:3] = Jv[0:3]
            np.dot(euler_rate_matrix_inv(chi[3], chi[4]), Jv[3:6], out=J[3:6])   # eq:xedot
            np.dot(J, dq, out=self._dchi)
            if self.contact is not None:
                F = self.contact.wrench(chi, self._dchi, out=self._F)   # eq:Tl (or the unilateral surface)
                if self.switching:
                    self.n_evals += 1
                    if F.any():
                        self.n_active += 1
                np.dot(J.T, F, out=self._tmp8)               # tau_l = J_chi^T F_e
                tau -= self._tmp8
            if rec is not None:
                rec['chi_e'][:] = chi
                rec['dchi_e'][:] = self._dchi
                if self.contact is not None:
                    rec['F_e'][:] = F
                    rec['tau_l'][:] = self._tmp8
                else:
                    rec['F_e'][:] = 0.0
                    rec['tau_l'][:] = 0.0
        return tau

    def external_reference(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """``external`` through the public quadmanip_model API (slow; for the tests)."""
        tau = self.imap.B(q) @ self.u
        if self.gyro:
            tau = tau + self.imap.rotor_gyro(q, dq, self.u)
        if self.wind is not None:
            tau = tau - self.wind.generalized(q)
        if self.contact is not None:
            J = self.kin.task_jacobian(q)
            F = self.contact.wrench(self.kin.end_effector(q), self.kin.ee_rate(q, dq))
            tau = tau - J.T @ F
        return tau

    def accel(self, q: np.ndarray, dq: np.ndarray, rec: Mapping[str, np.ndarray] | None = None
              ) -> np.ndarray:
        """ddq (8,) of eq:dyn_gen under the inertia scale s_M.

        ``inertia_mode == 'all'`` (default): every rigid-body mass and inertia scaled, so
        s_M (M ddq + C dq + G) = tau and ddq = ABA(q, dq, tau / s_M) exactly.
        ``'mass_matrix'``: the literal reading, s_M M ddq + C dq + G = tau, ddq = ABA(q, dq, tau) / s_M
        (``Dynamics.forward_mass_scaled``).
        """
        tau = self.external(q, dq, rec)
        s = self.inertia_scale
        if s == 1.0:
            return self.dyn.forward(q, dq, tau)
        if self.inertia_mode == 'all':
            tau /= s
            return self.dyn.forward(q, dq, tau)
        return self.dyn.forward_mass_scaled(q, dq, tau, s)

    def __call__(self, x: np.ndarray, out: np.ndarray) -> None:
        """dx/dt for x = [q; dq] (the integrator's ``f(x, out)``)."""
        q = x[:NQ]
        dq = x[NQ:]
        out[:NQ] = dq
        out[NQ:] = self.accel(q, dq)


class Plant:
    """The simulated quadrotor-manipulator (see the module docstring).

    Args:
        params: ``quadmanip_model.params.Params``.
        scenario: scenario dict (module docstring); None for the defaults.
        rng: seeded ``numpy.random.Generator`` for the measurement noise (required unless the noise
            is off). The plant draws one (8,) sample per tick from it and nothing else; ``reset`` does
            not re-seed it (the caller owns the stream).

    Raises ScenarioError (a ValueError) for a malformed scenario.
    """

    def __init__(self, params: Any, scenario: Mapping[str, Any] | None = None,
                 rng: np.random.Generator | None = None) -> None:
        scenario = {} if scenario is None else scenario
        if not isinstance(scenario, Mapping):
            raise _fail('scenario', scenario, 'must be a mapping')
        if isinstance(scenario.get('plant'), Mapping):      # a whole scenario: take its plant section
            scenario = scenario['plant']
        unknown = sorted(set(scenario) - set(SCENARIO_KEYS))
        if unknown:
            raise _fail(f'scenario.{unknown[0]}', scenario[unknown[0]],
                        f'unknown plant scenario key; allowed {SCENARIO_KEYS}')
        self.params = params
        self.scenario = scenario
        robot = params.robot
        self.dt: float = 1.0 / float(params.sensors.rate)

        # --- scenario ---
        substeps = scenario.get('substeps', DEFAULT_SUBSTEPS)
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise _fail('scenario.substeps', substeps, 'must be an integer >= 1')
        self.substeps: int = substeps
        noise = scenario.get('noise', True)
        if not isinstance(noise, bool):
            raise _fail('scenario.noise', noise, 'must be true or false')
        start = scenario.get('start_position', DEFAULT_START_POSITION)
        try:
            start_v = np.array(start, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise _fail('scenario.start_position', start, 'must be 3 numbers [m]') from None
        if start_v.shape != (3,) or not np.all(np.isfinite(start_v)):
            raise _fail('scenario.start_position', start, 'must be 3 finite numbers [m]')
        yaw = scenario.get('start_yaw', 0.0)
        if isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not math.isfinite(yaw):
            raise _fail('scenario.start_yaw', yaw, 'must be a finite number [rad]')
        self.q0_default: np.ndarray = np.zeros(NQ)
        self.q0_default[0:3] = start_v
        self.q0_default[3] = float(yaw)
        if 'q0' in scenario:
            self.q0_default = _state_vector('scenario.q0', scenario['q0'])
        self.dq0_default: np.ndarray = np.zeros(NQ)
        if 'dq0' in scenario:
            self.dq0_default = _state_vector('scenario.dq0', scenario['dq0'])
        self.schedule = EventSchedule(scenario.get('events', []), self.dt)

        # --- model ---
        self.dynamics = Dynamics(robot)
        self.input_map = InputMap(robot)
        self.kinematics = Kinematics(robot)
        tmax = np.asarray(robot.arm.torque_max, dtype=float)
        lower = np.r_[np.full(4, float(robot.rotors.thrust_min)), -tmax]
        upper = np.r_[np.full(4, float(robot.rotors.thrust_max)), tmax]
        self.actuators = Actuators(lower, upper)
        sp = params.sensors
        self.sensor = PositionSensor(sp.noise_mean if noise else 0.0, sp.noise_std if noise else 0.0,
                                     rng, NQ)
        self._forces = _Forces(self.dynamics, self.input_map, self.kinematics, self.actuators.u_applied)
        self._rk4 = RK4(NX)
        # the compiled tick (compiled_rhs): same sums, one call; None = the Python path
        self._tick_kernel: tuple | None = None
        self._latch_args: tuple | None = None   # compiled_rhs.latch_input's arguments after u
        if compiled.enabled():
            chain = compiled.ChainArrays.from_model(self.dynamics.model, self.dynamics.ee_frame_id)
            self._tick_kernel = (chain.as_tuple(), compiled.workspace(NQ), np.zeros(compiled_rhs.P_SIZE),
                                 np.zeros(2, dtype=np.int64))
            ch, ws, P, counts = self._tick_kernel
            # compile (first use on a machine, ~5 s) or load from numba's cache (~0.2 s) now, not
            # at the first tick of a realtime flight: zero substeps integrate nothing
            compiled_rhs.rk4_tick(ch, ws, P, np.zeros(NX), self.dt, 0, counts)
            a, im, fo = self.actuators, self.input_map, self._forces
            self._latch_args = (a.lower, a.upper, a.scale, a.clip_low, a.clip_high, a.u_command, a.u_clipped,
                                a.u_applied, im._PN, im.actuator_scale, im._kf, fo._spin, fo._Ir, fo._wB, P)
            compiled_rhs.latch_input(np.zeros(6), True, *compiled.warm_copies(self._latch_args))
            P_warm = np.zeros(compiled_rhs.P_SIZE)
            P_warm[compiled_rhs.P_SCALE] = 1.0      # a valid input (s_M = 1): the whole kernel compiles
            compiled_rhs.truth_terms(ch, ws, P_warm, np.zeros(NX), np.zeros(compiled_rhs.TRUTH_SIZE))

        # --- state and truth buffers ---
        self._x = np.zeros(NX)
        self._x_start = np.zeros(NX)
        self.refined_ticks: int = 0
        """Ticks re-integrated with finer substeps because the contact switched within them."""
        self._q = self._x[:NQ]
        self._dq = self._x[NQ:]
        self._tick: int = 0
        # the truth of the current tick: views of one flat buffer (compiled_rhs.TRUTH_LAYOUT), which
        # the compiled truth_terms fills in one call
        self._truth_flat = np.zeros(compiled_rhs.TRUTH_SIZE)
        self._truth_buf: dict[str, np.ndarray] = {}
        o = 0
        for name, n in compiled_rhs.TRUTH_LAYOUT:
            self._truth_buf[name] = self._truth_flat[o:o + n]
            o += n
        self._truth_tick: int = -1
        self._check_schedule()
        self.reset()

    # ------------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Time of the current tick [s]."""
        return self._tick * self.dt

    @property
    def tick(self) -> int:
        """Current tick k (0 after reset)."""
        return self._tick

    @property
    def inertia_scale(self) -> float:
        """s_M in force from the current tick on."""
        return self._forces.inertia_scale

    @property
    def contact_model(self) -> str:
        """'linear' | 'surface' | 'none' in force from the current tick on."""
        return self._env['model']

    @property
    def contact(self) -> Any:
        """The contact model object in force (None for 'none')."""
        return self._forces.contact

    # ------------------------------------------------------------------------------------------
    def reset(self, q0: np.ndarray | None = None, dq0: np.ndarray | None = None) -> None:
        """Back to tick 0 at (q0, dq0) (default: the scenario's initial state); nominal model, the
        parameter file's wind and contact, zero held command and clip counters; the events at t = 0
        are applied and the noise of tick 0 is drawn."""
        q = self.q0_default if q0 is None else _state_vector('reset.q0', q0)
        dq = self.dq0_default if dq0 is None else _state_vector('reset.dq0', dq0)
        self._q[:] = q
        self._dq[:] = dq
        self._tick = 0
        self._truth_tick = -1
        self.refined_ticks = 0
        self.actuators.reset()
        self._forces.set_input()
        self._forces.inertia_scale = 1.0
        self._forces.inertia_mode = 'all'
        env = self.params.environment
        surf = env.surface
        self._env: dict[str, Any] = {
            'model': env.kind,
            'stiffness': np.array(env.stiffness, dtype=float),
            'damping': np.array(env.damping, dtype=float),
            'surface': None if surf is None else {
                'point': np.array(surf.point, dtype=float), 'normal': np.array(surf.normal, dtype=float),
                'stiffness': float(surf.stiffness), 'damping': float(surf.damping)},
        }
        self._build_contact('environment')
        self._set_wind(bool(self.params.wind.enabled))
        self.schedule.rewind()
        self._apply_events()
        self.sensor.draw()

    def measure(self) -> np.ndarray:
        """y_k = q(t_k) + n_k (8,) [m, rad]: the only measured signal (fresh array; the same sample
        however often it is called within a tick)."""
        return self.sensor.measure(self._q)

    def step(self, u: np.ndarray) -> None:
        """Apply command ``u`` (6,) [N x4, N m x2] over [t_k, t_k + dt) (zero-order hold) and advance
        to tick k + 1. Raises ValueError for a bad command, FloatingPointError if the state diverges."""
        f = self._forces
        if self._latch_args is None:
            self.actuators.apply(u)
            f.set_input()
        else:                                   # the same in one compiled call
            f._h = compiled_rhs.latch_input(Actuators.checked(u), f.gyro, *self._latch_args)
            f._wBl = f._wB.tolist()
        if f.switching:
            self._x_start[:] = self._x
            f.n_evals = f.n_active = 0
        self._integrate(self.substeps)
        if f.switching and 0 < f.n_active < f.n_evals:
            # the contact switched on or off within the tick: the right-hand side is not smooth
            # there, so redo the tick with REFINE times the substeps (docs/deviations.md)
            self._x[:] = self._x_start
            self._integrate(self.substeps * REFINE)
            self.refined_ticks += 1
        self.check_state()
        self._tick += 1
        self._truth_tick = -1
        if self.schedule.next_tick != -1 and self.schedule.next_tick <= self._tick:
            self._apply_events()
        self.sensor.draw()

    def check_state(self) -> None:
        """FloatingPointError if the state integrated for tick k + 1 is not finite or at the ZYX
        Euler singularity (|cos theta| < 1e-3): the checks at the end of ``step``."""
        if not compiled.all_finite(self._x):
            raise FloatingPointError(f'plant state not finite at tick {self._tick + 1}: {self._x}')
        if abs(math.cos(self._x[4])) < 1e-3:
            raise FloatingPointError(f'pitch theta = {self._x[4]:.6f} rad at tick {self._tick + 1}: at the '
                                     'ZYX Euler singularity (|theta| = 90 deg) where q cannot represent '
                                     'the attitude; the flight has tumbled')

    @property
    def compiled(self) -> bool:
        """True when the tick is integrated by the compiled kernel (``compiled_rhs``), False for the
        Python path (numba missing or ``QUADMANIP_COMPILED=0``)."""
        return self._tick_kernel is not None

    def _integrate(self, substeps: int) -> None:
        """RK4 over one tick of the held inputs (compiled or Python; equal to round-off)."""
        f = self._forces
        if self._tick_kernel is None:
            self._rk4.step(f, self._x, self.dt, substeps)
            return
        ch, ws, P, counts = self._tick_kernel
        compiled_rhs.pack(f, P)
        counts[:] = 0
        compiled_rhs.rk4_tick(ch, ws, P, self._x, self.dt, substeps, counts)
        self._rk4.evaluations += 4 * substeps
        if f.switching:
            f.n_evals += int(counts[0])
            f.n_active += int(counts[1])

    def truth(self, copy: bool = True) -> Truth:
        """Ground truth at the current tick (see :class:`Truth`). ``copy=False``: the arrays are the
        plant's own buffers (read-only use, valid until the next ``step`` or ``reset``), without the
        copies and the dataclass constructor (~8 µs of the ~18 µs a call, measured); for a caller that
        copies what it needs at once (the ground-truth message of the plant node and of the engine)."""
        b = self._truth_buf
        if self._truth_tick != self._tick:
            if self._tick_kernel is None:
                b['ddq'][:] = self._forces.accel(self._q, self._dq, b)
            else:                         # one compiled call, the same sums (compiled_rhs.truth_terms)
                ch, ws, P, _ = self._tick_kernel
                compiled_rhs.pack(self._forces, P)
                compiled_rhs.truth_terms(ch, ws, P, self._x, self._truth_flat)
            self._truth_tick = self._tick
        a = self.actuators
        fields = dict(
            t=self.t, tick=self._tick, q=self._q, dq=self._dq, ddq=b['ddq'], chi_e=b['chi_e'],
            dchi_e=b['dchi_e'], F_e=b['F_e'], tau_l=b['tau_l'], F_w=b['F_w'], tau_w=b['tau_w'],
            tau_gyro=b['tau_gyro'], u_command=a.u_command, u_applied=a.u_applied, clip_low=a.clip_low,
            clip_high=a.clip_high, inertia_scale=self._forces.inertia_scale,
            inertia_mode=self._forces.inertia_mode, actuator_scale=a.scale, contact_model=self._env['model'],
            wind_enabled=self._wind_enabled)
        if not copy:
            view = object.__new__(Truth)        # frozen: its __dict__ filled directly, no constructor
            view.__dict__.update(fields)
            return view
        return Truth(**{k: v.copy() if type(v) is np.ndarray else v for k, v in fields.items()})

    @property
    def clip_counts(self) -> np.ndarray:
        """(6,) ticks each actuator was clipped (low + high) since reset."""
        return self.actuators.clip_count

    # --- the true model in force (for tests and reports) ----------------------------------------
    def mass_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        """True M(q) (8, 8) in force at the current tick (s_M M_nominal(q)); q defaults to the state."""
        return self._forces.inertia_scale * self.dynamics.mass_matrix(self._q if q is None else q)

    def input_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        """True effective input matrix (8, 6) B(q) diag(s_N) in force at the current tick."""
        return self.input_map.B(self._q if q is None else q) * self.actuators.scale

    def hover_input(self, q: np.ndarray | None = None) -> np.ndarray:
        """Command u (6,) that balances gravity at rest at q (default: the current state) under the
        model in force: least-squares solution of B(q) diag(s_N) u = s_M G(q) (exact at level hover)."""
        q = self._q if q is None else np.asarray(q, dtype=float)
        B = self.input_matrix(q)
        G = self._forces.inertia_scale * self.dynamics.gravity(q)
        u, *_ = np.linalg.lstsq(B, G, rcond=None)
        return u

    # ------------------------------------------------------------------------------------------
    def _apply_events(self) -> None:
        for ev in self.schedule.pop_due(self._tick):
            self._apply(ev)
        self._truth_tick = -1

    def _apply(self, ev: Event) -> None:
        d = ev.data
        if ev.kind == 'uncertainty':
            if 'inertia_scale' in d:
                self._forces.inertia_scale = float(d['inertia_scale'])
            if 'inertia_mode' in d:
                self._forces.inertia_mode = d['inertia_mode']
            if 'actuator_scale' in d:
                self.actuators.set_scale(d['actuator_scale'])
                self.actuators.reapply_scale()
                self._forces.set_input()
        elif ev.kind == 'environment':
            env = self._env
            for k in ('model', 'stiffness', 'damping'):
                if k in d:
                    env[k] = d[k]
            if 'surface' in d:
                merged = dict(env['surface'] or {})
                merged.update(d['surface'])
                env['surface'] = merged
            self._build_contact(f'scenario.events[{ev.index}]')
        elif ev.kind == 'wind':
            if 'enabled' in d:
                self._set_wind(bool(d['enabled']))

    def _set_wind(self, enabled: bool) -> None:
        self._wind_enabled = enabled
        # the wind parameters of the file, switched on (a file with enabled: false still carries them)
        self._forces.wind = Wind(dataclasses.replace(self.params.wind, enabled=True)) if enabled else None

    def _check_schedule(self) -> None:
        """Fail at construction, not at t = 15 s: every 'surface' contact the events switch to must
        have a complete surface (parameter file merged with the events before it)."""
        surf = self.params.environment.surface
        have = set() if surf is None else {'point', 'normal', 'stiffness', 'damping'}
        model = self.params.environment.kind
        for ev in self.schedule.events:
            if ev.kind != 'environment':
                continue
            model = ev.data.get('model', model)
            have |= set(ev.data.get('surface', {}))
            missing = sorted({'point', 'normal', 'stiffness', 'damping'} - have)
            if model == 'surface' and missing:
                raise _fail(f'scenario.events[{ev.index}]', dict(ev.data),
                            f'switches to a surface contact without surface.{missing[0]} '
                            '(give it in the event or in environment.surface of the parameter file)')

    def _build_contact(self, where: str) -> None:
        env = self._env
        model = env['model']
        if model == 'none':
            self._forces.contact = None
        elif model == 'linear':
            self._forces.contact = LinearContact(env['stiffness'], env['damping'])
        elif model == 'surface':
            s = env['surface']
            missing = [k for k in ('point', 'normal', 'stiffness', 'damping') if s is None or k not in s]
            if missing:
                raise ScenarioError(f'{where}: surface contact needs surface.{missing[0]} '
                                    '(environment.surface of the parameter file or the event)')
            self._forces.contact = SurfaceContact(point=s['point'], normal=s['normal'],
                                                  stiffness=s['stiffness'], damping=s['damping'])
        else:  # pragma: no cover (validated upstream)
            raise ScenarioError(f'{where}: unknown contact model {model!r}')
        self._forces.switching = model == 'surface'
