"""Rigid-body dynamics of the quadrotor-manipulator on Pinocchio (eq:dyn_gen, eq:M_pro, eq:d/dt_pro).

The robot is one kinematic chain of eight 1-DOF joints::

    world -PX-PY-PZ- . -RZ- . -RY- . -RX- base(+mount link 0) -RX(joint 1)- link 1 -RY(joint 2)- link 2 - ee

The five intermediate bodies are massless.  With ``q = [x, y, z, psi, theta, phi, theta1, theta2]``
the base orientation is ``R_b = Rz(psi) Ry(theta) Rx(phi)`` (eq:Rb) and Pinocchio's ``v`` is exactly
``dq`` of the paper, so ``M(q) ddq + C(q, dq) dq + G(q) = tau`` is eq:dyn_gen without the external terms
(``tau_w``, ``tau_l`` are added by the caller; see ``environment.py``).

Body inertias (SI units):

* base: point-symmetric body of mass ``m`` [kg], inertia ``diag(Ix, Iy, Iz)`` [kg m^2] about the base CoM
  (the base frame origin), plus the fixed arm mount (link 0, mass ``m0``) as a uniform solid cylinder of
  radius ``r`` from ``[0, 0, 0]`` to ``[0, 0, -L0]`` -- both lumped on the RX joint;
* link 1: uniform cylinder, mass ``m1``, length ``L1`` along ``-z`` of the joint-1 frame, CoM at ``-L1/2``;
* link 2: uniform cylinder, mass ``m2``, length ``L2`` along ``-z`` of the joint-2 frame, CoM at ``-L2/2``.

Gravity is ``[0, 0, -g]`` in ``world`` (``robot.gravity``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

NQ: int = 8
"""Number of generalized coordinates (q = [x, y, z, psi, theta, phi, theta1, theta2])."""

BASE_JOINT: str = 'base_rx'
JOINT_NAMES: tuple[str, ...] = ('base_px', 'base_py', 'base_pz', 'base_rz', 'base_ry', BASE_JOINT,
                                'joint1', 'joint2')
"""Pinocchio joint names in q order (Pinocchio joint ids are index + 1; id 0 is the universe)."""
BODY_JOINTS: tuple[str, ...] = (BASE_JOINT, 'joint1', 'joint2')
"""Joints that carry a body with mass (base, link 1, link 2)."""
EE_FRAME: str = 'end_effector'


@dataclass(frozen=True)
class ModelNumbers:
    """The plain numbers the Pinocchio model is built from (SI units).

    Attributes:
        base_mass: m [kg].
        base_inertia: (Ix, Iy, Iz) [kg m^2] about the base CoM, body axes.
        link_lengths: (L0, L1, L2) [m].
        link_masses: (m0, m1, m2) [kg].
        link_radius: r [m], radius of the uniform cylinders that model the links.
        gravity: g [m/s^2] along world -z.
    """

    base_mass: float
    base_inertia: tuple[float, float, float]
    link_lengths: tuple[float, float, float]
    link_masses: tuple[float, float, float]
    link_radius: float
    gravity: float

    @classmethod
    def from_robot_params(cls, robot_params: Any) -> 'ModelNumbers':
        """Extract the numbers from ``quadmanip_model.params.RobotParams`` (or a ``ModelNumbers``)."""
        if isinstance(robot_params, ModelNumbers):
            return robot_params
        rp = robot_params
        return cls(
            base_mass=float(rp.base.mass),
            base_inertia=tuple(float(v) for v in np.asarray(rp.base.inertia).ravel()),  # type: ignore[arg-type]
            link_lengths=tuple(float(v) for v in np.asarray(rp.arm.link_lengths).ravel()),  # type: ignore[arg-type]
            link_masses=tuple(float(v) for v in np.asarray(rp.arm.link_masses).ravel()),  # type: ignore[arg-type]
            link_radius=float(rp.arm.link_radius),
            gravity=float(rp.gravity),
        )


def rod_inertia(mass: float, length: float, radius: float) -> pin.Inertia:
    """Uniform solid cylinder of ``mass`` [kg], ``length`` [m], ``radius`` [m] hanging along ``-z``
    from the frame origin: CoM at ``[0, 0, -length/2]``, ``Ixx = Iyy = m (3 r^2 + L^2) / 12``,
    ``Izz = m r^2 / 2`` about the CoM."""
    lever = np.array([0.0, 0.0, -0.5 * length])
    ixx = mass * (3.0 * radius ** 2 + length ** 2) / 12.0
    izz = 0.5 * mass * radius ** 2
    return pin.Inertia(mass, lever, np.diag([ixx, ixx, izz]))


def body_inertias(numbers: ModelNumbers, inertia_scale: float = 1.0) -> tuple[pin.Inertia, pin.Inertia,
                                                                                pin.Inertia]:
    """Spatial inertias (base incl. mount link 0, link 1, link 2), each in its joint frame, all masses
    and inertias multiplied by ``inertia_scale`` [-]."""
    n = numbers
    s = float(inertia_scale)
    L0, L1, L2 = n.link_lengths
    m0, m1, m2 = n.link_masses
    base = pin.Inertia(s * n.base_mass, np.zeros(3), s * np.diag(n.base_inertia))
    mount = rod_inertia(s * m0, L0, n.link_radius)
    return (base + mount, rod_inertia(s * m1, L1, n.link_radius), rod_inertia(s * m2, L2, n.link_radius))


def build_model(numbers: ModelNumbers, inertia_scale: float = 1.0) -> pin.Model:
    """Pinocchio model of the chain described in the module docstring (eq:dyn_gen).

    The end-effector operational frame ``EE_FRAME`` sits at ``[0, 0, -L2]`` of the joint-2 frame.
    """
    if not np.isfinite(inertia_scale) or inertia_scale <= 0.0:
        raise ValueError(f'inertia_scale = {inertia_scale!r}: must be a finite positive number')
    L0, L1, L2 = numbers.link_lengths
    model = pin.Model()
    model.name = 'quadmanip'
    model.gravity = pin.Motion(np.array([0.0, 0.0, -numbers.gravity]), np.zeros(3))
    eye = pin.SE3.Identity()
    joint_models = (pin.JointModelPX(), pin.JointModelPY(), pin.JointModelPZ(),
                    pin.JointModelRZ(), pin.JointModelRY(), pin.JointModelRX())
    parent, frame = 0, 0
    for name, jm in zip(JOINT_NAMES[:6], joint_models):
        parent = model.addJoint(parent, jm, eye, name)
        frame = model.addJointFrame(parent, frame)
    base_I, link1_I, link2_I = body_inertias(numbers, inertia_scale)
    model.appendBodyToJoint(parent, base_I, eye)
    frame = model.addBodyFrame('base_link', parent, eye, frame)

    j1 = model.addJoint(parent, pin.JointModelRX(), pin.SE3(np.eye(3), np.array([0.0, 0.0, -L0])), 'joint1')
    frame = model.addJointFrame(j1, frame)
    model.appendBodyToJoint(j1, link1_I, eye)
    frame = model.addBodyFrame('link1', j1, eye, frame)

    j2 = model.addJoint(j1, pin.JointModelRY(), pin.SE3(np.eye(3), np.array([0.0, 0.0, -L1])), 'joint2')
    frame = model.addJointFrame(j2, frame)
    model.appendBodyToJoint(j2, link2_I, eye)
    frame = model.addBodyFrame('link2', j2, eye, frame)

    model.addFrame(pin.Frame(EE_FRAME, j2, frame, pin.SE3(np.eye(3), np.array([0.0, 0.0, -L2])),
                             pin.FrameType.OP_FRAME))
    assert model.nq == NQ and model.nv == NQ
    return model


class Dynamics:
    """M, C, G of eq:dyn_gen for the quadrotor-manipulator, computed by Pinocchio.

    Args:
        robot_params: ``quadmanip_model.params.RobotParams`` (or a ``ModelNumbers``).
        inertia_scale: factor [-] on every mass and inertia (base, mount, links). Because M, C and G are
            all linear in the inertial parameters, this scales M, C and G together and keeps
            eq:d/dt_pro. It is the simulator's "10 % uncertainty" step (e.g. ``1.1``). For the literal
            reading "10 % on M(q) only" see ``mass_matrix_scaled`` / ``forward_mass_scaled``.

    Attributes:
        model: the Pinocchio model (constant after construction).
        data: the Pinocchio workspace, reused by every call (not thread-safe: one Dynamics per thread).
        ee_frame_id: Pinocchio frame id of the end-effector operational frame.

    All arrays are float64, q and dq of length 8, generalized forces in N (x, y, z) and N m (angles).
    Returned arrays are fresh copies (Pinocchio's Python binding copies on return).
    """

    def __init__(self, robot_params: Any, inertia_scale: float = 1.0) -> None:
        self.numbers: ModelNumbers = ModelNumbers.from_robot_params(robot_params)
        self.inertia_scale: float = float(inertia_scale)
        self.model: pin.Model = build_model(self.numbers, self.inertia_scale)
        self.data: pin.Data = self.model.createData()
        self.ee_frame_id: int = self.model.getFrameId(EE_FRAME)
        self.body_joint_ids: tuple[int, ...] = tuple(self.model.getJointId(n) for n in BODY_JOINTS)
        self._zero = np.zeros(NQ)

    def scaled(self, inertia_scale: float) -> 'Dynamics':
        """A new Dynamics with all masses and inertias multiplied by ``inertia_scale`` (relative to
        the parameter file, not to this instance's scale)."""
        return Dynamics(self.numbers, inertia_scale)

    @property
    def total_mass(self) -> float:
        """Total mass [kg] (base + mount + links, scaled)."""
        return float(sum(self.model.inertias[j].mass for j in self.body_joint_ids))

    # --- eq:dyn_gen terms ---------------------------------------------------------------------
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q) (8, 8), symmetric positive definite (eq:M_pro). CRBA."""
        return pin.crba(self.model, self.data, q)

    def mass_matrix_scaled(self, q: np.ndarray, scale: float) -> np.ndarray:
        """``scale * M(q)``: the literal reading "uncertainty of 10 % on M(q)" (C and G untouched).

        Note that a scaled M with an unscaled C breaks eq:d/dt_pro (dM/dt - 2C is no longer
        skew-symmetric); prefer ``Dynamics(params, inertia_scale)`` for a physically consistent plant.
        """
        return scale * pin.crba(self.model, self.data, q)

    def coriolis_matrix(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(q, dq) (8, 8) with dM/dt - 2C skew-symmetric (eq:d/dt_pro); C dq = bias - G."""
        return pin.computeCoriolisMatrix(self.model, self.data, q, dq)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """G(q) (8,) [N, N m]: generalized gravity force (the term on the left of eq:dyn_gen)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q)

    def bias(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(q, dq) dq + G(q) (8,), by RNEA with zero acceleration."""
        return pin.nonLinearEffects(self.model, self.data, q, dq)

    def forward(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """ddq (8,) solving M ddq = tau - C dq - G (ABA). ``tau`` is the total generalized force on the
        right of eq:dyn_gen, i.e. ``B u - tau_w - tau_l`` (+ rotor gyroscopic terms)."""
        return pin.aba(self.model, self.data, q, dq, tau)

    def forward_mass_scaled(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, scale: float) -> np.ndarray:
        """ddq solving ``(scale * M) ddq = tau - C dq - G`` (M-only uncertainty, see ``mass_matrix_scaled``).

        Exact and cheap: ``aba`` returns ``M^-1 (tau - C dq - G)``, so this is that divided by ``scale``.
        """
        return pin.aba(self.model, self.data, q, dq, tau) / scale

    def inverse(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """tau = M ddq + C dq + G (8,) (RNEA)."""
        return pin.rnea(self.model, self.data, q, dq, ddq)

    def energy(self, q: np.ndarray, dq: np.ndarray) -> tuple[float, float]:
        """(kinetic, potential) [J]; potential = sum_i m_i g z_ci (zero at z_ci = 0)."""
        kinetic = pin.computeKineticEnergy(self.model, self.data, q, dq)
        potential = pin.computePotentialEnergy(self.model, self.data, q)
        return float(kinetic), float(potential)

    # --- geometry (for cross-checks against kinematics.py) --------------------------------------
    def ee_placement(self, q: np.ndarray) -> pin.SE3:
        """oMf of the end-effector frame: ``.translation`` = p_e (eq:pe), ``.rotation`` = R_e (eq:Re_cpct)."""
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.ee_frame_id).copy()

    def ee_jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, 8) geometric Jacobian of the end-effector, LOCAL_WORLD_ALIGNED: v_e = [dp_e; omega_e]
        (world axes) = J dq (eq:ve/eq:vediv with zeta and sigma columns interleaved in q order)."""
        return pin.computeFrameJacobian(self.model, self.data, q, self.ee_frame_id,
                                        pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)

    def com(self, q: np.ndarray) -> np.ndarray:
        """Composite centre of mass [m] in world (3,)."""
        return pin.centerOfMass(self.model, self.data, q, False).copy()

