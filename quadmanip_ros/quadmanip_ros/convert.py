"""Arrays <-> messages, in one place, so that the nodes and the in-process engine write the very same
bytes (lockstep determinism is checked bit for bit). Every function fills a preallocated message in
place and returns it; stamps are integer nanoseconds t_k = k dt.

The fixed-size arrays are copied into the message's own arrays (its slots, ``msg._q[:] = q``), not
assigned through rosidl's setters: a setter makes a new array each time (``numpy.array(value)``;
with ``ROS_PYTHON_CHECK_FIELDS=1`` it keeps the caller's array instead), and a tick fills 11
messages with ~35 arrays: ~40 % less per fill this way (the ground truth 3.2-4.1 µs against 6.9-10.5,
timeit in one run, docs/performance.md "Session 16"). The values are the same float64 numbers either way
(tests/test_convert.py compares the bytes with a fill through the setters); an input of the wrong
length raises ValueError, where the unchecked setter took any length."""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import WrenchStamped
from rosgraph_msgs.msg import Clock

from quadmanip_msgs.msg import (ActuatorCommand, DObOutput, EnvironmentEstimate, GroundTruth, JointAccelCommand,
                                Measurement, TaskReference)

from .stamps import set_stamp

FRAME = "world"
_NAN6 = np.full(6, np.nan)


def clock(msg: Clock, ns: int) -> Clock:
    set_stamp(msg.clock, ns)
    return msg


def measurement(msg: Measurement, tick: int, ns: int, q) -> Measurement:
    set_stamp(msg.header.stamp, ns)
    msg.header.frame_id = FRAME
    msg.tick = tick
    msg._q[:] = q
    return msg


def ground_truth(msg: GroundTruth, tick: int, ns: int, truth, chi_e_ref=None) -> GroundTruth:
    set_stamp(msg.header.stamp, ns)
    msg.header.frame_id = FRAME
    msg.tick = tick
    msg._q[:] = truth.q
    msg._dq[:] = truth.dq
    msg._ddq[:] = truth.ddq
    msg._chi_e[:] = truth.chi_e
    msg._dchi_e[:] = truth.dchi_e
    msg._chi_e_ref[:] = _NAN6 if chi_e_ref is None else chi_e_ref
    msg._contact_wrench[:] = truth.F_e
    msg._wind_force[:] = truth.F_w
    msg._u_applied[:] = truth.u_applied
    return msg


def wrench(msg: WrenchStamped, ns: int, F) -> WrenchStamped:
    """F (6) = [force x, y, z (N); moments (psi_e, theta_e, phi_e) (N m)] -> WrenchStamped in `world`."""
    set_stamp(msg.header.stamp, ns)
    msg.header.frame_id = FRAME
    f, t = msg.wrench.force, msg.wrench.torque
    f.x, f.y, f.z = float(F[0]), float(F[1]), float(F[2])
    t.x, t.y, t.z = float(F[3]), float(F[4]), float(F[5])
    return msg


def wrench_array(msg: WrenchStamped) -> np.ndarray:
    f, t = msg.wrench.force, msg.wrench.torque
    return np.array([f.x, f.y, f.z, t.x, t.y, t.z])


def reference(msg: TaskReference, tick: int, ns: int, chi, dchi, ddchi) -> TaskReference:
    set_stamp(msg.header.stamp, ns)
    msg.header.frame_id = FRAME
    msg.tick = tick
    msg._chi[:] = chi
    msg._dchi[:] = dchi
    msg._ddchi[:] = ddchi
    return msg


def joint_accel(msg: JointAccelCommand, tick: int, ns: int, ddzeta_des, ddchi_des, sigma_min: float,
                status: int) -> JointAccelCommand:
    set_stamp(msg.header.stamp, ns)
    msg.header.frame_id = FRAME
    msg.tick = tick
    msg._ddzeta_des[:] = ddzeta_des
    msg._ddchi_des[:] = ddchi_des
    msg.jacobian_sigma_min = float(sigma_min)
    msg.status = int(status)
    return msg


def actuator(msg: ActuatorCommand, tick: int, ns: int, u, status: int) -> ActuatorCommand:
    set_stamp(msg.header.stamp, ns)
    msg.header.frame_id = FRAME
    msg.tick = tick
    msg._u[:] = u
    msg.status = int(status)
    return msg


def dob_output(msg: DObOutput, tick: int, ns: int, tau, tau_dis_hat, ddq_des, sigma_ref, status: int) -> DObOutput:
    set_stamp(msg.header.stamp, ns)
    msg.header.frame_id = FRAME
    msg.tick = tick
    msg._tau[:] = tau
    msg._tau_dis_hat[:] = tau_dis_hat
    msg._ddq_des[:] = ddq_des
    msg._sigma_ref[:] = sigma_ref
    msg.status = int(status)
    return msg


def environment(msg: EnvironmentEstimate, tick: int, ns: int, F_e_hat, stiffness, damping, wind, eta: float,
                residual: float, skipped: int, status: int) -> EnvironmentEstimate:
    set_stamp(msg.header.stamp, ns)
    msg.header.frame_id = FRAME
    msg.tick = tick
    msg._contact_wrench[:] = F_e_hat
    msg._stiffness[:] = stiffness
    msg._damping[:] = damping
    msg._wind[:] = wind
    msg.forgetting_factor, msg.residual_norm = float(eta), float(residual)
    msg.skipped_updates, msg.status = int(skipped), int(status)
    return msg
