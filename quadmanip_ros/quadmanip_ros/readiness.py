"""Lockstep start-up barrier, from the writers' side.

A reliable, volatile writer drops what it publishes before it has matched its reader. The graph as
one participant sees it is not enough (a reader visible to the plant may not yet be matched by the
writer in another process). So every node announces itself on `ready` (transient-local, so a late
plant still gets it) once each of its publishers has matched the readers it must have; the plant
starts tick 0 only when every node of the loop has announced itself.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

READY_TOPIC = "ready"
#: the plant's end of a lockstep run ("complete"): the other nodes stop releasing ticks by timeout,
#: since no measurement will come any more (transient-local: a late joiner still learns it)
RUN_STATE_TOPIC = "run_state"
RUN_COMPLETE = "complete"
READY_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)


class ReadinessAnnouncer:
    """Publish the node's name on `ready` once every (publisher, readers) pair is matched."""

    def __init__(self, node, requirements: list, period_s: float = 0.02):
        self._node = node
        self._req = requirements
        self._pub = node.create_publisher(String, READY_TOPIC, READY_QOS)
        self._timer = node.create_timer(period_s, self._check)
        self.announced = False

    def _check(self) -> None:
        if all(pub.get_subscription_count() >= n for pub, n in self._req):
            self._pub.publish(String(data=self._node.get_name()))
            self.announced = True
            self._timer.cancel()
