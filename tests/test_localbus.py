"""Process-local delivery of the lean loop (``quadmanip_ros.localbus``): a message published by a node of
the process reaches the process's subscribers exactly once each, in publish order, as an independent
copy, without a DDS take; a topic published elsewhere and read by several nodes is taken once and
handed to each; the recorder side (DDS) still gets every message."""
from __future__ import annotations

import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros


def test_clone_is_independent():
    from geometry_msgs.msg import WrenchStamped

    from quadmanip_msgs.msg import Measurement
    from quadmanip_ros.localbus import clone

    m = Measurement()
    m.header.frame_id = "world"
    m.header.stamp.sec, m.header.stamp.nanosec = 3, 250
    m.q = np.arange(8, dtype=float)
    m.tick = 7
    c = clone(m)
    assert c == m and c is not m and c.header is not m.header and c.header.stamp is not m.header.stamp
    m.q[0] = 99.0
    m.header.stamp.sec = 4
    m.tick = 8
    assert c.q[0] == 0.0 and c.header.stamp.sec == 3 and c.tick == 7
    w = WrenchStamped()
    w.wrench.force.x = 1.5
    cw = clone(w)
    w.wrench.force.x = 2.0
    assert cw.wrench.force.x == 1.5 and cw.wrench.force is not w.wrench.force


def test_clone_of_sequences_and_lists_and_of_a_slot_that_changed_type():
    import array

    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from sensor_msgs.msg import JointState

    from quadmanip_msgs.msg import Measurement
    from quadmanip_ros.localbus import clone, clone_generic

    js = JointState(name=["a", "b"], position=[1.0, 2.0])
    c = clone(js)
    assert c == js and type(c.position) is array.array and c.position is not js.position
    js.position[0] = 5.0
    js.name.append("c")
    assert c.position[0] == 1.0 and c.name == ["a", "b"]
    d = DiagnosticArray(status=[DiagnosticStatus(name="x", values=[KeyValue(key="k", value="v")])])
    cd = clone(d)
    assert cd == d and cd.status[0] is not d.status[0] and cd.status[0].values[0] is not d.status[0].values[0]
    d.status[0].values[0].value = "w"
    assert cd.status[0].values[0].value == "v"
    m = Measurement()
    clone(m)                                     # the class's function is generated from this one
    m._q = [1.0] * 8                             # a slot holding another type than when generated
    cm = clone(m)
    assert cm.q == m.q and cm.q is not m.q
    m.q[0] = 3.0
    assert cm.q[0] == 1.0
    assert clone_generic(m).q == m.q


def _spin_until(loop, cond, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        loop.spin_once(0.01)
    return cond()


def test_local_and_fanout_delivery(rclpy_context):
    from rclpy.node import Node

    from quadmanip_msgs.msg import Measurement
    from quadmanip_ros import topics
    from quadmanip_ros.spin import LeanExecutor, LeanLoop

    qos = topics.reliable()
    ctx = rclpy_context
    src = Node("src", context=ctx)            # in the process, but not in the loop: a DDS publisher
    a = Node("a", context=ctx)
    b = Node("b", context=ctx)
    pub_local = a.create_publisher(Measurement, "local_topic", qos)
    got_local, got_fan_a, got_fan_b, got_dds = [], [], [], []
    b.create_subscription(Measurement, "local_topic", lambda m: got_local.append(m), qos)
    a.create_subscription(Measurement, "fan_topic", lambda m: got_fan_a.append(m), qos)
    b.create_subscription(Measurement, "fan_topic", lambda m: got_fan_b.append(m), qos)
    pub_fan = src.create_publisher(Measurement, "fan_topic", qos)
    # a reader outside the loop's nodes: what the recorder sees over DDS
    tap = Node("tap", context=ctx)
    tap.create_subscription(Measurement, "local_topic", lambda m: got_dds.append(m.tick), qos)
    tap_ex = LeanExecutor(context=ctx)
    tap_ex.add_node(tap)
    tap_loop = LeanLoop(tap_ex, local=False)

    ex = LeanExecutor(context=ctx)
    ex.add_node(a)
    ex.add_node(b)
    loop = LeanLoop(ex, local=True)
    try:
        loop.spin_once(0.0)
        assert loop.bus.local_topics == {"/local_topic": 1}
        assert loop.bus.fanout_topics == {"/fan_topic": 2}
        assert _spin_until(loop, lambda: pub_local.get_subscription_count() >= 2 and
                           pub_fan.get_subscription_count() >= 2)
        msg = Measurement()

        def publish_and_check(first: int, last: int) -> None:
            for k in range(first, last):      # one preallocated message, refilled: copies must not alias
                msg.tick = k
                msg.q = np.full(8, float(k))
                pub_local.publish(msg)
                pub_fan.publish(msg)
            assert _spin_until(loop, lambda: len(got_local) == last and len(got_fan_a) == last
                               and len(got_fan_b) == last)
            assert _spin_until(tap_loop, lambda: len(got_dds) == last)
            for _ in range(20):               # nothing more arrives: no duplicate over DDS
                loop.spin_once(0.01)
            assert [m.tick for m in got_local] == list(range(last))
            assert all(m.q[0] == m.tick for m in got_local)
            assert [m.tick for m in got_fan_a] == list(range(last)) == [m.tick for m in got_fan_b]
            assert got_dds == list(range(last))

        publish_and_check(0, 50)
        st = loop.stats_us()
        assert st["b"]["takes"] == 0               # local: delivered without a DDS take
        assert st["a"]["takes"] == 50              # fan-out: one take per message, by the first node
        assert st["b"]["calls"] == 100 and st["a"]["calls"] == 50
        assert loop.bus.delivered == 50
        # the run has started: the readers the routes serve are gone from DDS, the routes are not
        assert loop.bus.detached == 2 and not list(b.subscriptions) and len(list(a.subscriptions)) == 1
        assert _spin_until(loop, lambda: pub_local.get_subscription_count() == 1   # the tap only
                           and pub_fan.get_subscription_count() == 1)              # a's, which is taken
        publish_and_check(50, 80)
        assert loop.bus.local_topics == {"/local_topic": 1} and loop.bus.fanout_topics == {"/fan_topic": 2}
    finally:
        loop.close()
        tap_loop.close()
        for n in (src, a, b, tap):
            n.destroy_node()


@pytest.mark.parametrize("defer", [True, False])
def test_dds_publish_of_a_local_topic_waits_for_the_drain(defer):
    """The flight computer's tick in miniature: the impedance stage publishes ``acc`` (read by the DOb
    in this process, and by the recorder over DDS); the DOb answers with ``cmd``, which only another
    process reads. With ``defer_dds`` the command reaches DDS before ``acc`` does, and DDS still gets
    every ``acc`` message, in order and with its own content, although the node refills one message."""
    from quadmanip_msgs.msg import Measurement
    from quadmanip_ros.localbus import LocalBus

    events = []

    class FakePub:                                  # what LocalBus touches of an rclpy Publisher
        def __init__(self, name):
            self.name = name
            self.publish = lambda m: events.append((self.name + "@dds", m.tick, float(m.q[0])))

    bus = LocalBus(defer_dds=defer)
    acc, cmd = FakePub("acc"), FakePub("cmd")
    stats = [0, 0, 0, 0, 0]
    out = Measurement()

    def dob(m):
        events.append(("dob", m.tick, float(m.q[0])))
        out.tick, out.q[0] = m.tick, -m.q[0]
        cmd.publish(out)                            # not wrapped: no local reader, straight to DDS

    bus._wrap(acc, ([(dob, stats)], []))
    msg = Measurement()
    for k in range(3):                              # one drain for three ticks (a lockstep catch-up)
        msg.tick, msg.q[0] = k, 10.0 + k
        acc.publish(msg)
    bus.drain()
    local = [e for e in events if e[0] == "dob"]
    assert local == [("dob", k, 10.0 + k) for k in range(3)]
    dds_acc = [e for e in events if e[0] == "acc@dds"]
    assert dds_acc == [("acc@dds", k, 10.0 + k) for k in range(3)]
    assert not bus.deferred and not bus.queue
    first_cmd = events.index(("cmd@dds", 0, -10.0))
    first_acc = events.index(("acc@dds", 0, 10.0))
    assert (first_cmd < first_acc) if defer else (first_acc < first_cmd)
    assert stats[3] == 3


def test_background_delivery_waits_for_an_idle_loop_and_keeps_the_newest():
    """The estimator in realtime: its DOb input is set aside while the control path works, only the
    newest message is kept, and it runs when the loop is idle or has waited too long."""
    from quadmanip_msgs.msg import Measurement
    from quadmanip_ros.localbus import LocalBus

    class FakePub:
        def __init__(self):
            self.publish = lambda m: None

    clock = [0]
    bus = LocalBus(background=True, background_max_wait_ns=10_000_000)
    pub = FakePub()
    now_calls, later_calls = [], []
    st_now, st_later = [0, 0, 0, 0, 0], [0, 0, 0, 0, 0]
    bus._wrap(pub, ([(lambda m: now_calls.append(m.tick), st_now)],
                    [(lambda m: later_calls.append(m.tick), st_later)]))
    msg = Measurement()
    for k in range(3):
        msg.tick = k
        pub.publish(msg)
    bus.drain(pc=lambda: clock[0])
    assert now_calls == [0, 1, 2] and later_calls == []
    assert len(bus.background) == 1 and bus.background_skipped == 2 and st_later[4] == 2
    clock[0] = 9_999_999
    assert not bus.background_due(clock[0])         # queued at 0 (the first of the three): not yet
    clock[0] = 10_000_000
    assert bus.background_due(clock[0])
    bus.run_background(pc=lambda: clock[0])
    assert later_calls == [2] and not bus.background and bus.background_runs == 1 and st_later[3] == 1
    bus.run_background()                            # nothing pending: nothing happens
    assert later_calls == [2]


def test_drain_stops_at_its_budget_and_the_next_drain_goes_on_in_order():
    """The `single` lockstep loop never empties the queue (each delivery publishes the next message):
    a drain ends once :data:`DRAIN_BUDGET_NS` of wall time has passed (the loop then looks at rcl),
    with the DDS publishes of what it delivered done, and the next drain goes on where it stopped."""
    from quadmanip_msgs.msg import Measurement
    from quadmanip_ros.localbus import DRAIN_BUDGET_NS, LocalBus

    clock = [0]
    dds = []

    class FakePub:
        def __init__(self):
            self.publish = lambda m: dds.append(m.tick)

    bus = LocalBus()
    pub = FakePub()
    got = []
    msg = Measurement()

    def node(m):                                   # 1 ms of work per message, then the next tick
        got.append(m.tick)
        clock[0] += 1_000_000
        msg.tick = m.tick + 1
        pub.publish(msg)

    bus._wrap(pub, ([(node, [0, 0, 0, 0, 0])], []))
    msg.tick = 0
    pub.publish(msg)
    per_drain = DRAIN_BUDGET_NS // 1_000_000
    bus.drain(pc=lambda: clock[0])
    assert got == list(range(per_drain))            # stopped at the budget, not before
    assert dds == list(range(per_drain + 1))        # what was published, sent to DDS as the drain ended
    assert len(bus.queue) == 1 and not bus.deferred
    bus.drain(budget_ns=3_000_000, pc=lambda: clock[0])
    assert got == list(range(per_drain + 3))        # in order, nothing lost or repeated
    assert dds == list(range(per_drain + 4))


def test_background_off_runs_every_delivery_in_the_drain():
    from quadmanip_msgs.msg import Measurement
    from quadmanip_ros.localbus import BACKGROUND_ATTR, LocalBus

    class Sub:                                      # what build() reads of a subscription
        def __init__(self, name, cb, bg):
            self.topic_name, self.msg_type, self.callback = name, Measurement, cb
            self.raw, self.CallbackType = False, type("CT", (), {"MessageOnly": 1})
            self._callback_type = 1
            self.qos_profile = type("Q", (), {"durability": __import__("rclpy.qos").qos.DurabilityPolicy.VOLATILE})
            setattr(self, BACKGROUND_ATTR, bg)

    class Pub:
        def __init__(self, name):
            self.topic_name, self.msg_type = name, Measurement
            self.qos_profile = type("Q", (), {"durability": __import__("rclpy.qos").qos.DurabilityPolicy.VOLATILE})
            self.publish = lambda m: None

    got = []
    for enabled, expect_bg in ((True, 1), (False, 0)):
        got.clear()
        node = type("N", (), {})()
        node.subscriptions = [Sub("/t", lambda m: got.append(m.tick), True)]
        node.publishers = [Pub("/t")]
        bus = LocalBus(background=enabled)
        bus.build([node], lambda n: [0, 0, 0, 0, 0])
        m = Measurement()
        m.tick = 4
        node.publishers[0].publish(m)
        bus.drain()
        assert len(bus.background) == expect_bg and got == ([] if enabled else [4])


def test_local_delivery_off_takes_every_message(rclpy_context):
    from rclpy.node import Node

    from quadmanip_msgs.msg import Measurement
    from quadmanip_ros import topics
    from quadmanip_ros.spin import LeanExecutor, LeanLoop

    qos = topics.reliable()
    ctx = rclpy_context
    a = Node("a2", context=ctx)
    b = Node("b2", context=ctx)
    pub = a.create_publisher(Measurement, "t2", qos)
    got = []
    b.create_subscription(Measurement, "t2", lambda m: got.append(m.tick), qos)
    ex = LeanExecutor(context=ctx)
    ex.add_node(a)
    ex.add_node(b)
    loop = LeanLoop(ex, local=False)
    try:
        assert _spin_until(loop, lambda: pub.get_subscription_count() >= 1)
        for k in range(20):
            m = Measurement()
            m.tick = k
            pub.publish(m)
        assert _spin_until(loop, lambda: len(got) == 20)
        assert got == list(range(20)) and loop.stats_us()["b2"]["takes"] == 20 and loop.bus is None
    finally:
        loop.close()
        a.destroy_node()
        b.destroy_node()


def test_latest_only_delivers_the_newest(rclpy_context):
    """A latest-only subscription (the controllers' measurement in realtime) gets the newest of a
    backlog, the rest counted as skipped; an unmarked one gets every message."""
    from rclpy.node import Node

    from quadmanip_msgs.msg import Measurement
    from quadmanip_ros import topics
    from quadmanip_ros.spin import LeanExecutor, LeanLoop, latest_only

    qos = topics.reliable()
    ctx = rclpy_context
    src = Node("src3", context=ctx)
    a = Node("a3", context=ctx)
    b = Node("b3", context=ctx)
    got_a, got_b = [], []
    latest_only(a.create_subscription(Measurement, "t3", lambda m: got_a.append(m.tick), qos))
    b.create_subscription(Measurement, "t3", lambda m: got_b.append(m.tick), qos)
    pub = src.create_publisher(Measurement, "t3", qos)
    ex = LeanExecutor(context=ctx)
    ex.add_node(a)
    ex.add_node(b)
    loop = LeanLoop(ex, local=False)
    try:
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        for k in range(30):                   # a backlog: nothing is spun while these are sent
            m = Measurement()
            m.tick = k
            pub.publish(m)
        time.sleep(0.3)
        assert _spin_until(loop, lambda: len(got_b) == 30)
        for _ in range(10):
            loop.spin_once(0.01)
        assert got_b == list(range(30))
        assert got_a[-1] == 29 and len(got_a) < 30 and got_a == sorted(got_a)
        st = loop.stats_us()["a3"]
        assert st["skipped"] == 30 - len(got_a) and st["calls"] == len(got_a)
    finally:
        loop.close()
        for n in (src, a, b):
            n.destroy_node()
