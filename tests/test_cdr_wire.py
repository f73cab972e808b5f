"""The CDR writer (quadmanip_ros.cdr) against what Fast DDS puts on the wire: a message published as a
message (rmw serialises it) and the same message published as the writer's bytes arrive at a raw
subscription as the same bytes (but padding, which Fast CDR does not clear), for the loop's types and
for the cases where ``serialize_message``'s length is not the data's (empty sequences, bounded types)."""
from __future__ import annotations

import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros


def _cases():
    from geometry_msgs.msg import WrenchStamped
    from quadmanip_msgs.msg import GroundTruth, Measurement
    from sensor_msgs.msg import JointState, RegionOfInterest
    from std_msgs.msg import Bool, Float64MultiArray
    from trajectory_msgs.msg import JointTrajectoryPoint
    m = Measurement(tick=7)
    m.header.frame_id = "world"
    m.q[:] = np.linspace(-1.0, 1.0, 8)
    w = WrenchStamped()
    w.header.frame_id = "ee"
    w.wrench.force.x = 2.5
    return [m, GroundTruth(tick=3), w, Bool(data=True), RegionOfInterest(x_offset=5, do_rectify=True),
            JointTrajectoryPoint(velocities=[2.0]), JointTrajectoryPoint(), Float64MultiArray(data=[]),
            JointState(name=["a", "bc"], position=[1.0, 2.0], effort=[])]


def test_the_writers_bytes_are_the_wire_bytes(rclpy_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from quadmanip_ros import cdr
    node = rclpy.create_node("cdr_wire", context=rclpy_context)
    ex = SingleThreadedExecutor(context=rclpy_context)
    ex.add_node(node)
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    try:
        for i, msg in enumerate(_cases()):
            got: list[bytes] = []
            topic = f"cdr_wire_{i}"
            pub = node.create_publisher(type(msg), topic, qos)
            sub = node.create_subscription(type(msg), topic, got.append, qos, raw=True)
            deadline = time.monotonic() + 10.0
            while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.01)
            ours = cdr.fast_serialize(msg)
            pub.publish(msg)                 # rmw serialises
            pub.publish(ours)                # the writer's bytes
            while len(got) < 2 and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.01)
            assert len(got) == 2, type(msg).__name__
            wire, echoed = got
            assert echoed == ours
            assert len(wire) == len(ours), (type(msg).__name__, wire.hex(), ours.hex())
            assert all(a == b or a == 0 for a, b in zip(ours, wire)), (type(msg).__name__, wire.hex(), ours.hex())
            node.destroy_subscription(sub)
            node.destroy_publisher(pub)
    finally:
        ex.shutdown()
        node.destroy_node()
