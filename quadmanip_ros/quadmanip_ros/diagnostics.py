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
    ``stamp() -> builtin_interfaces/Time`` overrides the header stamp (default: the node clock; the
    plant stamps with its sim time).
    """

    def __init__(self, node, provider, period: float = 1.0, stamp=None):
        from quadmanip_ros import topics

        self._node = node
        self._provider = provider
        self._stamp = stamp
        self._name = node.get_fully_qualified_name().lstrip("/")
        self.pub = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS.name, topics.reliable(10))
        self.timer = node.create_timer(period, self.publish_now)
        self.published = 0

    def publish_now(self) -> None:
        level, message, values = self._provider()
        stamp = self._stamp() if self._stamp is not None else self._node.get_clock().now().to_msg()
        self.pub.publish(array(stamp, [status(self._name, level, message, values)]))
        self.published += 1


class PeriodDeltas:
    """Counter deltas between two diagnostics calls (rate achieved, rejections in the last period).
    Plain bookkeeping, cheap; ``now`` in wall seconds."""

    def __init__(self):
        self._last: dict[str, float] = {}
        self._t: float | None = None
        self.elapsed = 0.0

    def begin(self, now: float) -> None:
        self.elapsed = 0.0 if self._t is None else now - self._t
        self._t = now

    def delta(self, key: str, value: float) -> float:
        d = value - self._last.get(key, 0)
        self._last[key] = value
        return d

    def rate(self, key: str, value: float) -> float:
        d = self.delta(key, value)
        return d / self.elapsed if self.elapsed > 0 else 0.0


def level_of(errors: list[str], warnings: list[str]) -> tuple[int, str]:
    """ERROR if any error (failsafe active), WARN if any warning (degraded, rejections in the last
    period), else OK; the message lists them."""
    if errors:
        return ERROR, "; ".join(errors + warnings)
    if warnings:
        return WARN, "; ".join(warnings)
    return OK, "running"
