"""The DDS gate: a volatile publisher that no DDS reader has matched does not call DDS at all.

Why (docs/performance.md, "Session 15"): with local delivery (``quadmanip_ros.localbus``), the loop
links (``quadmanip_ros.link``) and the record tap (``quadmanip_ros.tap``), most per-tick topics have no
DDS reader in a run: their nodes' readers get them in-process or through a pipe, and the recorder
through its tap. rclpy's ``publish`` still costs 2-4 µs a message then (rmw copies the bytes into the
writer's history and finds no reader), ten times a tick in the single deployment, ~8 % of its loop
(py-spy). The gate skips that call while the publisher has no matched subscription.

What a reader sees is unchanged except at the moment it joins:

- The gate looks at the publisher's matched-subscription count (``get_subscription_count``, ~1 µs)
  at most every ``refresh_ns`` (10 ms) from inside ``publish``, and whenever anything else asks the
  publisher for its count: the start-up barriers (the plant's before its first tick, every node's
  readiness announcement) ask exactly that before the run starts, so a reader that is part of the
  run is matched *and seen* before the first message. A reader that joins mid-run (a teleoperation
  console, a user's own recorder) gets the topic from the next look on, at most 10 ms after its
  match: the messages of that window are not sent to it (without the gate it would have had them;
  it cannot tell when its match completed anyway, and discovery itself takes far longer). The looks
  cost ~1 µs per 10 ms per publisher.
- Only volatile publishers are gated: a transient-local one (the readiness and run-state topics)
  keeps its history for late joiners, so it always publishes.
- The publish counts (``PUBLISHED``), the local delivery, the links and the tap are outside the gate:
  a skipped DDS publish is still a published message for all of them. ``counts()``: the DDS publishes
  skipped per topic (``run_nodes`` prints them as ``DDS_GATE``).

``QUADMANIP_DDS_GATE=0`` switches it off (every publish goes to DDS; the bench's ``lean_local_nogate``).
This module imports no rclpy at import time (``_volatile`` reads rclpy.qos when a publisher is wrapped).
"""
from __future__ import annotations

import os
import time
from typing import Any

ENV = "QUADMANIP_DDS_GATE"
#: how often a gated publisher looks at its matched-subscription count [ns]
REFRESH_NS = 10_000_000


def enabled(env: dict[str, str] | None = None) -> bool:
    env = os.environ if env is None else env
    return env.get(ENV, "1").strip() not in ("0", "false", "no", "")


def _volatile(pub: Any) -> bool:
    from rclpy.qos import DurabilityPolicy
    return pub.qos_profile.durability == DurabilityPolicy.VOLATILE


class _State:
    __slots__ = ("open", "due", "skipped")

    def __init__(self) -> None:
        self.open = True
        self.due = 0                # perf_counter ns of the next look at the count (0: at once)
        self.skipped = 0


class DdsGate:
    """Gates the DDS publish of each volatile publisher it wraps. Wrap before anything else wraps
    ``publish`` (the counters, the tap, the local bus): the gate must sit on rclpy's own call."""

    def __init__(self, refresh_ns: int = REFRESH_NS, clock=time.perf_counter_ns):
        self.refresh_ns = int(refresh_ns)
        self._clock = clock
        self._states: dict[str, list[_State]] = {}

    def wrap(self, pub: Any) -> bool:
        """Gate ``pub`` (its ``publish`` and ``get_subscription_count``). False if it is not volatile."""
        if not _volatile(pub):
            return False
        st = _State()
        self._states.setdefault(pub.topic_name, []).append(st)
        publish, count = pub.publish, pub.get_subscription_count
        refresh, clock = self.refresh_ns, self._clock

        def get_subscription_count(_count=count, _st=st, _clock=clock, _refresh=refresh) -> int:
            n = _count()
            _st.open = n > 0
            _st.due = _clock() + _refresh
            return n

        def gated(msg, _publish=publish, _st=st, _clock=clock, _look=get_subscription_count) -> None:
            if _clock() >= _st.due:
                _look()
            if _st.open:
                _publish(msg)
            else:
                _st.skipped += 1

        pub.publish = gated
        pub.get_subscription_count = get_subscription_count
        return True

    def wrap_nodes(self, nodes) -> int:
        """Gate every volatile publisher of ``nodes``; returns how many."""
        return sum(self.wrap(p) for n in nodes for p in n.publishers)

    def counts(self) -> dict[str, int]:
        """DDS publishes skipped per topic (topics with none left out)."""
        out = {t: sum(s.skipped for s in sts) for t, sts in self._states.items()}
        return {t: n for t, n in out.items() if n}
