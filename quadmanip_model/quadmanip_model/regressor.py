"""Linear-in-parameters form of eq:dyn_gen for the FTRLS (eq:reg_tot, eq:SPRLS_thl).

``Y(q, dq, ddq, chi_e, dchi_e) h = M ddq + C dq + G + tau_l + tau_w`` with ``Y = [Y_i | Y_l | Y_w]``
and ``h = [h_i, h_l, h_w]``:

* ``Y_i h_i = M ddq + C dq + G`` (rigid body part). Pinocchio's joint-torque regressor has 10 columns per
  joint body, ``[m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]`` (first moments and
  inertia about the joint-frame origin, joint-frame axes). The five massless intermediate bodies of the
  floating-base chain are dropped (their parameters are structurally zero), leaving 30 columns for
  base (incl. the fixed mount link 0), link 1, link 2 (``reduction='bodies'``). The default
  ``reduction='base'`` further removes the 6 columns that are linear combinations of the others
  (Khalil's grouping rules: for each arm joint, the child's mass, its first moment along the joint
  axis and one inertia perpendicular to the axis are regrouped into the parent), leaving the 24 base
  parameters -- the count of the paper (``Y in R^{8x40}``: 24 + 12 + 4). The reduced columns are a
  plain selection of the 30, so ``Y_i`` costs nothing extra; ``h_i = K h_bodies`` with a constant
  ``K`` (exact closed form, see ``grouping_matrix``).
* ``Y_l = J_chi^T Y_e`` with ``Y_e = [diag(chi_e), diag(dchi_e)]`` (6 x 12) and ``h_l = [S_c diag, D_c diag]``
  so that ``F_e = Y_e h_l`` (eq:Tl, eq:SPRLS_thl) and ``tau_l = J_chi^T F_e``.
* ``Y_w h_w = tau_w = -[F_wx, F_wy, 0, ..., 0]`` (the wind acts at the base CoM, whose position is
  ``q[0:3]``), with ``F_wx = f_wx1 z^2 sin(theta) + f_wx2 z^2 cos(theta)`` and
  ``F_wy = f_wy1 z^2 sin(phi) + f_wy2 z^2 cos(phi)`` (eq:Fwxy), ``h_w = [f_wx1, f_wx2, f_wy1, f_wy2]``.

Units: generalized forces in N / N m; h_i in kg, kg m, kg m^2; h_l in N/m, N m/rad, N s/m, N m s/rad;
h_w in N/m^2.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import pinocchio as pin

from . import compiled
from .dynamics import BODY_JOINTS, NQ, Dynamics, ModelNumbers, body_inertias

PARAM_NAMES: tuple[str, ...] = ('m', 'mcx', 'mcy', 'mcz', 'Ixx', 'Ixy', 'Iyy', 'Ixz', 'Iyz', 'Izz')
"""Pinocchio's dynamic-parameter order (``Inertia.toDynamicParameters``), per body."""
BODY_NAMES: tuple[str, ...] = ('base', 'link1', 'link2')
TASK_NAMES: tuple[str, ...] = ('x', 'y', 'z', 'psi', 'theta', 'phi')
WIND_NAMES: tuple[str, ...] = ('f_wx1', 'f_wx2', 'f_wy1', 'f_wy2')

# Index in PARAM_NAMES of the inertia entries (matrix row, col) -> vector index.
_I_INDEX = {(0, 0): 4, (0, 1): 5, (1, 1): 6, (0, 2): 7, (1, 2): 8, (2, 2): 9}
# Arm joint axes (joint 1 about x, joint 2 about y; the joint frames are not rotated).
_AXIS_X = np.array([1.0, 0.0, 0.0])
_AXIS_Y = np.array([0.0, 1.0, 0.0])


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _add_inertia(col: np.ndarray, offset: int, inertia: np.ndarray) -> None:
    for (r, c), k in _I_INDEX.items():
        col[offset + k] += inertia[r, c]


def grouping_matrix(link_lengths: Sequence[float]) -> tuple[np.ndarray, list[int]]:
    """Khalil's regrouping of the 30 body parameters into 24 base parameters, closed form.

    For arm joint j (axis ``a``, position ``p`` in the parent frame, identity rotation), the child's
    mass ``m``, first moment along the axis ``h_a`` and one perpendicular inertia ``I_e`` do not act on
    their own: ``m`` acts like a point mass at ``p`` of the parent (``m``, ``m p``, ``-m S(p)^2``),
    ``h_a`` like a first moment ``h_a a`` at ``p`` (``-(S(p)S(a) + S(a)S(p)) h_a``), and ``I_e`` like an
    axisymmetric inertia ``I_e (I3 - a a^T)`` of the parent minus ``I_e`` on the child's other
    perpendicular diagonal entry. Joint 1 (RX at ``[0,0,-L0]``) eliminates link1 ``m, mcx, Izz``;
    joint 2 (RY at ``[0,0,-L1]``) eliminates link2 ``m, mcy, Ixx``; applied tip first.

    Returns:
        (K (24, 30), keep): base parameters ``h_base = K h_bodies``; ``keep`` are the indices of the
        30 columns that remain (``Y_base = Y_bodies[:, keep]``).
    """
    L0, L1, _ = (float(v) for v in link_lengths)
    # (child offset, parent offset, axis, p, eliminated perpendicular idx, kept perpendicular idx)
    joints = ((20, 10, _AXIS_Y, np.array([0.0, 0.0, -L1]), 4, 9),   # joint 2, tip first
              (10, 0, _AXIS_X, np.array([0.0, 0.0, -L0]), 9, 6))    # joint 1
    G_total = np.eye(30)
    eliminated: list[int] = []
    for child, parent, a, p, i_elim, i_keep in joints:
        G = np.eye(30)
        axis = int(np.argmax(a))
        i_h = 1 + axis
        Sp, Sa = _skew(p), _skew(a)
        # mass
        col = np.zeros(30)
        col[parent + 0] += 1.0
        col[parent + 1:parent + 4] += p
        _add_inertia(col, parent, -Sp @ Sp)
        G[:, child + 0] = col
        # first moment along the axis
        col = np.zeros(30)
        col[parent + 1:parent + 4] += a
        _add_inertia(col, parent, -(Sp @ Sa + Sa @ Sp))
        G[:, child + i_h] = col
        # perpendicular inertia
        col = np.zeros(30)
        _add_inertia(col, parent, np.eye(3) - np.outer(a, a))
        col[child + i_keep] -= 1.0
        G[:, child + i_elim] = col
        G_total = G @ G_total
        eliminated += [child + 0, child + i_h, child + i_elim]
    keep = [i for i in range(30) if i not in eliminated]
    return G_total[keep, :], keep


def ee_task_jacobian(dynamics: Dynamics, q: np.ndarray) -> tuple[np.ndarray, pin.SE3]:
    """J_chi (6, 8) with dchi_e = J_chi dq (eq:xedot, dq in q order), and oMf of the end-effector.

    From Pinocchio's LOCAL_WORLD_ALIGNED frame Jacobian ``[dp_e; omega_e] = J dq`` and the ZYX rate map
    ``dPhi_e = T(Phi_e)^-1 omega_e`` with T of eq:Tb evaluated at the end-effector angles.
    Singular at theta_e = +-pi/2 (gimbal lock of the ZYX angles).
    """
    model, data = dynamics.model, dynamics.data
    J = pin.computeFrameJacobian(model, data, q, dynamics.ee_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    oMf = data.oMf[dynamics.ee_frame_id]
    R = oMf.rotation.tolist()  # python floats: scalar math is ~10x cheaper than on numpy scalars
    psi = math.atan2(R[1][0], R[0][0])
    theta = math.atan2(-R[2][0], math.hypot(R[0][0], R[1][0]))
    sp, cp, st, ct = math.sin(psi), math.cos(psi), math.sin(theta), math.cos(theta)
    # T^-1 of eq:Tb: [dpsi, dtheta, dphi] = T^-1 omega
    T_inv = np.array([[cp * st / ct, sp * st / ct, 1.0],
                      [-sp, cp, 0.0],
                      [cp / ct, sp / ct, 0.0]])
    J[3:6] = T_inv @ J[3:6]
    return J, oMf


def _f64(v) -> np.ndarray:
    """v as a float64 array (no copy when it is one)."""
    return v if type(v) is np.ndarray and v.dtype == np.float64 else np.asarray(v, dtype=np.float64)


class Regressor:
    """Regressor of eq:reg_tot, ``Y (8, n_h)``, column blocks ``[Y_i | Y_l | Y_w]``.

    Args:
        robot_params: ``RobotParams`` (or ``ModelNumbers``); only geometry and gravity enter Y.
        reduction: ``'base'`` (default, 24 identifiable base parameters) or ``'bodies'`` (30 columns:
            the 10 parameters of base, link 1, link 2).

    Attributes:
        n_i, n_l (= 12), n_w (= 4), n_h; slices sl_i, sl_l, sl_w; column_names (n_h names, base
        parameters that absorbed others carry the suffix ``_R``); K (n_i, 30) with h_i = K h_bodies.
    """

    n_l: int = 12
    n_w: int = 4

    def __init__(self, robot_params: Any, reduction: str = 'base') -> None:
        if reduction not in ('base', 'bodies'):
            raise ValueError(f"reduction = {reduction!r}: allowed 'base' | 'bodies'")
        self.reduction = reduction
        self.numbers = ModelNumbers.from_robot_params(robot_params)
        self.dynamics = Dynamics(self.numbers)  # own model/data workspace
        jid = self.dynamics.model.getJointId(BODY_JOINTS[0])
        self._c0 = 10 * (jid - 1)                # first regressor column of the base body
        body_names = [f'{b}.{p}' for b in BODY_NAMES for p in PARAM_NAMES]
        if reduction == 'base':
            self.K, keep = grouping_matrix(self.numbers.link_lengths)
            names_i = [body_names[k] + ('_R' if np.count_nonzero(self.K[r]) > 1 else '')
                       for r, k in enumerate(keep)]
        else:
            self.K, keep = np.eye(30), list(range(30))
            names_i = body_names
        self._cols = np.asarray(keep, dtype=int) + self._c0
        self.n_i: int = len(keep)
        self.n_h: int = self.n_i + self.n_l + self.n_w
        self.sl_i = slice(0, self.n_i)
        self.sl_l = slice(self.n_i, self.n_i + self.n_l)
        self.sl_w = slice(self.n_i + self.n_l, self.n_h)
        self.column_names: tuple[str, ...] = tuple(
            names_i + [f'S_c.{t}' for t in TASK_NAMES] + [f'D_c.{t}' for t in TASK_NAMES] + list(WIND_NAMES))
        self._Ye = np.zeros((6, 12))
        # Y() in one compiled call (compiled.regressor_Y) unless numba is missing or switched off
        self._kernel: tuple | None = None
        if compiled.enabled():
            ch = compiled.ChainArrays.from_model(self.dynamics.model, self.dynamics.ee_frame_id)
            self._kernel = (ch.as_tuple(), compiled.workspace(NQ), self._cols.astype(np.int64),
                            np.empty((NQ, 10 * NQ)), np.empty((6, 10)), np.empty((6, 10)), np.empty(3),
                            np.empty((3, 3)), np.empty((6, NQ)))
            # compile or load from the cache now, for a whole array and for a column block of a
            # wider one (the estimator's layout), not at the first tick
            z = np.zeros(NQ)
            self.Y(z, z, z, np.zeros(6), np.zeros(6))
            self.Y(z, z, z, np.zeros(6), np.zeros(6), out=np.zeros((NQ, self.n_h + 1))[:, :self.n_h])

    # --- blocks -----------------------------------------------------------------------------
    def Y_i(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """(8, n_i): Y_i h_i = M ddq + C dq + G (Pinocchio computeJointTorqueRegressor, column-reduced)."""
        Y = pin.computeJointTorqueRegressor(self.dynamics.model, self.dynamics.data, q, dq, ddq)
        return Y[:, self._cols]

    @staticmethod
    def Y_e(chi_e: np.ndarray, dchi_e: np.ndarray) -> np.ndarray:
        """(6, 12) = [diag(chi_e), diag(dchi_e)] so that F_e = Y_e h_l (eq:Tl, eq:SPRLS_thl)."""
        Ye = np.zeros((6, 12))
        idx = np.arange(6)
        Ye[idx, idx] = chi_e
        Ye[idx, idx + 6] = dchi_e
        return Ye

    def task_jacobian(self, q: np.ndarray) -> np.ndarray:
        """J_chi (6, 8), dchi_e = J_chi dq (see ``ee_task_jacobian``)."""
        return ee_task_jacobian(self.dynamics, q)[0]

    def Y_l(self, q: np.ndarray, chi_e: np.ndarray, dchi_e: np.ndarray) -> np.ndarray:
        """(8, 12) = J_chi(q)^T Y_e(chi_e, dchi_e) so that tau_l = Y_l h_l."""
        JT = self.task_jacobian(q).T
        return np.hstack((JT * np.asarray(chi_e)[None, :], JT * np.asarray(dchi_e)[None, :]))

    @staticmethod
    def Y_w(q: np.ndarray) -> np.ndarray:
        """(8, 4): Y_w(z, theta, phi) h_w = tau_w = -[F_wx, F_wy, 0, ...] (eq:Fwxy)."""
        Yw = np.zeros((NQ, 4))
        z, theta, phi = float(q[2]), float(q[4]), float(q[5])
        z2 = z * z
        Yw[0, 0], Yw[0, 1] = -z2 * math.sin(theta), -z2 * math.cos(theta)
        Yw[1, 2], Yw[1, 3] = -z2 * math.sin(phi), -z2 * math.cos(phi)
        return Yw

    # --- full regressor -------------------------------------------------------------------------
    def Y(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, chi_e: np.ndarray, dchi_e: np.ndarray,
          out: np.ndarray | None = None) -> np.ndarray:
        """(8, n_h) regressor of eq:reg_tot; written into ``out`` (8, n_h) if given, which is returned."""
        Y = np.empty((NQ, self.n_h)) if out is None else out
        k = self._kernel
        if k is not None:
            compiled.regressor_Y(k[0], k[1], _f64(q), _f64(dq), _f64(ddq), _f64(chi_e), _f64(dchi_e), k[2],
                                 Y, k[3], k[4], k[5], k[6], k[7], k[8])
            return Y
        return self._Y_python(q, dq, ddq, chi_e, dchi_e, Y)

    def _Y_python(self, q, dq, ddq, chi_e, dchi_e, Y: np.ndarray) -> np.ndarray:
        """``Y`` through Pinocchio and numpy (the path without numba; the kernel's reference)."""
        model, data = self.dynamics.model, self.dynamics.data
        # computeJointTorqueRegressor runs forwardKinematics at q, so the frame Jacobian can reuse it.
        Yfull = pin.computeJointTorqueRegressor(model, data, q, dq, ddq)
        Y[:, self.sl_i] = Yfull[:, self._cols]
        JT = ee_task_jacobian(self.dynamics, q)[0].T
        n_i = self.n_i
        np.multiply(JT, chi_e, out=Y[:, n_i:n_i + 6])
        np.multiply(JT, dchi_e, out=Y[:, n_i + 6:n_i + 12])
        Yw = Y[:, self.sl_w]
        Yw[:] = 0.0
        z, theta, phi = float(q[2]), float(q[4]), float(q[5])
        z2 = z * z
        Yw[0, 0], Yw[0, 1] = -z2 * math.sin(theta), -z2 * math.cos(theta)
        Yw[1, 2], Yw[1, 3] = -z2 * math.sin(phi), -z2 * math.cos(phi)
        return Y

    # --- parameters -----------------------------------------------------------------------------
    def h_bodies(self, robot_params: Any = None, inertia_scale: float = 1.0) -> np.ndarray:
        """(30,) Pinocchio dynamic parameters of base (incl. mount), link 1, link 2."""
        numbers = self.numbers if robot_params is None else ModelNumbers.from_robot_params(robot_params)
        return np.concatenate([I.toDynamicParameters() for I in body_inertias(numbers, inertia_scale)])

    def h_i(self, robot_params: Any = None, inertia_scale: float = 1.0) -> np.ndarray:
        """(n_i,) true rigid-body parameters (``K h_bodies``)."""
        return self.K @ self.h_bodies(robot_params, inertia_scale)

    def h_true(self, robot_params: Any, stiffness: Sequence[float], damping: Sequence[float],
               wind_coefficients: Sequence[float], inertia_scale: float = 1.0) -> np.ndarray:
        """(n_h,) = [h_i, S_c diag (6), D_c diag (6), f_wx1, f_wx2, f_wy1, f_wy2].

        ``robot_params=None`` uses the parameters this Regressor was built with. Pass zeros for
        ``wind_coefficients`` when the wind is disabled, zeros for S_c, D_c without contact.
        """
        h = np.empty(self.n_h)
        h[self.sl_i] = self.h_i(robot_params, inertia_scale)
        h[self.sl_l] = np.concatenate((np.asarray(stiffness, float).ravel(), np.asarray(damping, float).ravel()))
        h[self.sl_w] = np.asarray(wind_coefficients, float).ravel()
        return h
