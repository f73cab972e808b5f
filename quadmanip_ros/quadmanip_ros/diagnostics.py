"""diagnostic_msgs helpers: one DiagnosticStatus per node at 1 Hz, counters as key/values."""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


def status(name: str, level: int, message: str, values: dict) -> DiagnosticStatus:
    s = DiagnosticStatus(level=level, name=name, message=message, hardware_id="quadmanip")
    s.values = [KeyValue(key=str(k), value=(f"{v:.6g}" if isinstance(v, float) else str(v))) for k, v in values.items()]
    return s


def array(stamp, statuses: list[DiagnosticStatus]) -> DiagnosticArray:
    a = DiagnosticArray()
    a.header.stamp = stamp
    a.status = statuses
    return a


Provider = "Callable[[], tuple[int, str, dict]]"


class DiagnosticsTask:
    """Publishes one DiagnosticStatus for ``node`` on ``/diagnostics`` every ``period`` wall seconds.

    ``provider() -> (level, message, values)`` is called on the timer, i.e. between control cycles;
    it must only read counters (no work). ``publish_now()`` sends one immediately (e.g. at a fault or
    at shutdown). The status name is ``<node fully qualified name>`` so a console groups per node.
    """

    def __init__(self, node, provider, period: float = 1.0):
        from quadmanip_ros import topics

        self._node = node
        self._provider = provider
        self._name = node.get_fully_qualified_name().lstrip("/")
        self.pub = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS.name, topics.reliable(10))
        self.timer = node.create_timer(period, self.publish_now)
        self.published = 0

    def publish_now(self) -> None:
        level, message, values = self._provider()
        self.pub.publish(array(self._node.get_clock().now().to_msg(), [status(self._name, level, message, values)]))
        self.published += 1
