"""Compiled (numba) rigid-body kernels for the serial chain of ``dynamics.build_model`` (eq:dyn_gen).

Why: the plant integrates eq:dyn_gen with RK4, four right-hand sides per tick. Each is a handful of
Pinocchio and numpy calls of 0.3-5 µs that cost more in Python call overhead than in arithmetic
(docs/performance.md). These kernels compute the same quantities in one compiled call. Pinocchio stays
the model: the arrays below are read off the ``pin.Model`` (joint placements, axes, spatial
inertias, gravity, end-effector frame), and the tests hold every kernel equal to Pinocchio to
round-off (tests/test_compiled.py).

What is here:
- ``ChainArrays.from_model(model, frame_id)``: the constant description of a serial chain of 1-DOF
  prismatic/revolute joints about the joint-frame x, y or z axis (the only joints build_model uses).
- ``aba(ch, q, dq, tau, ddq, ws)``: Featherstone's articulated-body algorithm, ddq = M^-1 (tau - C dq
  - G), the same quantity as ``pin.aba`` (local joint frames, motion vectors [linear; angular]).
- ``frame_jacobian(ch, q, p_e, R_e, J)``: end-effector placement and geometric Jacobian,
  LOCAL_WORLD_ALIGNED (v_e = [dp_e; omega_e] in world axes = J dq), as
  ``pin.computeFrameJacobian(..., LOCAL_WORLD_ALIGNED)``.
- ``kinematics_evaluate(buf, q, dq, L0, L1, L2, mode, singular_cos)``: ``Kinematics.evaluate`` (the
  closed-form eq:pe .. eq:xedot pass of the controller) into the one flat buffer of a
  ``KinematicState`` (``KINEMATIC_STATE_LAYOUT``), the same expressions in the same order.

Availability: ``AVAILABLE`` is False when numba cannot be imported; ``enabled()`` is False then, or
when the environment sets ``QUADMANIP_COMPILED=0`` (the Python path, for A/B measurements). Callers
keep their Python path and use these kernels only when ``enabled()``. Kernels are compiled on first
call and cached on disk (numba ``cache=True``, next to this file); each core calls its kernel once at
construction, and ``./quadmanip`` fills the cache after a build (``quadmanip_bringup.warm_kernels``,
~27 s cold for every kernel module since session 9; stale caches are cleared there too), so no
node compiles in its control loop.

Units: SI throughout (m, rad, kg, N, N m, s).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

try:  # numba is a pinned dependency (requirements.in); the Python path works without it
    from numba import njit
    AVAILABLE: bool = True
except ImportError:  # pragma: no cover - exercised only on an environment without numba
    AVAILABLE = False

    def njit(*args, **kwargs):          # type: ignore[no-redef]
        def wrap(fn):
            return fn
        return wrap(args[0]) if args and callable(args[0]) else wrap

PRISMATIC: int = 0
REVOLUTE: int = 1
_JOINT_CODES = {'JointModelPX': (PRISMATIC, 0), 'JointModelPY': (PRISMATIC, 1),
                'JointModelPZ': (PRISMATIC, 2), 'JointModelRX': (REVOLUTE, 0),
                'JointModelRY': (REVOLUTE, 1), 'JointModelRZ': (REVOLUTE, 2)}


def warm_copies(args: tuple) -> tuple:
    """Copies of a kernel's arguments for its warm-up call at construction (compile or load it there,
    not in the first tick, without touching the real state): arrays, also inside tuples, copied; the
    rest as is. A copy is C-contiguous: a strided view must be rebuilt by the caller, or the warm-up
    compiles another signature than the ticks use."""
    def one(a):
        if isinstance(a, np.ndarray):
            return a.copy()
        if isinstance(a, tuple):
            return tuple(one(b) for b in a)
        return a
    return tuple(one(a) for a in args)


def enabled() -> bool:
    """True when the compiled kernels are to be used: numba importable and ``QUADMANIP_COMPILED`` not
    '0' (any other value, or unset, means on)."""
    return AVAILABLE and os.environ.get('QUADMANIP_COMPILED', '1').strip() != '0'


@dataclass(frozen=True)
class ChainArrays:
    """Constant description of a serial chain (joint i's parent is joint i - 1, joint 0's the world).

    Attributes (n joints):
        jtype: (n,) int64, PRISMATIC or REVOLUTE.
        jaxis: (n,) int64, 0/1/2 = x/y/z axis of the joint frame.
        jR, jp: (n, 3, 3), (n, 3) placement of joint i's frame in its parent's at q_i = 0 [-, m].
        inertia: (n, 6, 6) spatial inertia of the body on joint i in its frame, [linear; angular]
            ordering (Pinocchio's ``Inertia.matrix()``) [kg, kg m, kg m^2].
        gravity: (3,) gravity acceleration in world [m/s^2].
        ee_joint: index (0-based) of the joint that carries the end-effector frame.
        ee_R, ee_p: (3, 3), (3,) placement of the end-effector frame in that joint's frame [-, m].
    """

    jtype: np.ndarray
    jaxis: np.ndarray
    jR: np.ndarray
    jp: np.ndarray
    inertia: np.ndarray
    gravity: np.ndarray
    ee_joint: int
    ee_R: np.ndarray
    ee_p: np.ndarray

    @classmethod
    def from_model(cls, model, frame_id: int) -> 'ChainArrays':
        """Read the chain off a Pinocchio ``Model``; ValueError for what the kernels cannot do (a joint
        other than PX/PY/PZ/RX/RY/RZ, a branch, a nonzero linear part of the gravity's angular field)."""
        n = model.njoints - 1
        jtype = np.empty(n, dtype=np.int64)
        jaxis = np.empty(n, dtype=np.int64)
        jR = np.empty((n, 3, 3))
        jp = np.empty((n, 3))
        inertia = np.empty((n, 6, 6))
        for i in range(1, model.njoints):
            name = model.joints[i].shortname()
            if name not in _JOINT_CODES:
                raise ValueError(f'joint {model.names[i]!r} is a {name}: the compiled kernels handle '
                                 f'only {sorted(_JOINT_CODES)}')
            if model.parents[i] != i - 1:
                raise ValueError(f'joint {model.names[i]!r} has parent {model.parents[i]}, not {i - 1}: '
                                 'the compiled kernels handle a serial chain only')
            jtype[i - 1], jaxis[i - 1] = _JOINT_CODES[name]
            M = model.jointPlacements[i]
            jR[i - 1] = M.rotation
            jp[i - 1] = M.translation
            inertia[i - 1] = model.inertias[i].matrix()
        if np.any(model.gravity.angular != 0.0):
            raise ValueError('gravity with an angular part: not handled by the compiled kernels')
        frame = model.frames[frame_id]
        return cls(jtype=jtype, jaxis=jaxis, jR=jR, jp=jp, inertia=inertia,
                   gravity=np.array(model.gravity.linear, dtype=float),
                   ee_joint=int(frame.parentJoint) - 1,
                   ee_R=np.array(frame.placement.rotation, dtype=float),
                   ee_p=np.array(frame.placement.translation, dtype=float))

    def as_tuple(self) -> tuple:
        """The arrays in the order the kernels take them (``ch`` argument)."""
        return (self.jtype, self.jaxis, self.jR, self.jp, self.inertia, self.gravity,
                self.ee_joint, self.ee_R, self.ee_p)


def workspace(n: int) -> tuple:
    """Work arrays for ``aba`` and ``frame_jacobian`` on an n-joint chain (``ws`` argument)."""
    return (np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 6)), np.empty((n, 6)),
            np.empty((n, 6, 6)), np.empty((n, 6)), np.empty((n, 6)), np.empty(n), np.empty(n),
            np.empty((6, 6)), np.empty((6, 6)), np.empty(6), np.empty(6))


# ------------------------------------------------------------------------------------------ kernels
@njit(cache=True)
def _joint_local(jtype, jaxis, jR, jp, i, qi, R, p):
    """Placement (R, p) of joint i's frame in its parent's at coordinate qi."""
    k = jaxis[i]
    if jtype[i] == 0:       # prismatic: translation qi along axis k of the joint frame
        for r in range(3):
            for c in range(3):
                R[r, c] = jR[i, r, c]
            p[r] = jp[i, r] + jR[i, r, k] * qi
    else:                   # revolute: rotation qi about axis k
        cq = np.cos(qi)
        sq = np.sin(qi)
        a = (k + 1) % 3
        b = (k + 2) % 3
        for r in range(3):
            # columns of jR @ Rot_k(qi): col k unchanged, col a = c*a + s*b, col b = -s*a + c*b
            R[r, k] = jR[i, r, k]
            R[r, a] = cq * jR[i, r, a] + sq * jR[i, r, b]
            R[r, b] = -sq * jR[i, r, a] + cq * jR[i, r, b]
            p[r] = jp[i, r]


@njit(cache=True)
def _act_inv(R, p, m, out):
    """Motion m = [v; w] of the parent frame expressed in the child frame (R, p): w' = R^T w,
    v' = R^T (v - p x w)."""
    w0, w1, w2 = m[3], m[4], m[5]
    v0 = m[0] - (p[1] * w2 - p[2] * w1)
    v1 = m[1] - (p[2] * w0 - p[0] * w2)
    v2 = m[2] - (p[0] * w1 - p[1] * w0)
    for c in range(3):
        out[c] = R[0, c] * v0 + R[1, c] * v1 + R[2, c] * v2
        out[3 + c] = R[0, c] * w0 + R[1, c] * w1 + R[2, c] * w2


@njit(cache=True)
def _motion_to_child(R, p, X):
    """6x6 X with m_child = X m_parent: [[R^T, -R^T [p]x], [0, R^T]]."""
    for r in range(3):
        for c in range(3):
            X[r, c] = R[c, r]
            X[3 + r, 3 + c] = R[c, r]
            X[3 + r, c] = 0.0
        # row r of -R^T [p]x: -(R^T)[r, :] @ [p]x ; [p]x = [[0,-p2,p1],[p2,0,-p0],[-p1,p0,0]]
        t0, t1, t2 = R[0, r], R[1, r], R[2, r]
        X[r, 3] = -(t1 * p[2] - t2 * p[1])
        X[r, 4] = -(t2 * p[0] - t0 * p[2])
        X[r, 5] = -(t0 * p[1] - t1 * p[0])


@njit(cache=True)
def _velocity(jtype, jaxis, jR, jp, i, q, dq, Rl, pl, v, vp):
    """Joint i: its placement (Rl[i], pl[i]) at q_i and the body velocity v[i] = X_i v[i-1] + S_i dq_i
    (v[-1] = 0); returns s, the index of S_i's one nonzero entry in [linear; angular]."""
    _joint_local(jtype, jaxis, jR, jp, i, q[i], Rl[i], pl[i])
    for r in range(6):
        vp[r] = 0.0 if i == 0 else v[i - 1, r]
    _act_inv(Rl[i], pl[i], vp, v[i])
    s = jaxis[i] + (0 if jtype[i] == 0 else 3)
    v[i, s] += dq[i]
    return s


@njit(cache=True)
def _add_cross_joint(v, s, dqi, out):
    """out += v x (e_s dqi): the motion cross product of a body velocity v (6,) with its joint's
    velocity S dq_i (the bias acceleration of a joint with constant S)."""
    j0 = dqi if s == 0 else 0.0
    j1 = dqi if s == 1 else 0.0
    j2 = dqi if s == 2 else 0.0
    j3 = dqi if s == 3 else 0.0
    j4 = dqi if s == 4 else 0.0
    j5 = dqi if s == 5 else 0.0
    l0, l1, l2, w0, w1, w2 = v[0], v[1], v[2], v[3], v[4], v[5]
    out[0] += (w1 * j2 - w2 * j1) + (l1 * j5 - l2 * j4)
    out[1] += (w2 * j0 - w0 * j2) + (l2 * j3 - l0 * j5)
    out[2] += (w0 * j1 - w1 * j0) + (l0 * j4 - l1 * j3)
    out[3] += w1 * j5 - w2 * j4
    out[4] += w2 * j3 - w0 * j5
    out[5] += w0 * j4 - w1 * j3


@njit(cache=True)
def aba(ch, q, dq, tau, ddq, ws):
    """ddq (n,) = M(q)^-1 (tau - C(q, dq) dq - G(q)) by the articulated-body algorithm (pin.aba)."""
    jtype, jaxis, jR, jp, I6, grav = ch[0], ch[1], ch[2], ch[3], ch[4], ch[5]
    Rl, pl, v, c, Y, pa, U, D, u, X, T6, a, vp = ws
    n = q.shape[0]
    # pass 1: velocities, bias accelerations c_i = v_i x (S_i dq_i), bias forces p_i = v_i x* I_i v_i
    for i in range(n):
        _velocity(jtype, jaxis, jR, jp, i, q, dq, Rl, pl, v, vp)
        s = jaxis[i] + (0 if jtype[i] == 0 else 3)
        for r in range(6):
            c[i, r] = 0.0
        _add_cross_joint(v[i], s, dq[i], c[i])
        l0, l1, l2, w0, w1, w2 = v[i, 0], v[i, 1], v[i, 2], v[i, 3], v[i, 4], v[i, 5]
        # h = I v ; p = v x* h = [w x h_lin; w x h_ang + v_lin x h_lin]
        for r in range(6):
            acc = 0.0
            for k in range(6):
                acc += I6[i, r, k] * v[i, k]
            a[r] = acc
            for k in range(6):
                Y[i, r, k] = I6[i, r, k]
        pa[i, 0] = w1 * a[2] - w2 * a[1]
        pa[i, 1] = w2 * a[0] - w0 * a[2]
        pa[i, 2] = w0 * a[1] - w1 * a[0]
        pa[i, 3] = (w1 * a[5] - w2 * a[4]) + (l1 * a[2] - l2 * a[1])
        pa[i, 4] = (w2 * a[3] - w0 * a[5]) + (l2 * a[0] - l0 * a[2])
        pa[i, 5] = (w0 * a[4] - w1 * a[3]) + (l0 * a[1] - l1 * a[0])
    # pass 2: articulated inertias and bias forces, leaf to root
    for i in range(n - 1, -1, -1):
        s = jaxis[i] + (0 if jtype[i] == 0 else 3)
        for r in range(6):
            U[i, r] = Y[i, r, s]
        D[i] = U[i, s]
        u[i] = tau[i] - pa[i, s]
        if i == 0:
            continue
        inv = 1.0 / D[i]
        # Ia = Y - U U^T / D (into T6); pa_i' = p + Ia c + U u / D (into a)
        for r in range(6):
            for k in range(6):
                T6[r, k] = Y[i, r, k] - U[i, r] * U[i, k] * inv
        for r in range(6):
            acc = pa[i, r] + U[i, r] * u[i] * inv
            for k in range(6):
                acc += T6[r, k] * c[i, k]
            a[r] = acc
        _motion_to_child(Rl[i], pl[i], X)
        # Y_parent += X^T Ia X ; p_parent += X^T pa'
        for r in range(6):
            for k in range(6):
                acc = 0.0
                for m in range(6):
                    acc += T6[r, m] * X[m, k]
                vp[k] = acc
            for k in range(6):
                v[i, k] = vp[k]        # row r of Ia X (v[i] is no longer needed)
            for k in range(6):
                X6 = X[r, k]
                # contribution of row r of X^T ... accumulate (X^T)[k, r] * (Ia X)[r, :]
                for m in range(6):
                    Y[i - 1, k, m] += X6 * v[i, m]
        for k in range(6):
            acc = 0.0
            for r in range(6):
                acc += X[r, k] * a[r]
            pa[i - 1, k] += acc
    # pass 3: accelerations, root to leaf; a_0 = -gravity
    for r in range(3):
        vp[r] = -grav[r]
        vp[3 + r] = 0.0
    for i in range(n):
        _act_inv(Rl[i], pl[i], vp, a)
        for r in range(6):
            a[r] += c[i, r]
        s = jaxis[i] + (0 if jtype[i] == 0 else 3)
        acc = u[i]
        for r in range(6):
            acc -= U[i, r] * a[r]
        ddq[i] = acc / D[i]
        a[s] += ddq[i]
        for r in range(6):
            vp[r] = a[r]


@njit(cache=True)
def frame_jacobian(ch, q, p_e, R_e, J, ws):
    """End-effector placement (p_e (3,), R_e (3, 3), world) and its geometric Jacobian J (6, n),
    LOCAL_WORLD_ALIGNED: rows [dp_e; omega_e] in world axes."""
    jtype, jaxis, jR, jp = ch[0], ch[1], ch[2], ch[3]
    ee_joint, ee_R, ee_p = ch[6], ch[7], ch[8]
    Rl, pl = ws[0], ws[1]
    oR = ws[4]          # (n, 6, 6) reused: [:, 0:3, 0:3] world rotations of the joint frames
    op = ws[5]          # (n, 6) reused: [:, 0:3] world origins
    n = q.shape[0]
    for i in range(n):
        _joint_local(jtype, jaxis, jR, jp, i, q[i], Rl[i], pl[i])
        for r in range(3):
            if i == 0:
                op[i, r] = pl[i, r]
                for k in range(3):
                    oR[i, r, k] = Rl[i, r, k]
            else:
                acc = op[i - 1, r]
                for m in range(3):
                    acc += oR[i - 1, r, m] * pl[i, m]
                op[i, r] = acc
                for k in range(3):
                    acc = 0.0
                    for m in range(3):
                        acc += oR[i - 1, r, m] * Rl[i, m, k]
                    oR[i, r, k] = acc
    j = ee_joint
    for r in range(3):
        acc = op[j, r]
        for m in range(3):
            acc += oR[j, r, m] * ee_p[m]
        p_e[r] = acc
        for k in range(3):
            acc = 0.0
            for m in range(3):
                acc += oR[j, r, m] * ee_R[m, k]
            R_e[r, k] = acc
    for i in range(n):
        for r in range(6):
            J[r, i] = 0.0
        if i > j:
            continue
        k = jaxis[i]
        ax0, ax1, ax2 = oR[i, 0, k], oR[i, 1, k], oR[i, 2, k]
        if jtype[i] == 0:
            J[0, i] = ax0
            J[1, i] = ax1
            J[2, i] = ax2
        else:
            d0 = p_e[0] - op[i, 0]
            d1 = p_e[1] - op[i, 1]
            d2 = p_e[2] - op[i, 2]
            J[0, i] = ax1 * d2 - ax2 * d1
            J[1, i] = ax2 * d0 - ax0 * d2
            J[2, i] = ax0 * d1 - ax1 * d0
            J[3, i] = ax0
            J[4, i] = ax1
            J[5, i] = ax2


# ------------------------------------------------------------------- kinematics (Kinematics.evaluate)
#: layout of ``KinematicState``'s one flat buffer: (name, shape) in order (the kernel's offsets)
KINEMATIC_STATE_LAYOUT = (
    ('R_WB', (3, 3)), ('T_b', (3, 3)), ('dT_b', (3, 3)), ('p_BE', (3,)), ('r_WE', (3,)),
    ('p_WE', (3,)), ('R_WE', (3, 3)), ('chi_e', (6,)), ('J_v', (6, 8)), ('J_zeta', (6, 6)),
    ('J_sigma', (6, 2)), ('J_chi', (6, 8)), ('Q_e', (6, 6)), ('Q_e_inv', (6, 6)), ('v_e', (6,)),
    ('dchi_e', (6,)), ('dJ_v', (6, 8)), ('dJ_zeta', (6, 6)), ('dJ_sigma', (6, 2)), ('dQ_e', (6, 6)))


def _offsets() -> dict:
    out, o = {}, 0
    for name, shape in KINEMATIC_STATE_LAYOUT:
        out[name] = o
        o += int(np.prod(shape))
    out['_size'] = o
    return out


_O = _offsets()
KINEMATIC_STATE_SIZE: int = _O['_size']
_RWB, _TB, _DTB, _PBE, _RWE_, _PWE, _RE = (_O['R_WB'], _O['T_b'], _O['dT_b'], _O['p_BE'], _O['r_WE'],
                                          _O['p_WE'], _O['R_WE'])
_CHI, _JV, _JZ, _JS, _JC = _O['chi_e'], _O['J_v'], _O['J_zeta'], _O['J_sigma'], _O['J_chi']
_QE, _QEI, _VE, _DCHI = _O['Q_e'], _O['Q_e_inv'], _O['v_e'], _O['dchi_e']
_DJV, _DJZ, _DJS, _DQE = _O['dJ_v'], _O['dJ_zeta'], _O['dJ_sigma'], _O['dQ_e']


@njit(cache=True)
def kinematics_evaluate(buf, q, dq, L0, L1, L2, mode, singular_cos):
    """``Kinematics.evaluate`` into ``buf`` (KINEMATIC_STATE_LAYOUT): mode 0 pose and Jacobians,
    1 also v_e and dchi_e, 2 also the time derivatives. The same expressions, in the same order, as
    the Python method. Returns 1 (after chi_e, J_v, J_zeta, J_sigma and Q_e are written) when the ZYX
    Euler-rate map of the end-effector is singular, else 0."""
    psi, th, ph, t1, t2 = q[3], q[4], q[5], q[6], q[7]
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(th), math.sin(th)
    cph, sph = math.cos(ph), math.sin(ph)
    c1, s1, c2, s2 = math.cos(t1), math.sin(t1), math.cos(t2), math.sin(t2)
    r00, r01, r02 = cps * cth, sph * sth * cps - sps * cph, sps * sph + cps * sth * cph
    r10, r11, r12 = sps * cth, cps * cph + sps * sth * sph, sps * sth * cph - cps * sph
    r20, r21, r22 = -sth, cth * sph, cth * cph
    a = L1 + L2 * c2
    px, py, pz = -L2 * s2, a * s1, -L0 - a * c1
    rx = r00 * px + r01 * py + r02 * pz
    ry = r10 * px + r11 * py + r12 * pz
    rz = r20 * px + r21 * py + r22 * pz
    b10, b20, b12, b22 = s1 * s2, -c1 * s2, -s1 * c2, c1 * c2
    e0 = r00 * c2 + r01 * b10 + r02 * b20
    e1 = r01 * c1 + r02 * s1
    e2 = r00 * s2 + r01 * b12 + r02 * b22
    e3 = r10 * c2 + r11 * b10 + r12 * b20
    e4 = r11 * c1 + r12 * s1
    e5 = r10 * s2 + r11 * b12 + r12 * b22
    e6 = r20 * c2 + r21 * b10 + r22 * b20
    e7 = r21 * c1 + r22 * s1
    e8 = r20 * s2 + r21 * b12 + r22 * b22
    R = (r00, r01, r02, r10, r11, r12, r20, r21, r22)
    E = (e0, e1, e2, e3, e4, e5, e6, e7, e8)
    for i in range(9):
        buf[_RWB + i] = R[i]
        buf[_RE + i] = E[i]
    t02, t12 = cps * cth, sps * cth
    T = (0.0, -sps, t02, 0.0, cps, t12, 1.0, 0.0, -sth)
    for i in range(9):
        buf[_TB + i] = T[i]
    buf[_PBE], buf[_PBE + 1], buf[_PBE + 2] = px, py, pz
    buf[_RWE_], buf[_RWE_ + 1], buf[_RWE_ + 2] = rx, ry, rz
    pe0, pe1, pe2 = q[0] + rx, q[1] + ry, q[2] + rz
    buf[_PWE], buf[_PWE + 1], buf[_PWE + 2] = pe0, pe1, pe2
    # Kinematics._zyx
    hh = math.hypot(e0, e3)
    the = math.atan2(-e6, hh)
    if hh < 1e-12:
        pse = math.atan2(-e1, e4)
        phe = 0.0
    else:
        pse = math.atan2(e3, e0)
        phe = math.atan2(e7, e8)
    buf[_CHI], buf[_CHI + 1], buf[_CHI + 2] = pe0, pe1, pe2
    buf[_CHI + 3], buf[_CHI + 4], buf[_CHI + 5] = pse, the, phe
    j10, j20 = a * c1, a * s1
    k0, k1, k2 = -L2 * c2, -L2 * s1 * s2, L2 * c1 * s2
    Jv = (1.0, 0.0, 0.0, -ry, cps * rz, t12 * rz + sth * ry,
          r01 * j10 + r02 * j20, r00 * k0 + r01 * k1 + r02 * k2,
          0.0, 1.0, 0.0, rx, sps * rz, -sth * rx - t02 * rz,
          r11 * j10 + r12 * j20, r10 * k0 + r11 * k1 + r12 * k2,
          0.0, 0.0, 1.0, 0.0, -sps * ry - cps * rx, t02 * ry - t12 * rx,
          r21 * j10 + r22 * j20, r20 * k0 + r21 * k1 + r22 * k2,
          0.0, 0.0, 0.0, 0.0, -sps, t02, r00, r01 * c1 + r02 * s1,
          0.0, 0.0, 0.0, 0.0, cps, t12, r10, r11 * c1 + r12 * s1,
          0.0, 0.0, 0.0, 1.0, 0.0, -sth, r20, r21 * c1 + r22 * s1)
    for i in range(48):
        buf[_JV + i] = Jv[i]
    _take_cols(buf, _JV, _JZ, _JS)
    cpe, spe, cte, ste = math.cos(pse), math.sin(pse), math.cos(the), math.sin(the)
    Qe = (0.0, -spe, cpe * cte, 0.0, cpe, spe * cte, 1.0, 0.0, -ste)
    for r in range(3):
        for c in range(3):
            buf[_QE + (3 + r) * 6 + 3 + c] = Qe[3 * r + c]
    if abs(cte) < singular_cos:
        return 1
    tt = ste / cte
    Ti = (cpe * tt, spe * tt, 1.0, -spe, cpe, 0.0, cpe / cte, spe / cte, 0.0)
    for r in range(3):
        for c in range(3):
            buf[_QEI + (3 + r) * 6 + 3 + c] = Ti[3 * r + c]
    for r in range(3):              # J_chi = [J_v[0:3]; T^-1 J_v[3:6]]
        for j in range(8):
            buf[_JC + r * 8 + j] = buf[_JV + r * 8 + j]
            buf[_JC + (3 + r) * 8 + j] = (Ti[3 * r] * buf[_JV + 24 + j] + Ti[3 * r + 1] * buf[_JV + 32 + j]
                                          + Ti[3 * r + 2] * buf[_JV + 40 + j])
    if mode == 0:
        return 0
    for r in range(6):
        acc = 0.0
        acc2 = 0.0
        for j in range(8):
            acc += buf[_JV + r * 8 + j] * dq[j]
            acc2 += buf[_JC + r * 8 + j] * dq[j]
        buf[_VE + r] = acc
        buf[_DCHI + r] = acc2
    if mode == 1:
        return 0
    dpsi, dth, dph, d1, d2 = dq[3], dq[4], dq[5], dq[6], dq[7]
    u01, u11 = -cps * dpsi, -sps * dpsi
    u02 = -sps * cth * dpsi - cps * sth * dth
    u12 = cps * cth * dpsi - sps * sth * dth
    u22 = -cth * dth
    dT = (0.0, u01, u02, 0.0, u11, u12, 0.0, 0.0, u22)
    for i in range(9):
        buf[_DTB + i] = dT[i]
    m10 = -a * s1 * d1 - L2 * s2 * c1 * d2
    m20 = a * c1 * d1 - L2 * s2 * s1 * d2
    n0 = L2 * s2 * d2
    n1 = -L2 * c1 * s2 * d1 - L2 * s1 * c2 * d2
    n2 = -L2 * s1 * s2 * d1 + L2 * c1 * c2 * d2
    w41, w51 = -s1 * d1, c1 * d1
    wx = -sps * dth + t02 * dph
    wy = cps * dth + t12 * dph
    wz = dpsi - sth * dph
    g00, g01, g02 = wy * r20 - wz * r10, wy * r21 - wz * r11, wy * r22 - wz * r12
    g10, g11, g12 = wz * r00 - wx * r20, wz * r01 - wx * r21, wz * r02 - wx * r22
    g20, g21, g22 = wx * r10 - wy * r00, wx * r11 - wy * r01, wx * r12 - wy * r02
    vx, vy, vz = k0 * d2, j10 * d1 + k1 * d2, j20 * d1 + k2 * d2
    drx = wy * rz - wz * ry + (r00 * vx + r01 * vy + r02 * vz)
    dry = wz * rx - wx * rz + (r10 * vx + r11 * vy + r12 * vz)
    drz = wx * ry - wy * rx + (r20 * vx + r21 * vy + r22 * vz)
    dJ = (0.0, 0.0, 0.0, -dry, cps * drz + u11 * rz,
          (t12 * drz + sth * dry) + (u12 * rz - u22 * ry),
          (g01 * j10 + g02 * j20) + (r01 * m10 + r02 * m20),
          (g00 * k0 + g01 * k1 + g02 * k2) + (r00 * n0 + r01 * n1 + r02 * n2),
          0.0, 0.0, 0.0, drx, sps * drz - u01 * rz,
          (-sth * drx - t02 * drz) + (u22 * rx - u02 * rz),
          (g11 * j10 + g12 * j20) + (r11 * m10 + r12 * m20),
          (g10 * k0 + g11 * k1 + g12 * k2) + (r10 * n0 + r11 * n1 + r12 * n2),
          0.0, 0.0, 0.0, 0.0, (-sps * dry - cps * drx) + (u01 * ry - u11 * rx),
          (t02 * dry - t12 * drx) + (u02 * ry - u12 * rx),
          (g21 * j10 + g22 * j20) + (r21 * m10 + r22 * m20),
          (g20 * k0 + g21 * k1 + g22 * k2) + (r20 * n0 + r21 * n1 + r22 * n2),
          0.0, 0.0, 0.0, 0.0, u01, u02, g00, (g01 * c1 + g02 * s1) + (r01 * w41 + r02 * w51),
          0.0, 0.0, 0.0, 0.0, u11, u12, g10, (g11 * c1 + g12 * s1) + (r11 * w41 + r12 * w51),
          0.0, 0.0, 0.0, 0.0, 0.0, u22, g20, (g21 * c1 + g22 * s1) + (r21 * w41 + r22 * w51))
    for i in range(48):
        buf[_DJV + i] = dJ[i]
    _take_cols(buf, _DJV, _DJZ, _DJS)
    dc3, dc4 = buf[_DCHI + 3], buf[_DCHI + 4]
    dQ = (0.0, -cpe * dc3, -spe * cte * dc3 - cpe * ste * dc4,
          0.0, -spe * dc3, cpe * cte * dc3 - spe * ste * dc4,
          0.0, 0.0, -cte * dc4)
    for r in range(3):
        for c in range(3):
            buf[_DQE + (3 + r) * 6 + 3 + c] = dQ[3 * r + c]
    return 0


@njit(cache=True)
def _take_cols(buf, src, dz, ds):
    """zeta columns [0, 1, 2, 3, 6, 7] and sigma columns [4, 5] of the (6, 8) block at src."""
    for r in range(6):
        row = src + r * 8
        buf[dz + r * 6 + 0] = buf[row + 0]
        buf[dz + r * 6 + 1] = buf[row + 1]
        buf[dz + r * 6 + 2] = buf[row + 2]
        buf[dz + r * 6 + 3] = buf[row + 3]
        buf[dz + r * 6 + 4] = buf[row + 6]
        buf[dz + r * 6 + 5] = buf[row + 7]
        buf[ds + r * 2 + 0] = buf[row + 4]
        buf[ds + r * 2 + 1] = buf[row + 5]


# ------------------------------------------------------------------------- joint torque regressor
@njit(cache=True)
def joint_torque_regressor(ch, q, dq, ddq, Y, ws, Yb, F):
    """Y (n, 10 n) with Y h = M ddq + C dq + G (h: the 10 dynamic parameters of each joint's body,
    Pinocchio's ``Inertia.toDynamicParameters`` order [m, m c, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz],
    I about the body frame origin), as ``pin.computeJointTorqueRegressor``. ``Yb``, ``F`` (6, 10)
    scratch."""
    jtype, jaxis, jR, jp, grav = ch[0], ch[1], ch[2], ch[3], ch[5]
    Rl, pl, v, acc = ws[0], ws[1], ws[2], ws[3]
    n = q.shape[0]
    a = ws[11]
    vp = ws[12]
    # forward: body velocities v_i and spatial accelerations acc_i (a_0 = -gravity)
    for i in range(n):
        s = _velocity(jtype, jaxis, jR, jp, i, q, dq, Rl, pl, v, vp)
        if i == 0:
            for r in range(3):
                vp[r] = -grav[r]
                vp[3 + r] = 0.0
        else:
            for r in range(6):
                vp[r] = acc[i - 1, r]
        _act_inv(Rl[i], pl[i], vp, a)
        a[s] += ddq[i]                     # + S ddq + v x (S dq)
        _add_cross_joint(v[i], s, dq[i], a)
        for r in range(6):
            acc[i, r] = a[r]
    for r in range(n):
        for c in range(10 * n):
            Y[r, c] = 0.0
    # each body: its spatial force as a linear map of its 10 parameters, then carried to the root
    for b in range(n):
        l0, l1, l2, w0, w1, w2 = v[b, 0], v[b, 1], v[b, 2], v[b, 3], v[b, 4], v[b, 5]
        al0, al1, al2, aw0, aw1, aw2 = acc[b, 0], acc[b, 1], acc[b, 2], acc[b, 3], acc[b, 4], acc[b, 5]
        # alpha = a_lin + w x v_lin: the classical acceleration of the frame origin
        x0 = al0 + (w1 * l2 - w2 * l1)
        x1 = al1 + (w2 * l0 - w0 * l2)
        x2 = al2 + (w0 * l1 - w1 * l0)
        for r in range(6):
            for c in range(10):
                Yb[r, c] = 0.0
        # m: f = [alpha; 0]
        Yb[0, 0], Yb[1, 0], Yb[2, 0] = x0, x1, x2
        # m c: f_lin = ([aw]x + [w]x [w]x) mc, f_ang = -[alpha]x mc
        ww = w0 * w0 + w1 * w1 + w2 * w2
        # [w]x^2 = w w^T - |w|^2 I
        Yb[0, 1] = w0 * w0 - ww
        Yb[0, 2] = -aw2 + w0 * w1
        Yb[0, 3] = aw1 + w0 * w2
        Yb[1, 1] = aw2 + w1 * w0
        Yb[1, 2] = w1 * w1 - ww
        Yb[1, 3] = -aw0 + w1 * w2
        Yb[2, 1] = -aw1 + w2 * w0
        Yb[2, 2] = aw0 + w2 * w1
        Yb[2, 3] = w2 * w2 - ww
        Yb[3, 2], Yb[3, 3] = x2, -x1
        Yb[4, 1], Yb[4, 3] = -x2, x0
        Yb[5, 1], Yb[5, 2] = x1, -x0
        # I: f_ang = L(aw) p + [w]x L(w) p, L(w) p = I w for p = [xx, xy, yy, xz, yz, zz]
        # L(w) = [[w0, w1, 0, w2, 0, 0], [0, w0, w1, 0, w2, 0], [0, 0, 0, w0, w1, w2]]
        Lw = ((w0, w1, 0.0, w2, 0.0, 0.0), (0.0, w0, w1, 0.0, w2, 0.0), (0.0, 0.0, 0.0, w0, w1, w2))
        La = ((aw0, aw1, 0.0, aw2, 0.0, 0.0), (0.0, aw0, aw1, 0.0, aw2, 0.0), (0.0, 0.0, 0.0, aw0, aw1, aw2))
        for c in range(6):
            y0, y1, y2 = Lw[0][c], Lw[1][c], Lw[2][c]
            Yb[3, 4 + c] = La[0][c] + (w1 * y2 - w2 * y1)
            Yb[4, 4 + c] = La[1][c] + (w2 * y0 - w0 * y2)
            Yb[5, 4 + c] = La[2][c] + (w0 * y1 - w1 * y0)
        # carry to the root: at joint j, tau_j gets row s_j of the force in frame j
        for r in range(6):
            for c in range(10):
                F[r, c] = Yb[r, c]
        for j in range(b, -1, -1):
            s = jaxis[j] + (0 if jtype[j] == 0 else 3)
            for c in range(10):
                Y[j, 10 * b + c] = F[s, c]
            if j == 0:
                break
            R = Rl[j]
            p = pl[j]
            for c in range(10):     # f_p = R f, n_p = R n + p x f_p
                f0 = R[0, 0] * F[0, c] + R[0, 1] * F[1, c] + R[0, 2] * F[2, c]
                f1 = R[1, 0] * F[0, c] + R[1, 1] * F[1, c] + R[1, 2] * F[2, c]
                f2 = R[2, 0] * F[0, c] + R[2, 1] * F[1, c] + R[2, 2] * F[2, c]
                n0 = R[0, 0] * F[3, c] + R[0, 1] * F[4, c] + R[0, 2] * F[5, c] + (p[1] * f2 - p[2] * f1)
                n1 = R[1, 0] * F[3, c] + R[1, 1] * F[4, c] + R[1, 2] * F[5, c] + (p[2] * f0 - p[0] * f2)
                n2 = R[2, 0] * F[3, c] + R[2, 1] * F[4, c] + R[2, 2] * F[5, c] + (p[0] * f1 - p[1] * f0)
                F[0, c], F[1, c], F[2, c], F[3, c], F[4, c], F[5, c] = f0, f1, f2, n0, n1, n2


@njit(cache=True)
def regressor_Y(ch, ws, q, dq, ddq, chi_e, dchi_e, cols, Y, Yfull, Yb, F, p_e, R_e, J):
    """``Regressor.Y`` (eq:reg_tot) into Y (8, n_i + 16): [Y_i | J_chi^T diag(chi_e) | J_chi^T
    diag(dchi_e) | Y_w], Y_i the columns ``cols`` of the joint torque regressor, J_chi as
    ``regressor.ee_task_jacobian`` (no singularity guard, as there), Y_w of eq:Fwxy."""
    n = q.shape[0]
    joint_torque_regressor(ch, q, dq, ddq, Yfull, ws, Yb, F)
    n_i = cols.shape[0]
    for r in range(n):
        for k in range(n_i):
            Y[r, k] = Yfull[r, cols[k]]
    frame_jacobian(ch, q, p_e, R_e, J, ws)
    psi = math.atan2(R_e[1, 0], R_e[0, 0])
    theta = math.atan2(-R_e[2, 0], math.hypot(R_e[0, 0], R_e[1, 0]))
    sp, cp, st, ct = math.sin(psi), math.cos(psi), math.sin(theta), math.cos(theta)
    t00, t01 = cp * st / ct, sp * st / ct
    t20, t21 = cp / ct, sp / ct
    for j in range(n):
        w0, w1, w2 = J[3, j], J[4, j], J[5, j]
        J[3, j] = t00 * w0 + t01 * w1 + w2
        J[4, j] = -sp * w0 + cp * w1
        J[5, j] = t20 * w0 + t21 * w1
    for r in range(n):
        for k in range(6):
            Y[r, n_i + k] = J[k, r] * chi_e[k]
            Y[r, n_i + 6 + k] = J[k, r] * dchi_e[k]
        for k in range(4):
            Y[r, n_i + 12 + k] = 0.0
    z2 = q[2] * q[2]
    Y[0, n_i + 12] = -z2 * math.sin(q[4])
    Y[0, n_i + 13] = -z2 * math.cos(q[4])
    Y[1, n_i + 14] = -z2 * math.sin(q[5])
    Y[1, n_i + 15] = -z2 * math.cos(q[5])


# -------------------------------------------------------------------------------- input map B(q)
@njit(cache=True)
def input_matrix(PN, psi, theta, phi, B):
    """B(q) = [R_b PN[0:3]; T_b^T R_b PN[3:6]; PN[6:8]] (8, 6) into B (``InputMap.B``, eq:dyn_gen
    with B = H P N), R_b of eq:Rb and T_b of eq:Tb at (psi, theta, phi)."""
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(theta), math.sin(theta)
    cph, sph = math.cos(phi), math.sin(phi)
    R = ((cps * cth, sph * sth * cps - sps * cph, sps * sph + cps * sth * cph),
         (sps * cth, cps * cph + sps * sth * sph, sps * sth * cph - cps * sph),
         (-sth, cth * sph, cth * cph))
    T = ((0.0, -sps, cps * cth), (0.0, cps, sps * cth), (1.0, 0.0, -sth))
    M = np.empty((3, 3))
    for r in range(3):          # M = T^T R
        for c in range(3):
            M[r, c] = T[0][r] * R[0][c] + T[1][r] * R[1][c] + T[2][r] * R[2][c]
    for c in range(PN.shape[1]):
        for r in range(3):
            B[r, c] = R[r][0] * PN[0, c] + R[r][1] * PN[1, c] + R[r][2] * PN[2, c]
            B[3 + r, c] = M[r, 0] * PN[3, c] + M[r, 1] * PN[4, c] + M[r, 2] * PN[5, c]
        B[6, c] = PN[6, c]
        B[7, c] = PN[7, c]


# ----------------------------------------------------------------------------- the NaN policy check
@njit(cache=True)
def _finite_1d(a):
    for i in range(a.shape[0]):
        if not math.isfinite(a[i]):
            return False
    return True


_FINITE = enabled()
if _FINITE:                 # compile or load both layouts now (a whole vector, a strided view)
    _finite_1d(np.zeros(2))
    _finite_1d(np.zeros(4)[::2])


def all_finite(a) -> bool:
    """``bool(np.isfinite(a).all())`` (exactly), in one compiled call for a 1-D float64 array (the
    per-tick NaN checks of the cores: ~0.4 µs instead of ~1.4); anything else goes to numpy."""
    if _FINITE and type(a) is np.ndarray and a.ndim == 1 and a.dtype == np.float64:
        return _finite_1d(a)
    return bool(np.isfinite(a).all())


@njit(cache=True)
def _guard_1d(a, bound, lo, hi):
    """The InputGuard verdict on one 1-D float64 array, in the order of its exact checks: 1 if any
    element is not finite, else 2 if max |a| > bound, else 3 if one of the first len(lo) elements
    lies outside [lo, hi], else 0 (``lo``/``hi`` empty: no box; needs len(a) >= len(lo))."""
    peak = 0.0
    for i in range(a.shape[0]):
        x = a[i]
        if not math.isfinite(x):
            return 1
        if abs(x) > peak:
            peak = abs(x)
    if peak > bound:
        return 2
    for i in range(lo.shape[0]):
        if a[i] < lo[i] or a[i] > hi[i]:
            return 3
    return 0


_NO_BOX = np.zeros(0)
#: the compiled guard is on with the kernels, unless ``QUADMANIP_GUARD_KERNEL=0`` (the numpy checks,
#: for the bench's A/B: ``lean_local_guardpy``)
_GUARD = _FINITE and os.environ.get('QUADMANIP_GUARD_KERNEL', '1').strip() != '0'
if _FINITE:                 # compile or load it now: a whole vector and a strided view, with and without a box
    _guard_1d(np.zeros(2), math.inf, _NO_BOX, _NO_BOX)
    _guard_1d(np.zeros(4)[::2], 1.0, np.zeros(1) - 1.0, np.ones(1))

#: the reasons of ``_guard_1d``'s codes (quadmanip_model.supervision.REASONS' names)
GUARD_REASONS = (None, "nonfinite", "magnitude", "workspace")


def guard_code(a, bound: float, box: tuple | None) -> int | None:
    """``_guard_1d``'s code for ``a`` against ``bound`` and ``box`` = (lo, hi) (float64 1-D, or None)
    when ``a`` is a 1-D float64 array at least as long as the box and the kernels are enabled; None
    otherwise (the caller then runs its numpy checks). One compiled call: InputGuard checks an array
    in ~1.2 µs with it, ~3.0 µs with numpy (12.9 µs with a box), for every message of every node."""
    if not _GUARD or type(a) is not np.ndarray or a.ndim != 1 or a.dtype != np.float64:
        return None
    if box is None:
        return _guard_1d(a, float(bound), _NO_BOX, _NO_BOX)
    lo, hi = box
    if a.shape[0] < lo.shape[0]:
        return None
    return _guard_1d(a, float(bound), lo, hi)

