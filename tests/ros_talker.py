"""Publishes std_msgs/String 'hello' on /qm_iso at 50 Hz until SIGTERM; with argv[1] == 'listen' it
instead prints 'heard' once it receives a message on that topic."""
from __future__ import annotations

import signal
import sys

import rclpy
from rclpy.node import Node
from std_msgs.msg import String


def main() -> int:
    rclpy.init()
    node = Node("qm_iso")
    stop = {"now": False}
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.update(now=True))
    if len(sys.argv) > 1 and sys.argv[1] == "listen":
        node.create_subscription(String, "/qm_iso", lambda m: print("heard", flush=True), 10)
    else:
        pub = node.create_publisher(String, "/qm_iso", 10)
        node.create_timer(0.02, lambda: pub.publish(String(data="hello")))
    print("ready", flush=True)
    while not stop["now"]:
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
