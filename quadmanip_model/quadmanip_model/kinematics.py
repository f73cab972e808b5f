"""Forward and differential kinematics of the quadrotor-manipulator (numpy only).

Paper equations: eq:Rb, eq:Tb, eq:pe, eq:Re_cpct, eq:pde, eq:we, eq:vbeb, eq:ve, eq:veph,
eq:vediv, eq:xedot.

Coordinates (docs/design.md): q = [x, y, z, psi, theta, phi, theta1, theta2] (m, rad);
zeta = q[[0,1,2,3,6,7]], sigma = q[[4,5]]; chi_e = [p_e (world, m), Phi_e = (psi_e, theta_e, phi_e)
ZYX of R_e (rad)]. v_e = [dp_e; omega_e] with omega_e in the world frame.

Arm geometry, body frame B (origin at the base CoM), all at theta = 0 hanging along -z_b:
- joint 1 at p_B_J1 = [0, 0, -L0], axis x_b; link-1 frame R_B1 = Rx(theta1);
- joint 2 at p_B_J2 = p_B_J1 + R_B1 [0, 0, -L1], axis y of the link-1 frame (= R_B1 e_y);
  link-2 frame R_B2 = Rx(theta1) Ry(theta2);
- end-effector frame E at p_B_E = p_B_J2 + R_B2 [0, 0, -L2], R_BE = R_B2 (Phi_e = Phi_b at theta = 0).

Outputs are fresh arrays (safe to keep); intermediates use preallocated work arrays.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np

from . import compiled
from .params import RobotParams

__all__ = [
    'ZETA_IDX', 'SIGMA_IDX', 'skew', 'rot_x', 'rot_y', 'rot_z', 'rot_zyx', 'zyx_from_rot',
    'euler_rate_matrix', 'euler_rate_matrix_dot', 'euler_rate_matrix_inv', 'Kinematics',
    'KinematicState',
]

ZETA_IDX = np.array([0, 1, 2, 3, 6, 7])   # zeta = [x, y, z, psi, theta1, theta2]
SIGMA_IDX = np.array([4, 5])              # sigma = [theta, phi]

#: |cos(theta)| below which the ZYX Euler-rate map (eq:Tb) is treated as singular.
EULER_SINGULAR_COS = 1e-9


# --------------------------------------------------------------------------------------------
# Rotations
# --------------------------------------------------------------------------------------------

def skew(v: np.ndarray) -> np.ndarray:
    """Skew(v): skew(v) @ w == cross(v, w)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _skew_into(out: np.ndarray, v: np.ndarray) -> np.ndarray:
    x, y, z = v[0], v[1], v[2]
    out[0, 0] = 0.0
    out[0, 1] = -z
    out[0, 2] = y
    out[1, 0] = z
    out[1, 1] = 0.0
    out[1, 2] = -x
    out[2, 0] = -y
    out[2, 1] = x
    out[2, 2] = 0.0
    return out


def _cross_into(out: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a0, a1, a2, b0, b1, b2 = a[0], a[1], a[2], b[0], b[1], b[2]
    out[0] = a1 * b2 - a2 * b1
    out[1] = a2 * b0 - a0 * b2
    out[2] = a0 * b1 - a1 * b0
    return out


def rot_x(a: float) -> np.ndarray:
    """Elementary rotation about x by a [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Elementary rotation about y by a [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Elementary rotation about z by a [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_zyx_into(out: np.ndarray, psi: float, theta: float, phi: float) -> np.ndarray:
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(theta), math.sin(theta)
    cph, sph = math.cos(phi), math.sin(phi)
    out[0, 0] = cps * cth
    out[0, 1] = sph * sth * cps - sps * cph
    out[0, 2] = sps * sph + cps * sth * cph
    out[1, 0] = sps * cth
    out[1, 1] = cps * cph + sps * sth * sph
    out[1, 2] = sps * sth * cph - cps * sph
    out[2, 0] = -sth
    out[2, 1] = cth * sph
    out[2, 2] = cth * cph
    return out


def rot_zyx(psi: float, theta: float, phi: float) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi) (eq:Rb); maps body-frame vectors to the world frame."""
    return _rot_zyx_into(np.empty((3, 3)), psi, theta, phi)


def zyx_from_rot(R: np.ndarray) -> Tuple[float, float, float]:
    """(psi, theta, phi) [rad] with rot_zyx(psi, theta, phi) == R; theta in [-pi/2, pi/2].

    At the gimbal lock (|cos theta| ~ 0) phi is set to 0 and psi absorbs the rotation.
    """
    theta = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if math.hypot(R[0, 0], R[1, 0]) < 1e-12:
        return math.atan2(-R[0, 1], R[1, 1]), theta, 0.0
    return math.atan2(R[1, 0], R[0, 0]), theta, math.atan2(R[2, 1], R[2, 2])


def _T_into(out: np.ndarray, psi: float, theta: float) -> np.ndarray:
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(theta), math.sin(theta)
    out[0, 0] = 0.0
    out[0, 1] = -sps
    out[0, 2] = cps * cth
    out[1, 0] = 0.0
    out[1, 1] = cps
    out[1, 2] = sps * cth
    out[2, 0] = 1.0
    out[2, 1] = 0.0
    out[2, 2] = -sth
    return out


def euler_rate_matrix(psi: float, theta: float) -> np.ndarray:
    """T(Phi) of eq:Tb: omega (world) = T [dpsi, dtheta, dphi]."""
    return _T_into(np.empty((3, 3)), psi, theta)


def _dT_into(out: np.ndarray, psi: float, theta: float, dpsi: float, dtheta: float) -> np.ndarray:
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(theta), math.sin(theta)
    out[:, 0] = 0.0
    out[0, 1] = -cps * dpsi
    out[1, 1] = -sps * dpsi
    out[2, 1] = 0.0
    out[0, 2] = -sps * cth * dpsi - cps * sth * dtheta
    out[1, 2] = cps * cth * dpsi - sps * sth * dtheta
    out[2, 2] = -cth * dtheta
    return out


def euler_rate_matrix_dot(psi: float, theta: float, dpsi: float, dtheta: float) -> np.ndarray:
    """dT/dt of eq:Tb for Euler rates (dpsi, dtheta) [rad/s]."""
    return _dT_into(np.empty((3, 3)), psi, theta, dpsi, dtheta)


def _Tinv_into(out: np.ndarray, psi: float, theta: float) -> np.ndarray:
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(theta), math.sin(theta)
    if abs(cth) < EULER_SINGULAR_COS:
        raise ValueError(f'ZYX Euler-rate map singular at theta = {theta!r} rad (cos theta = {cth:.3g})')
    t = sth / cth
    out[0, 0] = cps * t
    out[0, 1] = sps * t
    out[0, 2] = 1.0
    out[1, 0] = -sps
    out[1, 1] = cps
    out[1, 2] = 0.0
    out[2, 0] = cps / cth
    out[2, 1] = sps / cth
    out[2, 2] = 0.0
    return out


def euler_rate_matrix_inv(psi: float, theta: float) -> np.ndarray:
    """T(Phi)^-1: [dpsi, dtheta, dphi] = T^-1 omega; ValueError at cos(theta) = 0."""
    return _Tinv_into(np.empty((3, 3)), psi, theta)


# --------------------------------------------------------------------------------------------
# The robot
# --------------------------------------------------------------------------------------------

class Kinematics:
    """Kinematics of the quadrotor + 2-DOF arm for one :class:`RobotParams`."""

    def __init__(self, robot: RobotParams) -> None:
        self.robot = robot
        self.L0, self.L1, self.L2 = robot.L0, robot.L1, robot.L2
        self._R_WB = np.empty((3, 3))
        self._T = np.empty((3, 3))
        self._dT = np.empty((3, 3))
        self._Jb = np.empty((6, 2))     # J^b_eb of eq:vbeb (body frame)
        self._dJb = np.empty((6, 2))
        self._p_BE = np.empty(3)
        self._rotors_B = robot.rotors.positions.copy()
        self._rotors_B.setflags(write=False)
        self._ws = KinematicState()     # work state of the convenience wrappers of evaluate()
        self._compiled: bool = compiled.enabled()
        """evaluate() runs the compiled kernel (compiled.kinematics_evaluate), equal to the Python
        expressions to round-off; False: numba missing or QUADMANIP_COMPILED=0."""
        self._zero8 = np.zeros(8)
        if self._compiled:      # compile or load from numba's cache now, not at the first tick
            self.evaluate(np.zeros(8), self._zero8, KinematicState())

    # ---- arm in the body frame (eq:vbeb) ------------------------------------------------------
    def p_eb(self, theta: np.ndarray) -> np.ndarray:
        """p^b_eb: end-effector position in the body frame [m] (eq:pe)."""
        return self._p_eb_into(np.empty(3), theta[0], theta[1])

    def _p_eb_into(self, out: np.ndarray, t1: float, t2: float) -> np.ndarray:
        c1, s1, c2, s2 = math.cos(t1), math.sin(t1), math.cos(t2), math.sin(t2)
        L0, L1, L2 = self.L0, self.L1, self.L2
        out[0] = -L2 * s2
        out[1] = (L1 + L2 * c2) * s1
        out[2] = -L0 - (L1 + L2 * c2) * c1
        return out

    def R_eb(self, theta: np.ndarray) -> np.ndarray:
        """R^b_e = Rx(theta1) Ry(theta2) (eq:Re_cpct)."""
        c1, s1 = math.cos(theta[0]), math.sin(theta[0])
        c2, s2 = math.cos(theta[1]), math.sin(theta[1])
        return np.array([[c2, 0.0, s2],
                         [s1 * s2, c1, -s1 * c2],
                         [-c1 * s2, s1, c1 * c2]])

    def arm_jacobian_body(self, theta: np.ndarray) -> np.ndarray:
        """J^b_eb (6,2) of eq:vbeb: v^b_eb = [dp^b_eb; omega^b_eb] = J^b_eb dTheta (body frame)."""
        return self._Jb_into(np.empty((6, 2)), theta[0], theta[1])

    def _Jb_into(self, J: np.ndarray, t1: float, t2: float) -> np.ndarray:
        c1, s1, c2, s2 = math.cos(t1), math.sin(t1), math.cos(t2), math.sin(t2)
        L1, L2 = self.L1, self.L2
        a = L1 + L2 * c2
        J[0, 0] = 0.0
        J[1, 0] = a * c1
        J[2, 0] = a * s1
        J[0, 1] = -L2 * c2
        J[1, 1] = -L2 * s1 * s2
        J[2, 1] = L2 * c1 * s2
        J[3, 0], J[4, 0], J[5, 0] = 1.0, 0.0, 0.0      # joint-1 axis x_b
        J[3, 1], J[4, 1], J[5, 1] = 0.0, c1, s1        # joint-2 axis R_B1 e_y
        return J

    def arm_jacobian_body_dot(self, theta: np.ndarray, dtheta: np.ndarray) -> np.ndarray:
        """d/dt J^b_eb (6,2) for joint rates dtheta [rad/s]."""
        return self._dJb_into(np.empty((6, 2)), theta[0], theta[1], dtheta[0], dtheta[1])

    def _dJb_into(self, dJ: np.ndarray, t1: float, t2: float, d1: float, d2: float) -> np.ndarray:
        c1, s1, c2, s2 = math.cos(t1), math.sin(t1), math.cos(t2), math.sin(t2)
        L1, L2 = self.L1, self.L2
        a = L1 + L2 * c2
        dJ[0, 0] = 0.0
        dJ[1, 0] = -a * s1 * d1 - L2 * s2 * c1 * d2
        dJ[2, 0] = a * c1 * d1 - L2 * s2 * s1 * d2
        dJ[0, 1] = L2 * s2 * d2
        dJ[1, 1] = -L2 * c1 * s2 * d1 - L2 * s1 * c2 * d2
        dJ[2, 1] = -L2 * s1 * s2 * d1 + L2 * c1 * c2 * d2
        dJ[3, 0] = dJ[4, 0] = dJ[5, 0] = 0.0
        dJ[3, 1] = 0.0
        dJ[4, 1] = -s1 * d1
        dJ[5, 1] = c1 * d1
        return dJ

    def joint_positions_body(self, theta: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(p_B_J1, p_B_J2): joint positions in the body frame [m]."""
        c1, s1 = math.cos(theta[0]), math.sin(theta[0])
        p1 = np.array([0.0, 0.0, -self.L0])
        p2 = np.array([0.0, self.L1 * s1, -self.L0 - self.L1 * c1])
        return p1, p2

    def link_com_positions_body(self, theta: np.ndarray) -> np.ndarray:
        """(3,3) rows: CoMs of link 0 (fixed mount, mid-way base CoM -> joint 1), link 1 and
        link 2 (mid-length, thin-rod model of paper.params.yaml) in the body frame [m]."""
        c1, s1, c2, s2 = (math.cos(theta[0]), math.sin(theta[0]),
                          math.cos(theta[1]), math.sin(theta[1]))
        L0, L1, L2 = self.L0, self.L1, self.L2
        h = 0.5 * L2
        return np.array([[0.0, 0.0, -0.5 * L0],
                         [0.0, 0.5 * L1 * s1, -L0 - 0.5 * L1 * c1],
                         [-h * s2, (L1 + h * c2) * s1, -L0 - (L1 + h * c2) * c1]])

    def com_body(self, theta: np.ndarray) -> np.ndarray:
        """Whole-system CoM in the body frame [m] (base CoM at the origin)."""
        m = self.robot.arm.link_masses
        return (m @ self.link_com_positions_body(theta)) / self.robot.total_mass

    @property
    def rotor_positions_body(self) -> np.ndarray:
        """(4,3) rotor hub positions in the body frame [m] (read-only)."""
        return self._rotors_B

    # ---- everything at once (hot path) --------------------------------------------------------
    def _pose(self, q) -> tuple:
        """Scalar pose terms at q, on Python floats (numpy calls on 3-vectors cost more in overhead
        than in arithmetic): (trig of psi, theta and the arm joints, a = L1 + L2 c2), R_b (row-major,
        eq:Rb), p^b_eb (eq:pe), r = R_b p^b_eb, p_e, R_e = R_b R^b_e (row-major, eq:Re_cpct)."""
        x, y, z, psi, th, ph, t1, t2 = q.tolist() if isinstance(q, np.ndarray) else [float(v) for v in q]
        cps, sps = math.cos(psi), math.sin(psi)
        cth, sth = math.cos(th), math.sin(th)
        cph, sph = math.cos(ph), math.sin(ph)
        c1, s1, c2, s2 = math.cos(t1), math.sin(t1), math.cos(t2), math.sin(t2)
        # R_b, the expressions of _rot_zyx_into
        r00, r01, r02 = cps * cth, sph * sth * cps - sps * cph, sps * sph + cps * sth * cph
        r10, r11, r12 = sps * cth, cps * cph + sps * sth * sph, sps * sth * cph - cps * sph
        r20, r21, r22 = -sth, cth * sph, cth * cph
        # p^b_eb, the expressions of _p_eb_into
        L0, L1, L2 = self.L0, self.L1, self.L2
        a = L1 + L2 * c2
        px, py, pz = -L2 * s2, a * s1, -L0 - a * c1
        rx = r00 * px + r01 * py + r02 * pz
        ry = r10 * px + r11 * py + r12 * pz
        rz = r20 * px + r21 * py + r22 * pz
        # R^b_e = Rx(theta1) Ry(theta2) = [[c2, 0, s2], [s1 s2, c1, -s1 c2], [-c1 s2, s1, c1 c2]]
        b10, b20, b12, b22 = s1 * s2, -c1 * s2, -s1 * c2, c1 * c2
        e = (r00 * c2 + r01 * b10 + r02 * b20, r01 * c1 + r02 * s1, r00 * s2 + r01 * b12 + r02 * b22,
             r10 * c2 + r11 * b10 + r12 * b20, r11 * c1 + r12 * s1, r10 * s2 + r11 * b12 + r12 * b22,
             r20 * c2 + r21 * b10 + r22 * b20, r21 * c1 + r22 * s1, r20 * s2 + r21 * b12 + r22 * b22)
        return ((cps, sps, cth, sth, c1, s1, c2, s2, a), (r00, r01, r02, r10, r11, r12, r20, r21, r22),
                (px, py, pz), (rx, ry, rz), (x + rx, y + ry, z + rz), e)

    @staticmethod
    def _zyx(e: tuple) -> Tuple[float, float, float]:
        """:func:`zyx_from_rot` of a row-major 3x3 tuple."""
        h = math.hypot(e[0], e[3])
        theta = math.atan2(-e[6], h)
        if h < 1e-12:
            return math.atan2(-e[1], e[4]), theta, 0.0
        return math.atan2(e[3], e[0]), theta, math.atan2(e[7], e[8])

    def evaluate(self, q: np.ndarray, dq: Optional[np.ndarray] = None,
                 out: Optional['KinematicState'] = None, derivatives: bool = True
                 ) -> 'KinematicState':
        """Fill ``out`` (or a new :class:`KinematicState`) with all quantities at (q, dq) in one
        pass: pose, chi_e, J_v, J_zeta, J_sigma, J_chi, Q_e, Q_e^-1 and, if dq is given, v_e,
        dchi_e and (if ``derivatives``) dJ_v, dJ_zeta, dJ_sigma, dQ_e. No allocation when
        ``out`` is passed. Raises ValueError at cos(theta_e) = 0 (eq:xedot singular).

        The formulas of the individual methods, evaluated on Python floats (equal to them to
        round-off) and written into the state's arrays once each; by default in one compiled call
        (``compiled.kinematics_evaluate``, the same expressions)."""
        s = KinematicState() if out is None else out
        if self._compiled:
            qa = q if type(q) is np.ndarray and q.dtype == np.float64 else np.asarray(q, dtype=np.float64)
            if dq is None:
                dqa, mode = self._zero8, 0
            else:
                dqa = dq if type(dq) is np.ndarray and dq.dtype == np.float64 else np.asarray(dq, dtype=np.float64)
                mode = 2 if derivatives else 1
            if compiled.kinematics_evaluate(s.buf, qa, dqa, self.L0, self.L1, self.L2, mode,
                                            EULER_SINGULAR_COS):
                the = float(s.chi_e[4])
                raise ValueError(f'ZYX Euler-rate map singular at theta = {the!r} rad '
                                 f'(cos theta = {math.cos(the):.3g})')
            s.has_rates = dq is not None
            return s
        return self._evaluate_python(q, dq, s, derivatives)

    def _evaluate_python(self, q, dq, s: 'KinematicState', derivatives: bool) -> 'KinematicState':
        """``evaluate`` on Python floats (the path without numba; the reference of the kernel)."""
        (cps, sps, cth, sth, c1, s1, c2, s2, a), R, p, r, pe, e = self._pose(q)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
        rx, ry, rz = r
        L2 = self.L2
        s.R_WB[:] = (R[0:3], R[3:6], R[6:9])
        t02, t12 = cps * cth, sps * cth
        s.T_b[:] = ((0.0, -sps, t02), (0.0, cps, t12), (1.0, 0.0, -sth))      # eq:Tb
        s.p_BE[:] = p
        s.r_WE[:] = r
        s.p_WE[:] = pe
        s.R_WE[:] = (e[0:3], e[3:6], e[6:9])
        pse, the, phe = self._zyx(e)
        s.chi_e[:] = (pe[0], pe[1], pe[2], pse, the, phe)
        # J_v = [J_b Q_b | J_eb] (eq:veph). Column j of -Skew(r) T_b is T_b[:, j] x r;
        # J_eb = blkdiag(R_b, R_b) J^b_eb with J^b_eb,lin = [[0, k0], [j10, k1], [j20, k2]],
        # J^b_eb,ang = [[1, 0], [0, c1], [0, s1]] (_Jb_into).
        j10, j20 = a * c1, a * s1
        k0, k1, k2 = -L2 * c2, -L2 * s1 * s2, L2 * c1 * s2
        s.J_v[:] = ((1.0, 0.0, 0.0, -ry, cps * rz, t12 * rz + sth * ry,
                     r01 * j10 + r02 * j20, r00 * k0 + r01 * k1 + r02 * k2),
                    (0.0, 1.0, 0.0, rx, sps * rz, -sth * rx - t02 * rz,
                     r11 * j10 + r12 * j20, r10 * k0 + r11 * k1 + r12 * k2),
                    (0.0, 0.0, 1.0, 0.0, -sps * ry - cps * rx, t02 * ry - t12 * rx,
                     r21 * j10 + r22 * j20, r20 * k0 + r21 * k1 + r22 * k2),
                    (0.0, 0.0, 0.0, 0.0, -sps, t02, r00, r01 * c1 + r02 * s1),
                    (0.0, 0.0, 0.0, 0.0, cps, t12, r10, r11 * c1 + r12 * s1),
                    (0.0, 0.0, 0.0, 1.0, 0.0, -sth, r20, r21 * c1 + r22 * s1))
        J = s.J_v
        np.take(J, ZETA_IDX, axis=1, out=s.J_zeta)
        np.take(J, SIGMA_IDX, axis=1, out=s.J_sigma)
        # eq:xedot: Q_e = blkdiag(I3, T(Phi_e)), Q_e^-1 = blkdiag(I3, T(Phi_e)^-1) (_T_into, _Tinv_into)
        cpe, spe, cte, ste = math.cos(pse), math.sin(pse), math.cos(the), math.sin(the)
        s.Q_e[3:6, 3:6] = ((0.0, -spe, cpe * cte), (0.0, cpe, spe * cte), (1.0, 0.0, -ste))
        if abs(cte) < EULER_SINGULAR_COS:
            raise ValueError(f'ZYX Euler-rate map singular at theta = {the!r} rad (cos theta = {cte:.3g})')
        tt = ste / cte
        Tinv = s.Q_e_inv[3:6, 3:6]
        Tinv[:] = ((cpe * tt, spe * tt, 1.0), (-spe, cpe, 0.0), (cpe / cte, spe / cte, 0.0))
        Jc = s.J_chi
        Jc[0:3] = J[0:3]
        np.matmul(Tinv, J[3:6], out=Jc[3:6])
        s.has_rates = dq is not None
        if dq is None:
            return s
        np.matmul(J, dq, out=s.v_e)
        np.matmul(Jc, dq, out=s.dchi_e)
        if not derivatives:
            return s
        dpsi, dth, dph, d1, d2 = (dq.tolist() if isinstance(dq, np.ndarray) else [float(v) for v in dq])[3:8]
        # dT_b (the expressions of _dT_into)
        u01, u11 = -cps * dpsi, -sps * dpsi
        u02 = -sps * cth * dpsi - cps * sth * dth
        u12 = cps * cth * dpsi - sps * sth * dth
        u22 = -cth * dth
        s.dT_b[:] = ((0.0, u01, u02), (0.0, u11, u12), (0.0, 0.0, u22))
        # d/dt J^b_eb (the expressions of _dJb_into): lin [[0, n0], [m10, n1], [m20, n2]],
        # ang [[0, 0], [0, w41], [0, w51]]
        m10 = -a * s1 * d1 - L2 * s2 * c1 * d2
        m20 = a * c1 * d1 - L2 * s2 * s1 * d2
        n0 = L2 * s2 * d2
        n1 = -L2 * c1 * s2 * d1 - L2 * s1 * c2 * d2
        n2 = -L2 * s1 * s2 * d1 + L2 * c1 * c2 * d2
        w41, w51 = -s1 * d1, c1 * d1
        # omega_b = T_b dPhi_b, dR_b = Skew(omega_b) R_b = [g_ij], dr = omega_b x r + R_b J^b_eb,lin dTheta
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
        # dJ_v: d(-Skew(r) T_b)[:, j] = T_b[:, j] x dr + dT_b[:, j] x r; d(R_b J^b_eb) = dR_b J^b_eb + R_b dJ^b_eb
        s.dJ_v[:] = ((0.0, 0.0, 0.0, -dry, cps * drz + u11 * rz,
                      (t12 * drz + sth * dry) + (u12 * rz - u22 * ry),
                      (g01 * j10 + g02 * j20) + (r01 * m10 + r02 * m20),
                      (g00 * k0 + g01 * k1 + g02 * k2) + (r00 * n0 + r01 * n1 + r02 * n2)),
                     (0.0, 0.0, 0.0, drx, sps * drz - u01 * rz,
                      (-sth * drx - t02 * drz) + (u22 * rx - u02 * rz),
                      (g11 * j10 + g12 * j20) + (r11 * m10 + r12 * m20),
                      (g10 * k0 + g11 * k1 + g12 * k2) + (r10 * n0 + r11 * n1 + r12 * n2)),
                     (0.0, 0.0, 0.0, 0.0, (-sps * dry - cps * drx) + (u01 * ry - u11 * rx),
                      (t02 * dry - t12 * drx) + (u02 * ry - u12 * rx),
                      (g21 * j10 + g22 * j20) + (r21 * m10 + r22 * m20),
                      (g20 * k0 + g21 * k1 + g22 * k2) + (r20 * n0 + r21 * n1 + r22 * n2)),
                     (0.0, 0.0, 0.0, 0.0, u01, u02, g00, (g01 * c1 + g02 * s1) + (r01 * w41 + r02 * w51)),
                     (0.0, 0.0, 0.0, 0.0, u11, u12, g10, (g11 * c1 + g12 * s1) + (r11 * w41 + r12 * w51)),
                     (0.0, 0.0, 0.0, 0.0, 0.0, u22, g20, (g21 * c1 + g22 * s1) + (r21 * w41 + r22 * w51)))
        dJ = s.dJ_v
        np.take(dJ, ZETA_IDX, axis=1, out=s.dJ_zeta)
        np.take(dJ, SIGMA_IDX, axis=1, out=s.dJ_sigma)
        dc3, dc4 = s.dchi_e[3:5].tolist()
        s.dQ_e[3:6, 3:6] = ((0.0, -cpe * dc3, -spe * cte * dc3 - cpe * ste * dc4),
                            (0.0, -spe * dc3, cpe * cte * dc3 - spe * ste * dc4),
                            (0.0, 0.0, -cte * dc4))
        return s

    # ---- world frame (eq:pe, eq:Re_cpct) ------------------------------------------------------
    def base_to_ee(self, q: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(p_e [m], R_e) in the world frame: p_e = p_b + R_b p^b_eb (eq:pe), R_e = R_b R^b_e."""
        R_WB = rot_zyx(q[3], q[4], q[5])
        p_WE = q[0:3] + R_WB @ self._p_eb_into(self._p_BE, q[6], q[7])
        return p_WE, R_WB @ self.R_eb(q[6:8])

    def end_effector(self, q: np.ndarray) -> np.ndarray:
        """chi_e = [p_e, psi_e, theta_e, phi_e] (6,) [m, rad]; Euler angles wrapped to (-pi, pi]."""
        *_, p_WE, R_WE = self._pose(q)          # eq:pe, eq:Re_cpct on floats (as evaluate)
        return np.array((p_WE[0], p_WE[1], p_WE[2], *self._zyx(R_WE)))

    def body_point_jacobian(self, q: np.ndarray, p_B: np.ndarray) -> np.ndarray:
        """(3,8) J with d/dt (p_b + R_b p_B) = J dq for a point p_B fixed in the base body [m]."""
        R_WB = _rot_zyx_into(self._R_WB, q[3], q[4], q[5])
        T = _T_into(self._T, q[3], q[4])
        J = np.zeros((3, 8))
        J[0, 0] = J[1, 1] = J[2, 2] = 1.0
        J[:, 3:6] = -skew(R_WB @ p_B) @ T
        return J

    # ---- differential kinematics (eq:pde, eq:we, eq:ve, eq:veph, eq:vediv) --------------------
    def velocity_jacobian(self, q: np.ndarray) -> np.ndarray:
        """J_v (6,8) with v_e = [dp_e; omega_e] = J_v dq, columns in q order.

        J_v = [J_b Q_b | J_eb] (eq:veph): J_b Q_b = [[I3, -Skew(R_b p^b_eb) T_b], [O3, T_b]],
        J_eb = blkdiag(R_b, R_b) J^b_eb.
        """
        R_WB = _rot_zyx_into(self._R_WB, q[3], q[4], q[5])
        T = _T_into(self._T, q[3], q[4])
        r = R_WB @ self._p_eb_into(self._p_BE, q[6], q[7])      # R_b p^b_eb [m]
        Jb = self._Jb_into(self._Jb, q[6], q[7])
        J = np.zeros((6, 8))
        J[0, 0] = J[1, 1] = J[2, 2] = 1.0
        J[0:3, 3:6] = -skew(r) @ T
        J[3:6, 3:6] = T
        J[0:3, 6:8] = R_WB @ Jb[0:3]
        J[3:6, 6:8] = R_WB @ Jb[3:6]
        return J

    def velocity_jacobian_dot(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """d/dt J_v (6,8) along (q, dq) (analytic).

        With omega_b = T_b dPhi_b and r = R_b p^b_eb: dR_b = Skew(omega_b) R_b,
        dr = omega_b x r + R_b J^b_eb,lin dTheta, d(-Skew(r) T_b) = -Skew(dr) T_b - Skew(r) dT_b,
        d(R_b J^b_eb) = dR_b J^b_eb + R_b dJ^b_eb.
        """
        return self.evaluate(q, dq, self._ws).dJ_v.copy()

    def jacobians(self, q: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(J_zeta (6,6), J_sigma (6,2)) of eq:vediv: v_e = J_zeta dzeta + J_sigma dsigma."""
        J = self.velocity_jacobian(q)
        return J[:, ZETA_IDX], J[:, SIGMA_IDX]

    def ee_velocity(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """v_e = [dp_e; omega_e] (6,) [m/s, rad/s] (eq:ve)."""
        return self.velocity_jacobian(q) @ dq

    # ---- Euler-angle task space (eq:xedot) ----------------------------------------------------
    @staticmethod
    def Q_e(chi_e: np.ndarray) -> np.ndarray:
        """Q_e = blkdiag(I3, T(Phi_e)) (6,6): v_e = Q_e dchi_e (eq:xedot)."""
        Q = np.zeros((6, 6))
        Q[0, 0] = Q[1, 1] = Q[2, 2] = 1.0
        _T_into(Q[3:6, 3:6], chi_e[3], chi_e[4])
        return Q

    @staticmethod
    def Q_e_inv(chi_e: np.ndarray) -> np.ndarray:
        """Q_e^-1 = blkdiag(I3, T(Phi_e)^-1) (6,6); ValueError at cos(theta_e) = 0."""
        Q = np.zeros((6, 6))
        Q[0, 0] = Q[1, 1] = Q[2, 2] = 1.0
        _Tinv_into(Q[3:6, 3:6], chi_e[3], chi_e[4])
        return Q

    @staticmethod
    def Q_e_dot(chi_e: np.ndarray, dchi_e: np.ndarray) -> np.ndarray:
        """dQ_e/dt = blkdiag(O3, dT(Phi_e, dPhi_e)) (6,6)."""
        dQ = np.zeros((6, 6))
        _dT_into(dQ[3:6, 3:6], chi_e[3], chi_e[4], dchi_e[3], dchi_e[4])
        return dQ

    def task_jacobian(self, q: np.ndarray) -> np.ndarray:
        """J_chi (6,8): dchi_e = J_chi dq = Q_e^-1(Phi_e) J_v dq (eq:xedot)."""
        return self.evaluate(q, None, self._ws).J_chi.copy()

    def ee_rate(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """dchi_e (6,) [m/s, rad/s] (eq:xedot)."""
        return self.evaluate(q, dq, self._ws, derivatives=False).dchi_e.copy()

    def jacobian_derivatives(self, q: np.ndarray, dq: np.ndarray
                             ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dJ_zeta (6,6), dJ_sigma (6,2), dQ_e (6,6)): analytic time derivatives along (q, dq),
        as used by eq:qdd_des. dQ_e uses dPhi_e = (Q_e^-1 J_v dq)[3:6]."""
        s = self.evaluate(q, dq, self._ws)
        return s.dJ_zeta.copy(), s.dJ_sigma.copy(), s.dQ_e.copy()


class KinematicState:
    """Preallocated results of :meth:`Kinematics.evaluate` (overwritten on every call).

    Pose: R_WB, T_b (eq:Tb), p_BE (= p^b_eb), r_WE (= R_b p^b_eb), p_WE, R_WE, chi_e.
    Jacobians: J_v (6,8) [v_e = J_v dq], J_zeta (6,6), J_sigma (6,2), J_chi (6,8), Q_e, Q_e_inv.
    With rates: v_e, dchi_e, dT_b, dJ_v, dJ_zeta, dJ_sigma, dQ_e.
    """

    R_WB: np.ndarray
    T_b: np.ndarray
    dT_b: np.ndarray
    p_BE: np.ndarray
    r_WE: np.ndarray
    p_WE: np.ndarray
    R_WE: np.ndarray
    chi_e: np.ndarray
    J_v: np.ndarray
    J_zeta: np.ndarray
    J_sigma: np.ndarray
    J_chi: np.ndarray
    Q_e: np.ndarray
    Q_e_inv: np.ndarray
    v_e: np.ndarray
    dchi_e: np.ndarray
    dJ_v: np.ndarray
    dJ_zeta: np.ndarray
    dJ_sigma: np.ndarray
    dQ_e: np.ndarray

    def __init__(self) -> None:
        # every array is a view into one flat buffer (compiled.KINEMATIC_STATE_LAYOUT), so the
        # compiled evaluate takes one argument for all of them
        self.buf = np.zeros(compiled.KINEMATIC_STATE_SIZE)
        o = 0
        for name, shape in compiled.KINEMATIC_STATE_LAYOUT:
            n = int(np.prod(shape))
            setattr(self, name, self.buf[o:o + n].reshape(shape))
            o += n
        self.Q_e[:] = np.eye(6)
        self.Q_e_inv[:] = np.eye(6)
        self.has_rates = False
