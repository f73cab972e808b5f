"""Echo node for the interface round-trip test: every quadmanip_msgs type on /qm_rt/in/<Type> is
deserialised and published again on /qm_rt/out/<Type>. Runs until SIGINT/SIGTERM."""
from __future__ import annotations

import signal
import sys

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy

import quadmanip_msgs.msg as qm

from interface_types import message_types


def main() -> int:
    rclpy.init()
    node = Node("qm_roundtrip_echo")
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    keep = []
    for name, cls in message_types():
        pub = node.create_publisher(cls, f"/qm_rt/out/{name}", qos)
        keep.append(node.create_subscription(cls, f"/qm_rt/in/{name}", pub.publish, qos))
    stop = {"now": False}
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.update(now=True))
    print("ready", flush=True)
    while not stop["now"]:
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
