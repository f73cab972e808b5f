"""Topic names, types and QoS of the quadmanip graph (architecture guide, section 4).

Names are relative to the node namespace `/quadmanip` (remappable with `-r __ns:=...`), except
`/clock` and `/diagnostics`, which are global by ROS convention.
"""
from __future__ import annotations

from dataclasses import dataclass

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

NAMESPACE = "/quadmanip"

# Depth that survives a subscriber stalled for one second at 1 kHz.
DEPTH = 1000


@dataclass(frozen=True)
class Topic:
    name: str        # relative to NAMESPACE unless it starts with '/'
    type_name: str   # pkg/msg/Type
    rate_hz: float   # nominal rate (0: event driven)
    doc: str

    def full(self, namespace: str = NAMESPACE) -> str:
        return self.name if self.name.startswith("/") else f"{namespace.rstrip('/')}/{self.name}"


CLOCK = Topic("/clock", "rosgraph_msgs/msg/Clock", 1000.0, "sim time (lockstep), published by the plant")
MEASUREMENT = Topic("sim/measurement", "quadmanip_msgs/msg/Measurement", 1000.0, "noisy q_k")
GROUND_TRUTH = Topic("sim/ground_truth", "quadmanip_msgs/msg/GroundTruth", 1000.0, "true state (sim only)")
CONTACT_WRENCH_TRUE = Topic("sim/contact_wrench_true", "geometry_msgs/msg/WrenchStamped", 1000.0,
                            "true contact wrench F_e, frame world")
REFERENCE = Topic("reference", "quadmanip_msgs/msg/TaskReference", 1000.0, "end-effector reference")
REFERENCE_EXTERNAL = Topic("reference_external", "quadmanip_msgs/msg/TaskReference", 0.0,
                           "reference from a teleoperation console (validated)")
JOINT_ACCEL_CMD = Topic("control/joint_accel_cmd", "quadmanip_msgs/msg/JointAccelCommand", 1000.0,
                        "ddzeta_des from the impedance controller")
ACTUATOR_CMD = Topic("control/actuator_cmd", "quadmanip_msgs/msg/ActuatorCommand", 1000.0, "u_k")
DOB_OUTPUT = Topic("control/dob", "quadmanip_msgs/msg/DObOutput", 1000.0, "tau, tau_dis_hat")
CONTACT_WRENCH_ESTIMATE = Topic("contact_wrench_estimate", "geometry_msgs/msg/WrenchStamped", 1000.0,
                                "estimated contact wrench F_e_hat, frame world")
ENVIRONMENT_ESTIMATE = Topic("estimation/environment", "quadmanip_msgs/msg/EnvironmentEstimate", 1000.0,
                             "FTRLS estimate")
DIAGNOSTICS = Topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", 1.0, "node health")

ALL = (CLOCK, MEASUREMENT, GROUND_TRUTH, CONTACT_WRENCH_TRUE, REFERENCE, JOINT_ACCEL_CMD, ACTUATOR_CMD,
       DOB_OUTPUT, CONTACT_WRENCH_ESTIMATE, ENVIRONMENT_ESTIMATE, DIAGNOSTICS)


def reliable(depth: int = DEPTH) -> QoSProfile:
    """Reliable, keep-last `depth`, volatile: every loop topic. A best-effort subscriber still
    matches a reliable publisher, so consoles may subscribe best-effort."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def best_effort(depth: int = 10) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def msg_class(type_name: str):
    """The Python class of `pkg/msg/Type`."""
    import importlib
    pkg, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)
