"""Probe (issue 9, session 18): does stopping a DDS subscriber cut it off for good?

Fast DDS 2.14's shared-memory watchdog marks a port bad when one of its listeners looks frozen across
two checks more than ``healthy_check_timeout_ms`` (1000 ms by default) apart. Writer and reader then
each regenerate the port; when they do not meet on the same new segment, the reader hears nothing
more and nothing is reported lost (docs/performance.md, "Session 18").

This process publishes /qm/measurement, /qm/wrench and /clock at ``--rate`` Hz (reliable, keep-last
1, as the test of the recorder's loss counter does). Each cycle starts a fresh subscriber process
(reliable, keep-last 10,000, counting ``message_lost``), waits until it has 2000 messages, stops it
(SIGSTOP) for ``--stall`` s, continues it and watches 4.5 s more. The cycle is ``severed`` when fewer
than 1000 more messages arrive. The inode of each of the domain's ``/dev/shm/fastrtps_port<N>``
files is compared before and after: a changed inode is a regenerated port.

    ./quadmanip shell -c "python bench/probes/shm_stall.py --cycles 20 --stall 3.5"

Prints one line a cycle and a ``RESULT`` line. Uses its own ROS domain (``--domain``, default 79) and
stops every process it starts. Not part of the test suite (a probe of the middleware's timing).
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time

TOPICS = ("/qm/measurement", "/qm/wrench", "/clock")


def _classes() -> list:
    from geometry_msgs.msg import WrenchStamped
    from rosgraph_msgs.msg import Clock

    from quadmanip_msgs.msg import Measurement
    return [Measurement, WrenchStamped, Clock]


def subscriber() -> None:
    """The child: prints ``COUNT <received> <lost>`` every 0.1 s until killed."""
    import rclpy
    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    node = rclpy.create_node("shm_stall_sub")
    qos = QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    count = {"received": 0, "lost": 0}

    def on_message(_msg) -> None:
        count["received"] += 1

    def on_lost(event) -> None:
        count["lost"] += event.total_count_change

    events = SubscriptionEventCallbacks(message_lost=on_lost)
    subs = [node.create_subscription(cls, name, on_message, qos, event_callbacks=events)
            for name, cls in zip(TOPICS, _classes())]
    print("READY", flush=True)
    last = time.monotonic()
    try:
        while not stop.is_set():       # the parent's SIGINT
            rclpy.spin_once(node, timeout_sec=0.01)
            if time.monotonic() - last >= 0.1:
                last = time.monotonic()
                print(f"COUNT {count['received']} {count['lost']}", flush=True)
    finally:
        for sub in subs:
            node.destroy_subscription(sub)
        node.destroy_node()
        rclpy.try_shutdown()


def port_inodes(domain: int) -> dict[str, int]:
    """Inode of each shared-memory port file of ``domain`` (Fast DDS names them by port number)."""
    base = 7400 + 250 * domain
    found = {}
    for name in os.listdir("/dev/shm"):
        number = name[len("fastrtps_port"):]
        if name.startswith("fastrtps_port") and number.isdigit() and base <= int(number) < base + 250:
            try:
                found[number] = os.stat(f"/dev/shm/{name}").st_ino
            except FileNotFoundError:
                pass
    return found


class Child:
    """One subscriber process and the last count it printed."""

    def __init__(self, env: dict[str, str]):
        self.proc = subprocess.Popen([sys.executable, __file__, "--child"], env=env, stdout=subprocess.PIPE,
                                     text=True, start_new_session=True)
        if self.proc.stdout.readline().strip() != "READY":
            raise RuntimeError("the subscriber did not start")
        self.count = (0, 0)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            if line.startswith("COUNT "):
                _, received, lost = line.split()
                self.count = (int(received), int(lost))

    def signal(self, sig: int) -> None:
        os.killpg(self.proc.pid, sig)

    def stop(self) -> None:
        """SIGINT (a clean exit leaves no stale port files), SIGKILL after 3 s."""
        self.signal(signal.SIGCONT)
        self.signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGKILL)
            self.proc.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--cycles", type=int, default=12)
    ap.add_argument("--stall", type=float, default=2.0, help="s the subscriber is stopped")
    ap.add_argument("--rate", type=float, default=1000.0, help="ticks per second (three messages a tick)")
    ap.add_argument("--domain", type=int, default=79)
    args = ap.parse_args()
    if args.child:
        subscriber()
        return 0
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    env = {**os.environ, "ROS_DOMAIN_ID": str(args.domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    os.environ.update(ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"], ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    rclpy.init()
    node = rclpy.create_node("shm_stall_pub")
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    pubs = [node.create_publisher(cls, name, qos) for name, cls in zip(TOPICS, _classes())]
    running = threading.Event()
    running.set()

    def publish() -> None:
        msgs = [cls() for cls in _classes()]
        t0, k = time.perf_counter(), 0
        while running.is_set():
            for pub, msg in zip(pubs, msgs):
                pub.publish(msg)
            k += 1
            wait = t0 + k / args.rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)

    threading.Thread(target=publish, daemon=True).start()
    tally = {"ok": 0, "severed": 0, "not_started": 0, "regenerated": 0}
    try:
        for cycle in range(args.cycles):
            child = Child(env)
            try:
                deadline = time.monotonic() + 15.0
                while child.count[0] < 2000 and time.monotonic() < deadline:
                    time.sleep(0.02)
                if child.count[0] < 2000:
                    tally["not_started"] += 1
                    print(f"cycle {cycle} not started: {child.count[0]} messages in 15 s", flush=True)
                    continue
                inodes = port_inodes(args.domain)
                child.signal(signal.SIGSTOP)
                time.sleep(args.stall)
                child.signal(signal.SIGCONT)
                before = child.count
                time.sleep(4.5)
                after = child.count
                now = port_inodes(args.domain)
                regenerated = sorted(p for p in now if p in inodes and inodes[p] != now[p])
                verdict = "ok" if after[0] - before[0] > 1000 else "severed"
                tally[verdict] += 1
                tally["regenerated"] += bool(regenerated)
                print(f"cycle {cycle} {verdict}: received +{after[0] - before[0]}, lost {after[1]} in all, "
                      f"regenerated ports {regenerated}", flush=True)
            finally:
                child.stop()
    finally:
        running.clear()
        node.destroy_node()
        rclpy.try_shutdown()
    print(f"RESULT stall={args.stall} s rate={args.rate} Hz " + " ".join(f"{k}={v}" for k, v in tally.items()),
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
