"""The DDS gate (quadmanip_ros.ddsgate): a volatile publisher without a matched DDS reader skips the
DDS call; a reader seen by a count (the start-up barriers) gets every message from then on; a reader
that joins mid-run is heard by the next refresh; transient-local publishers are never gated."""
from __future__ import annotations

import time

import pytest

from quadmanip_ros.ddsgate import DdsGate, enabled


class FakePub:
    def __init__(self, durability="volatile", topic="/t"):
        from rclpy.qos import DurabilityPolicy, QoSProfile
        self.topic_name = topic
        self.qos_profile = QoSProfile(depth=10, durability=DurabilityPolicy.VOLATILE if durability == "volatile"
                                      else DurabilityPolicy.TRANSIENT_LOCAL)
        self.readers = 0
        self.sent: list = []
        self.counted = 0

    def publish(self, msg):
        self.sent.append(msg)

    def get_subscription_count(self):
        self.counted += 1
        return self.readers


class Clock:
    def __init__(self):
        self.ns = 0

    def __call__(self):
        return self.ns


def test_unmatched_publishes_are_skipped_and_a_refresh_opens_the_gate():
    clock = Clock()
    gate = DdsGate(refresh_ns=100, clock=clock)
    pub = FakePub()
    assert gate.wrap(pub)
    for k in range(5):
        pub.publish(k)
    assert pub.sent == [] and gate.counts() == {"/t": 5}
    assert pub.counted == 1                 # looked once, then not before the refresh is due
    pub.readers = 1                         # a reader joins mid-run
    clock.ns = 99
    pub.publish(5)
    assert pub.sent == []
    clock.ns = 100                          # the refresh: heard from here on
    for k in range(6, 9):
        pub.publish(k)
    assert pub.sent == [6, 7, 8] and pub.counted == 2
    pub.readers = 0                         # it left: closed again at the next refresh
    clock.ns = 200
    pub.publish(9)
    assert pub.sent == [6, 7, 8] and gate.counts() == {"/t": 7}


def test_asking_for_the_count_opens_the_gate_at_once():
    """The start-up barriers ask the publisher for its count before the first message: the gate
    takes the answer, so a reader seen there gets the first message."""
    clock = Clock()
    gate = DdsGate(refresh_ns=10**12, clock=clock)
    pub = FakePub()
    gate.wrap(pub)
    pub.publish("before")
    pub.readers = 2
    assert pub.get_subscription_count() == 2
    pub.publish("first")
    assert pub.sent == ["first"]


def test_transient_local_publishers_are_not_gated():
    gate = DdsGate(clock=Clock())
    pub = FakePub(durability="transient_local")
    assert not gate.wrap(pub)
    pub.publish("kept for late joiners")
    assert pub.sent == ["kept for late joiners"] and gate.counts() == {}


def test_the_switch(monkeypatch):
    assert enabled({}) and enabled({"QUADMANIP_DDS_GATE": "1"})
    assert not enabled({"QUADMANIP_DDS_GATE": "0"})


@pytest.mark.ros
def test_a_real_reader_gets_every_message_after_the_barrier_and_none_is_sent_before(rclpy_context):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Int64

    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    talker = Node("qm_gate_talker", context=rclpy_context)
    pub = talker.create_publisher(Int64, "/qm_gate/topic", qos)
    latched = talker.create_publisher(Int64, "/qm_gate/latched",
                                      QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    gate = DdsGate()
    assert gate.wrap_nodes([talker]) >= 1
    assert gate.wrap(latched) is False
    for k in range(20):                     # nobody listens: not handed to DDS
        pub.publish(Int64(data=-k))
    latched.publish(Int64(data=42))
    assert gate.counts()["/qm_gate/topic"] == 20

    listener = Node("qm_gate_listener", context=rclpy_context)
    got, late = [], []
    listener.create_subscription(Int64, "/qm_gate/topic", lambda m: got.append(m.data), qos)
    listener.create_subscription(Int64, "/qm_gate/latched", lambda m: late.append(m.data),
                                 QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    ex = SingleThreadedExecutor(context=rclpy_context)
    ex.add_node(talker)
    ex.add_node(listener)
    deadline = time.monotonic() + 30.0      # failure bound only: discovery on a loaded machine
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:   # the barrier
        ex.spin_once(timeout_sec=0.01)
    assert pub.get_subscription_count() == 1
    n = 200
    for k in range(n):
        pub.publish(Int64(data=k))
    deadline = time.monotonic() + 30.0
    while (len(got) < n or not late) and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.01)
    assert got == list(range(n))            # every message after the barrier, none of those before
    assert late == [42]                     # the transient-local one kept its history
    assert gate.counts()["/qm_gate/topic"] == 20
    ex.shutdown()
    listener.destroy_node()
    talker.destroy_node()
