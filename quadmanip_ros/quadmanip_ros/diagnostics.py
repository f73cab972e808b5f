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
