"""Actuator inputs -> generalized forces: eq:N, eq:H, tau = B u (eq:dyn_gen), rotor gyroscopics.

u = [F1, F2, F3, F4, tau_m1, tau_m2] (rotor thrusts [N] along +z_b, servo torques [N m]).

Row order of the body moments (docs/deviations.md, "Model"): eq:N lists rows 4..6 as the body
moments about (z_b, y_b, x_b) = (yaw, pitch, roll) -- row 4 holds the drag moments gamma_j, row 5
the +-d thrust arms about y_b, row 6 about x_b -- while eq:H multiplies rows 4..6 by T_b^T R_b,
which maps a body moment ordered (x_b, y_b, z_b) to the Euler-angle generalized force. We keep
:func:`N_matrix` exactly as printed and build B = H(q) P N with P the permutation that reverses
rows 4..6 to (x_b, y_b, z_b). This B is the generalized force of the rotors and servos
(verified in the tests against the virtual work of each rotor's force point and drag moment).
"""
from __future__ import annotations

from typing import Optional, Union

import numpy as np

from . import compiled
from .kinematics import _rot_zyx_into, _T_into
from .params import ParameterError, Params, RobotParams

__all__ = ['N_matrix', 'H_matrix', 'InputMap', 'hover_input', 'N_ROW_PERMUTATION']

#: P N reorders eq:N's rows to [Fx, Fy, Fz, Mx, My, Mz, tau_m1, tau_m2] (body frame).
N_ROW_PERMUTATION = np.array([0, 1, 2, 5, 4, 3, 6, 7])


def N_matrix(robot: RobotParams) -> np.ndarray:
    """eq:N exactly as printed (8,6); rows 4..6 are (z_b, y_b, x_b) moments, gamma_j = KM_j/KF_j."""
    d = robot.rotors.arm_length
    g = robot.rotors.gamma
    N = np.zeros((8, 6))
    N[2, 0:4] = 1.0
    N[3, 0:4] = [g[0], -g[1], g[2], -g[3]]
    N[4, 0:4] = [-d, 0.0, d, 0.0]
    N[5, 0:4] = [0.0, -d, 0.0, d]
    N[6, 4] = 1.0
    N[7, 5] = 1.0
    return N


def H_matrix(q: np.ndarray) -> np.ndarray:
    """eq:H (8,8) = blkdiag(R_b, T_b^T R_b, I2)."""
    H = np.zeros((8, 8))
    R = _rot_zyx_into(H[0:3, 0:3], q[3], q[4], q[5])
    T = _T_into(np.empty((3, 3)), q[3], q[4])
    H[3:6, 3:6] = T.T @ R
    H[6, 6] = H[7, 7] = 1.0
    return H


def _body_wrench_from_geometry(robot: RobotParams) -> np.ndarray:
    """(6,4) body wrench [F; M] (x,y,z order) per unit rotor thrust, from the rotor positions and
    spin directions of the parameter file (thrust along +z_b, drag reaction -spin KM Omega^2)."""
    r = robot.rotors
    W = np.zeros((6, 4))
    W[2] = 1.0
    W[3] = r.position_y              # (r x e_z)_x = r_y
    W[4] = -r.position_x             # (r x e_z)_y = -r_x
    W[5] = -r.spin * r.gamma
    return W


class InputMap:
    """B(q) = H(q) P N (8,6), B6 = B[2:8], rotor gyroscopic generalized force.

    ``actuator_scale`` (scalar or (6,)) multiplies the columns of N (the paper's 10 % actuator-loss
    step of the "Simulation Environment": scale 0.9).
    """

    def __init__(self, robot: RobotParams, actuator_scale: Union[float, np.ndarray] = 1.0) -> None:
        self.robot = robot
        self.N = N_matrix(robot)
        scale = np.broadcast_to(np.asarray(actuator_scale, dtype=np.float64), (6,))
        if not np.all(np.isfinite(scale)) or np.any(scale < 0):
            raise ParameterError(f'actuator_scale = {actuator_scale!r}: must be finite and >= 0')
        self.actuator_scale = scale.copy()
        self._check_layout()
        self._PN = self.N[N_ROW_PERMUTATION] * self.actuator_scale    # (8,6) body wrench layout
        self._Ir = robot.rotors.inertia
        self._spin = robot.rotors.spin.copy()
        self._kf = robot.rotors.k_thrust.copy()
        self._R = np.empty((3, 3))
        self._T = np.empty((3, 3))
        self._compiled = compiled.enabled()
        """B() by the compiled kernel (compiled.input_matrix), equal to the numpy products to round-off."""
        if self._compiled:      # compile or load from numba's cache now
            compiled.input_matrix(self._PN, 0.0, 0.0, 0.0, np.empty((8, 6)))

    def _check_layout(self) -> None:
        """eq:N assumes the '+' layout with arm d; the file's rotor positions/spins must agree."""
        W = _body_wrench_from_geometry(self.robot)
        PN = self.N[N_ROW_PERMUTATION][0:6, 0:4]
        err = np.abs(W - PN)
        if np.max(err) > 1e-9 * max(1.0, self.robot.rotors.arm_length):
            r = self.robot.rotors
            raise ParameterError(
                'parameters robot.rotors.position_x = {}, position_y = {}, spin = {}: must match '
                "eq:N's '+' layout with d = robot.rotors.arm_length = {} (rotor 1 at +x, 2 at -y, "
                '3 at -x, 4 at +y; spin -1, +1, -1, +1)'.format(
                    r.position_x.tolist(), r.position_y.tolist(), r.spin.tolist(), r.arm_length))

    def with_actuator_scale(self, actuator_scale: Union[float, np.ndarray]) -> 'InputMap':
        """A copy with another actuator scale."""
        return InputMap(self.robot, actuator_scale)

    # ---------------------------------------------------------------------------------------
    def body_wrench(self, u: np.ndarray) -> np.ndarray:
        """[F_B (3) N, M_B (3) N m about x_b, y_b, z_b, tau_m (2) N m] (8,) in the body frame."""
        return self._PN @ u

    def B(self, q: np.ndarray) -> np.ndarray:
        """B(q) (8,6): tau = B u, rows in q order (eq:dyn_gen with B = H P N)."""
        if self._compiled:
            B = np.empty((8, 6))
            compiled.input_matrix(self._PN, float(q[3]), float(q[4]), float(q[5]), B)
            return B
        return self._B_numpy(q)

    def _B_numpy(self, q: np.ndarray) -> np.ndarray:
        """``B`` by numpy products (the path without numba; the kernel's reference)."""
        R = _rot_zyx_into(self._R, q[3], q[4], q[5])
        T = _T_into(self._T, q[3], q[4])
        PN = self._PN
        B = np.empty((8, 6))
        B[0:3] = R @ PN[0:3]
        B[3:6] = (T.T @ R) @ PN[3:6]
        B[6:8] = PN[6:8]
        return B

    def B6(self, q: np.ndarray) -> np.ndarray:
        """B_6 = B(3:8, 1:6) of eq:ufinal (6,6): rows [z, psi, theta, phi, theta1, theta2]."""
        return self.B(q)[2:8]

    def rotor_speeds(self, u: np.ndarray) -> np.ndarray:
        """Omega_j = sqrt(F_j / KF_j) [rad/s] (eq:thrust), F_j clipped at >= 0 (after scaling)."""
        F = np.maximum(u[0:4] * self.actuator_scale[0:4], 0.0)
        return np.sqrt(F / self._kf)

    def rotor_gyro(self, q: np.ndarray, dq: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Generalized force (8,) of the rotor gyroscopic torque, to be added to B u.

        Body torque tau_B = -omega_B x h_B with h_B = Ir sum_j spin_j Omega_j e_z (rotor angular
        momentum relative to the body) and omega_B = R_b^T T_b dPhi_b; mapped by T_b^T R_b.
        The rotor spin-up reaction Ir dOmega/dt is not modelled (docs/deviations.md).
        """
        R = _rot_zyx_into(self._R, q[3], q[4], q[5])
        T = _T_into(self._T, q[3], q[4])
        h = self._Ir * float(self._spin @ self.rotor_speeds(u))     # [kg m^2/s] along z_b
        w = R.T @ (T @ dq[3:6])                                     # omega_B [rad/s]
        tau_B = np.array([-w[1] * h, w[0] * h, 0.0])                # -(w x h e_z)
        out = np.zeros(8)
        out[3:6] = T.T @ (R @ tau_B)
        return out


def hover_input(params: Union[Params, RobotParams], input_map: Optional[InputMap] = None
                ) -> np.ndarray:
    """u (6,) that holds the robot still at q = 0 (level, yaw 0, arm extended), dq = 0.

    At q = 0 all CoMs lie on the body z axis, so the generalized gravity is G = [0, 0, W, 0,...]
    with W = total mass * g; u solves B6(0) u = [W, 0, 0, 0, 0, 0]: zero body moments (the
    yaw drag moments cancel too) and zero servo torques.
    """
    robot = params.robot if isinstance(params, Params) else params
    imap = input_map if input_map is not None else InputMap(robot)
    rhs = np.zeros(6)
    rhs[0] = robot.weight
    return np.linalg.solve(imap.B6(np.zeros(8)), rhs)
