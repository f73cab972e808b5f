"""The recorder node ``quadmanip_recorder``: raw CDR subscriptions written to a rosbag2 MCAP bag.

Run: ``python -m quadmanip_bringup.recorder_node --ros-args -p output:=DIR -p topics:="['/a:pkg/msg/T']"``

- Topics: parameter ``topics`` lists ``name:pkg/msg/Type``; empty means discover every topic of the
  graph (except ``exclude``) every ``discover_period`` seconds.
- Subscriptions are ``raw=True`` (no deserialisation), reliable, volatile, keep-last ``qos_depth``.
  Listed topics are stored with the publishers' profile keep-last ``offered_depth`` (0: ``qos_depth``).
  Discovered topics whose publishers are not all reliable are subscribed best-effort, as rosbag2 does.
- Time: log time = receive time on the node's clock, as Jazzy's ``ros2 bag record`` does; with
  ``use_sim_time:=true`` that clock follows ``/clock`` (lockstep sim time; 0 before the first /clock).
  Publish time = the DDS source timestamp (wall clock), as rosbag2 records ``send_timestamp``.
- The subscription callback only appends (topic, bytes, times) to a list, and takes up to
  ``take_batch`` further messages already queued for its topic straight from the subscription (one
  executor dispatch per message would cap the recorder at ~3 k msg/s on this machine; with the batch
  take it kept 16 k msg/s without loss). A 20 Hz timer writes the list in one batch and lets the
  writer flush a chunk that has been open too long.
- SIGINT/SIGTERM: the handlers complete a future the executor spins on; the node then takes what is
  still queued in DDS (until nothing came for 0.2 s and, with ``expect_count`` > 0 -- the runner
  passes its tick count -- until every topic of ``expect_topics`` has that many, at most 8 s, not
  after a second signal: a sample whose first delivery failed only comes with the reliable protocol's
  repair), writes it, closes the bag (metadata.yaml) and prints one line
  ``RECORDER_SUMMARY {"bag": ..., "received": {...}, "written": {...}, "dds_lost": {...}}`` for the
  runner to compare with what was published. Exit status 0; 2 for an invalid parameter; 1 if writing
  failed. ``expect_topics`` defaults to every recorded topic but /diagnostics (lockstep: one message
  per tick on each); in realtime only the plant's topics carry one per tick, and the runner names those.
- Matching: each time the number of publishers a subscription has matched changes, the recorder
  prints ``RECORDER_MATCHED {"topic": n}`` (the reader's side: a writer can count a reader as matched
  before the reader has matched it, and a volatile reader misses what comes before).
- Loss seen by DDS: each subscription counts its ``message_lost`` events (samples that the reader
  knows were sent and will never have: a gap the reliable protocol could not repair, because the
  writer's keep-last history had dropped them). ``dds_lost`` in the summary, per topic.
- Wake-ups: after each wake-up the loop takes what is ready and sleeps the rest of ``wake_period``
  (default 5 ms; 0 = wake for every message), so messages are taken in batches. A wake-up costs more
  CPU here than the takes (a VM exit, cold caches): 5 ms halved the recorder's CPU, 0.33-0.37 -> 0.17-0.22
  cores in lockstep and realtime (docs/performance.md, "Session 7"). ``qos_depth`` must hold four
  periods of a 1 kHz topic.
- Record tap (``tap_fds``: pipe fds this process inherited; the runner's default): the listed
  ``topics`` come from the node processes through pipes (``quadmanip_ros.tap``), not from DDS
  subscriptions: a reader in another process costs each DDS publish ~100 µs on this machine
  (docs/performance.md, "Session 12"). A thread at the process's priority (not ``writer_nice``) reads
  the pipes every ``wake_period``; log time = when it read the frame, on the system clock, or with
  ``tap_sim_time:=true`` on the sim time of the last tapped /clock frame (0 before the first), as a
  ``use_sim_time`` recorder would; publish time = the system time at the publisher's tap. At the stop
  the recorder reads until every pipe has ended (each node process writes an end frame with what it
  published and dropped, in ``tap`` of the summary), at most ``tap_limit`` seconds, not after a second
  signal.
- Priority: ``writer_nice`` (0-19) lowers the priority of the recorder's Python thread (taking,
  writing) and not of its DDS threads, so that behind a busy control loop the samples still move
  from the publishers into the reader queues (``qos_depth``) while the writing waits.
- Memory: every ``heap_trim_period`` seconds (default 1; 0 = never) the timer asks glibc
  (``malloc_trim``) to give the free pages of its heap back to the OS. When the recorder lags (in
  realtime it runs at nice 10 behind the control loop), its list of pending messages and the DDS
  reader histories grow with the lag; glibc keeps the freed heap, so without the trim the resident
  size records the worst lag so far and creeps over a long run (docs/performance.md, "Soak").
- Allocator: ``malloc_stats_after`` seconds (wall clock) after ready, when the stop is asked for
  (before the drain) and at the end, the recorder takes :func:`quadmanip_bringup.mallocstats.snapshot`
  (glibc's bytes in use, free and per arena); ``malloc`` in the summary holds ``first``, ``stop``,
  ``end`` and ``difference`` = stop - first (issue 10: what the soak's growth is made of).
- Memory probe (diagnosis of the soak, issue 10): ``QUADMANIP_TRACEMALLOC=S`` starts ``tracemalloc``,
  takes a snapshot S seconds after the recorder is ready and one at the end, and prints
  ``RECORDER_TRACEMALLOC {...}`` with the traced totals and the 15 allocation sites that grew most
  between the two (Python allocations only: native growth is RSS minus these).
"""
from __future__ import annotations

import importlib
import json
import os
import select
import signal
import threading
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import rclpy
from rclpy.clock import Clock
from rclpy.event_handler import SubscriptionEventCallbacks
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from quadmanip_ros.tap import FrameParser

from . import mallocstats
from .bagfile import BagError, BagWriter, Duration, QosProfile, qos_yaml
from .definitions import DefinitionError, full_type_name

NODE_NAME = "quadmanip_recorder"
DEFAULT_EXCLUDE = ["/rosout", "/parameter_events"]
_INFINITE_NS = 9223372036854775807


class RecorderConfigError(ValueError):
    """An invalid recorder parameter; the message names the key, the value and what is allowed."""


def parse_topic_spec(spec: str) -> tuple[str, str]:
    """``'/name:pkg/msg/Type'`` -> ``('/name', 'pkg/msg/Type')``."""
    name, sep, type_name = spec.rpartition(":")
    if not sep or not name or not type_name:
        raise RecorderConfigError(f"parameter 'topics': entry {spec!r} is not 'name:pkg/msg/Type'")
    try:
        return name.strip(), full_type_name(type_name.strip())
    except DefinitionError as exc:
        raise RecorderConfigError(f"parameter 'topics': entry {spec!r}: {exc}") from None


def message_class(type_name: str) -> type:
    """The Python message class of ``pkg/msg/Type`` (needed by rclpy even for raw subscriptions)."""
    pkg, _, name = full_type_name(type_name).split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError) as exc:
        raise RecorderConfigError(f"message type {type_name} is not importable ({exc}); "
                                  "is its package built and sourced?") from None


def _duration(d: Any) -> Duration:
    ns = int(d.nanoseconds)
    if ns <= 0 or ns >= _INFINITE_NS:
        return Duration(9223372036, 854775807)
    return Duration(ns // 1_000_000_000, ns % 1_000_000_000)


def offered_profile(qos: QoSProfile) -> QosProfile:
    """An rclpy QoS profile as the bag's offered-QoS record."""
    def name(policy: Any) -> str:
        return policy.name.lower()
    return QosProfile(history=name(qos.history), depth=int(qos.depth), reliability=name(qos.reliability),
                      durability=name(qos.durability), deadline=_duration(qos.deadline),
                      lifespan=_duration(qos.lifespan), liveliness=name(qos.liveliness),
                      liveliness_lease_duration=_duration(qos.liveliness_lease_duration),
                      avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions))


class Recorder(Node):
    """Subscribes raw and writes a bag. ``received``/``counts()`` are what arrived, ``written`` what is in it."""

    def __init__(self, **kwargs: Any):
        super().__init__(NODE_NAME, **kwargs)
        ro = ParameterDescriptor(read_only=True)
        stamp = datetime.now(timezone.utc).strftime("%Y_%m_%d-%H_%M_%S")
        self.declare_parameter("output", f"rosbag2_{stamp}", ro)
        self.declare_parameter("topics", Parameter.Type.STRING_ARRAY, ro)
        self.declare_parameter("exclude", DEFAULT_EXCLUDE, ro)
        self.declare_parameter("qos_depth", 1000, ro)
        self.declare_parameter("offered_depth", 0, ro)
        self.declare_parameter("compression", "zstd", ro)
        self.declare_parameter("chunk_size", 1024 * 1024, ro)
        self.declare_parameter("chunk_duration", 0.5, ro)
        self.declare_parameter("discover_period", 0.5, ro)
        self.declare_parameter("summary_path", "", ro)
        self.declare_parameter("take_batch", 64, ro)
        self.declare_parameter("expect_count", 0, ro)
        self.declare_parameter("expect_topics", Parameter.Type.STRING_ARRAY, ro)
        self.declare_parameter("malloc_stats_after", 60.0, ro)
        self.declare_parameter("heap_trim_period", 1.0, ro)
        self.declare_parameter("writer_nice", 0, ro)
        self.declare_parameter("wake_period", 0.005, ro)
        self.declare_parameter("tap_fds", Parameter.Type.INTEGER_ARRAY, ro)
        self.declare_parameter("tap_sim_time", False, ro)
        self.declare_parameter("tap_limit", 20.0, ro)

        try:
            specs = list(self.get_parameter("topics").value)
        except ParameterUninitializedException:
            specs = []
        depth = self._int("qos_depth", 1, 1_000_000)
        offered_depth = self._int("offered_depth", 0, 1_000_000) or depth
        chunk_size = self._int("chunk_size", 4096, 1 << 30)
        chunk_duration = self._float("chunk_duration", 0.001, 60.0)
        self.discover_period = self._float("discover_period", 0.01, 60.0)
        self.take_batch = self._int("take_batch", 1, 100_000)
        self.expect_count = self._int("expect_count", 0, 1 << 62)
        self.writer_nice = self._int("writer_nice", 0, 19)
        self.wake_period = self._float("wake_period", 0.0, 0.1)
        if self.wake_period * 1000.0 * 4 > depth:
            raise RecorderConfigError(f"parameter 'wake_period' = {self.wake_period} s: 'qos_depth' = {depth} "
                                      "cannot hold four wake periods of a 1 kHz topic")
        try:
            self.expect_topics = [str(t) for t in self.get_parameter("expect_topics").value]
        except ParameterUninitializedException:
            self.expect_topics = []
        self.malloc_stats_after = self._float("malloc_stats_after", 0.0, 86400.0)
        trim_period = self._float("heap_trim_period", 0.0, 3600.0)
        self._trim = HeapTrim(trim_period) if trim_period > 0 else None
        compression = self.get_parameter("compression").value
        if compression not in ("zstd", "none"):
            raise RecorderConfigError(f"parameter 'compression' = {compression!r}: allowed 'zstd' or 'none'")
        output = str(self.get_parameter("output").value)
        if not output:
            raise RecorderConfigError("parameter 'output' = '': a bag directory is required")
        self.exclude = set(self.get_parameter("exclude").value or [])
        self.summary_path = str(self.get_parameter("summary_path").value)
        topics = [parse_topic_spec(s) for s in specs]
        seen: set[str] = set()
        for name, _ in topics:
            if name in seen:
                raise RecorderConfigError(f"parameter 'topics': {name} is listed twice")
            seen.add(name)
        for _, type_name in topics:
            message_class(type_name)  # refuse an unknown type before the bag exists
        try:
            tap_fds = [int(f) for f in self.get_parameter("tap_fds").value]
        except ParameterUninitializedException:
            tap_fds = []
        self.tap_limit = self._float("tap_limit", 0.0, 3600.0)
        if tap_fds and not topics:
            raise RecorderConfigError("parameter 'tap_fds': a tap carries the listed 'topics'; none are listed")
        for fd in tap_fds:
            try:
                os.fstat(fd)
            except OSError:
                raise RecorderConfigError(f"parameter 'tap_fds': {fd} is not an open file descriptor") from None
        self.expect_topics = [self.resolve_topic_name(t) for t in self.expect_topics]
        unknown = sorted(set(self.expect_topics) - {self.resolve_topic_name(n) for n, _ in topics})
        if unknown and topics:
            raise RecorderConfigError(f"parameter 'expect_topics': {unknown} are not among the recorded "
                                      "'topics'")

        self.qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                              reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        self._offered_default = qos_yaml([QosProfile(depth=offered_depth)])
        try:
            self.writer = BagWriter(output, chunk_size=chunk_size,
                                    chunk_duration_ns=int(chunk_duration * 1e9),
                                    chunk_wall_s=chunk_duration, compression=compression)
        except BagError as exc:
            raise RecorderConfigError(f"parameter 'output' = {output!r}: {exc}") from None
        self.received: dict[str, int] = {}
        self.dds_lost: dict[str, int] = {}
        self.wakeups = 0    # wake-ups of the writing loop that found messages (spin_until_stopped)
        self.matched: dict[str, int] = {}   # publishers matched per topic, the reader's side
        self.malloc_first: dict[str, Any] | None = None
        self.malloc_stop: dict[str, Any] | None = None
        self._pending: list[tuple[str, bytes, int, int]] = []
        self.tap: TapReader | None = None
        self._topic_subs: dict[str, Any] = {}
        self._topic_cls: dict[str, type] = {}
        self.failed: str | None = None
        self._discover = not topics
        self._last_discovery = -1e9
        try:
            if tap_fds:
                names = [self.resolve_topic_name(n) for n, _ in topics]
                for name, (_, type_name) in zip(names, topics):
                    self.writer.add_topic(name, type_name, self._offered_default)
                    self.received[name] = 0
                    self.dds_lost[name] = 0
                    self.get_logger().info(f"recording {name} [{type_name}] from the tap")
                self.tap = TapReader(tap_fds, names, self.received, self.wake_period,
                                     sim_clock="/clock" if bool(self.get_parameter("tap_sim_time").value) else None)
                self.tap.start()
            else:
                for name, type_name in topics:
                    self._subscribe(self.resolve_topic_name(name), type_name, self._offered_default, self.qos)
        except BaseException:
            self.writer.close()
            raise
        self.create_timer(0.05, self._on_timer)
        if self._discover:
            self._discover_topics()
        if self.malloc_stats_after > 0:
            self._malloc_timer = self.create_timer(self.malloc_stats_after, self._first_malloc_snapshot,
                                                   clock=Clock())

    # -- parameters

    def _int(self, key: str, lo: int, hi: int) -> int:
        value = self.get_parameter(key).value
        if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
            raise RecorderConfigError(f"parameter {key!r} = {value!r}: allowed an integer in [{lo}, {hi}]")
        return value

    def _float(self, key: str, lo: float, hi: float) -> float:
        value = self.get_parameter(key).value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
            raise RecorderConfigError(f"parameter {key!r} = {value!r}: allowed a number in [{lo}, {hi}] s")
        return float(value)

    # -- subscriptions

    def _subscribe(self, name: str, type_name: str, offered_yaml: str, qos: QoSProfile) -> None:
        cls = message_class(type_name)
        self.writer.add_topic(name, type_name, offered_yaml)
        self.received[name] = 0
        self.dds_lost[name] = 0
        clock = self.get_clock()
        pending = self._pending
        received = self.received

        sub: Any = None
        batch = self.take_batch

        def on_message(data: bytes, info: dict[str, Any], topic: str = name) -> None:
            now = clock.now().nanoseconds
            pending.append((topic, data, now, info.get("source_timestamp") or now))
            n = 1
            # Under load, take what else is queued for this topic here: one executor dispatch per
            # message costs far more than the take itself.
            if batch > 1:
                with sub.handle:
                    while n < batch:
                        taken = sub.handle.take_message(cls, True)
                        if taken is None:
                            break
                        now = clock.now().nanoseconds
                        pending.append((topic, taken[0], now, taken[1].get("source_timestamp") or now))
                        n += 1
            received[topic] += n

        dds_lost = self.dds_lost

        def on_lost(info: Any, topic: str = name) -> None:
            # the cumulative count: events that come between two executor turns are merged, and their
            # total_count_change is not always the sum of the merged ones
            dds_lost[topic] = max(dds_lost[topic], int(info.total_count))

        matched = self.matched

        def on_matched(info: Any, topic: str = name) -> None:
            # the reader's side of the match: a volatile reader that matches a writer late gets only
            # what comes after (the writer's side can already count it as matched)
            n = int(info.current_count)
            if matched.get(topic) != n:
                matched[topic] = n
                print("RECORDER_MATCHED " + json.dumps({topic: n}), flush=True)

        sub = self.create_subscription(cls, name, on_message, qos, raw=True,
                                       event_callbacks=SubscriptionEventCallbacks(message_lost=on_lost,
                                                                                  matched=on_matched))
        self._topic_subs[name] = sub
        self._topic_cls[name] = cls
        self.get_logger().info(f"recording {name} [{type_name}]")

    def take_queued(self, name: str) -> int:
        """Take up to ``take_batch`` messages queued for topic ``name`` straight from its subscription
        (raw CDR and message info, exactly what the callback records); returns how many."""
        sub, cls = self._topic_subs[name], self._topic_cls[name]
        clock = self.get_clock()
        pending = self._pending
        n = 0
        # the clock's own handle, as Clock.now() reads it, without building a Time per message
        with sub.handle, clock.handle:
            get_now = clock.handle.get_now
            while n < self.take_batch:
                taken = sub.handle.take_message(cls, True)
                if taken is None:
                    break
                now = get_now().nanoseconds
                pending.append((name, taken[0], now, taken[1].get("source_timestamp") or now))
                n += 1
        self.received[name] += n
        return n

    def _discover_topics(self) -> None:
        self._last_discovery = time.monotonic()
        for name, types in self.get_topic_names_and_types():
            if name in self._topic_subs or name in self.exclude:
                continue
            if len(types) != 1:
                self.get_logger().warning(f"not recording {name}: more than one type {types}", once=True)
                continue
            publishers = self.get_publishers_info_by_topic(name)
            if not publishers:
                continue
            offered = [offered_profile(p.qos_profile) for p in publishers]
            qos = self.qos
            if any(p.reliability != "reliable" for p in offered):
                qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.qos.depth,
                                 reliability=ReliabilityPolicy.BEST_EFFORT,
                                 durability=DurabilityPolicy.VOLATILE)
            try:
                self._subscribe(name, types[0], qos_yaml(offered), qos)
            except (RecorderConfigError, BagError) as exc:
                self._topic_subs[name] = None
                self.get_logger().warning(f"not recording {name}: {exc}")

    # -- writing

    def _on_timer(self) -> None:
        try:
            self.write_pending()
            self.writer.flush_due()
            if self._trim is not None:
                self._trim.maybe()
        except BagError as exc:
            self.failed = str(exc)
            self.get_logger().error(f"writing the bag failed: {exc}")
        if self._discover and time.monotonic() - self._last_discovery >= self.discover_period:
            self._discover_topics()

    def write_pending(self) -> None:
        """Write every message taken so far, in arrival order (per source: DDS, each tap)."""
        write = self.writer.write
        if self.tap is not None:
            frames = self.tap.frames
            popleft = frames.popleft
            for _ in range(len(frames)):       # the reading thread appends meanwhile: take what is there
                topic, data, log_ns, pub_ns = popleft()
                write(topic, data, log_ns, pub_ns)
            if self.tap.error is not None and self.failed is None:
                self.failed = self.tap.error
        if not self._pending:
            return
        batch = self._pending[:]
        del self._pending[:]
        for topic, data, log_ns, pub_ns in batch:
            write(topic, data, log_ns, pub_ns)

    def counts(self) -> dict[str, int]:
        """Messages received per topic."""
        return dict(self.received)

    def _first_malloc_snapshot(self) -> None:
        self._malloc_timer.cancel()
        self.malloc_first = mallocstats.snapshot()

    def note_stop(self) -> None:
        """The allocator when the stop was asked for, before the drain's burst (``malloc.stop``)."""
        if self.malloc_stats_after > 0 and self.malloc_first is not None:
            self.malloc_stop = mallocstats.snapshot()

    def close(self) -> dict[str, Any]:
        """Write what is pending, finalise the bag and return the summary."""
        if self.tap is not None:
            self.tap.stop()
        try:
            self.write_pending()
        except BagError as exc:
            self.failed = str(exc)
        self.writer.close()
        summary = {"bag": str(self.writer.directory), "received": self.counts(),
                   "written": self.writer.counts(), "dds_lost": dict(self.dds_lost), "wakeups": self.wakeups,
                   "failed": self.failed}
        if self.tap is not None:
            summary["tap"] = self.tap.summary()
        if self.malloc_stats_after > 0:
            end = mallocstats.snapshot()
            last = self.malloc_stop or end
            summary["malloc"] = {"after_s": self.malloc_stats_after, "first": self.malloc_first,
                                 "stop": self.malloc_stop, "end": end,
                                 "difference": (mallocstats.difference(self.malloc_first, last)
                                                if self.malloc_first and last else None)}
        if self._trim is not None:
            summary["heap_trim"] = {"calls": self._trim.calls, "seconds": round(self._trim.seconds, 6)}
        if self.summary_path:
            Path(self.summary_path).write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
        return summary


def drain(executor: Executor, recorder: Recorder, idle_s: float = 0.2, limit_s: float = 5.0,
          expect_limit_s: float = 8.0, abort=lambda: False) -> None:
    """Take what DDS still holds for the recorder: spin until nothing arrived for ``idle_s``.

    With ``expect_count`` (the runner knows that many messages were published: in lockstep on every
    1 kHz topic, in realtime on the plant's), also until each topic of ``expect_topics`` (default:
    every recorded topic but /diagnostics) has that many, for at most
    ``expect_limit_s`` and unless ``abort()`` (a second signal: an interrupted run, whose topics will not
    be complete): a sample whose first delivery failed only comes with the reliable protocol's repair,
    after the writer's next heartbeat, which can be later than ``idle_s``."""
    start = last_change = time.monotonic()
    tap = getattr(recorder, "tap", None)
    if tap is not None:     # every tapped process ends its stream when it exits: read until then
        while not tap.ended() and not abort() and time.monotonic() - start < recorder.tap_limit:
            executor.spin_once(timeout_sec=0.02)
        recorder.write_pending()
        if tap.ended() and not recorder._topic_subs:
            return          # everything came through the tap, and its streams have ended: no more can come
    total = sum(recorder.received.values())

    expected = recorder.expect_topics or [t for t in recorder.received if t != "/diagnostics"]

    def short() -> bool:
        n = recorder.expect_count
        return bool(n) and not abort() and time.monotonic() - start < expect_limit_s and any(
            recorder.received.get(t, 0) < n for t in expected)

    while (time.monotonic() - last_change < idle_s and time.monotonic() - start < limit_s) or short():
        executor.spin_once(timeout_sec=0.02)
        now_total = sum(recorder.received.values())
        if now_total != total:
            total, last_change = now_total, time.monotonic()


def spin_until_stopped(executor: Executor, recorder: Recorder, stop: dict, period_s: float = 0.05) -> None:
    """The recorder's loop until a signal (``stop``) or a write failure.

    The subscriptions are waited on directly, on one rcl wait set (rclpy's own primitive), and each
    ready one is emptied with :meth:`Recorder.take_queued`: a SingleThreadedExecutor ``spin_once``
    rebuilds its wait set in Python from every entity of the node (subscriptions, timers, parameter
    services, QoS event handlers) on each call, ~0.5 ms here, which at 10 topics x 1 kHz made the
    recorder the busiest process of a lockstep run. Every ``period_s`` (and when the subscriptions
    change) the executor gets one non-blocking turn for the timer (batch write, chunk flush, topic
    discovery), parameter services and the clock. The loop returns to Python at least every
    ``period_s``, so signal handlers run. Falls back to ``executor.spin_once`` if this rclpy has no
    such wait set."""
    try:
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        _rclpy.WaitSet
    except (ImportError, AttributeError):  # pragma: no cover - other rclpy versions
        while "signal" not in stop and recorder.failed is None:
            executor.spin_once(timeout_sec=0.1)
        return
    from contextlib import ExitStack

    timeout_ns = int(period_s * 1e9)
    wake_period = recorder.wake_period
    next_turn = 0.0
    while "signal" not in stop and recorder.failed is None:
        subs = [(name, sub) for name, sub in recorder._topic_subs.items() if sub is not None]
        if not subs:                  # nothing to wait on yet (discovery mode): the executor's turn
            executor.spin_once(timeout_sec=period_s)
            continue
        with ExitStack() as handles:
            for _, sub in subs:
                handles.enter_context(sub.handle)
            handles.enter_context(recorder.context.handle)
            wait_set = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, recorder.context.handle)
            n_subs = len(recorder._topic_subs)
            while "signal" not in stop and recorder.failed is None and len(recorder._topic_subs) == n_subs:
                wait_set.clear_entities()
                for _, sub in subs:
                    wait_set.add_subscription(sub.handle)
                wait_set.wait(timeout_ns)
                ready = wait_set.get_ready_entities("subscription")
                if ready:
                    woke = time.monotonic()
                    recorder.wakeups += 1
                    for name, sub in subs:
                        if sub.handle.pointer in ready:
                            recorder.take_queued(name)
                    if wake_period:   # let the next messages gather in the reader queues
                        rest = woke + wake_period - time.monotonic()
                        if rest > 0:
                            time.sleep(rest)
                now = time.monotonic()
                if now >= next_turn:
                    next_turn = now + period_s
                    executor.spin_once(timeout_sec=0)


class TapReader:
    """The recorder's side of the record tap (``quadmanip_ros.tap``): a thread that reads the pipes
    ``fds`` every ``wake_period`` and queues (topic, CDR bytes, log ns, publish ns) in :attr:`frames`
    for the writing thread. It is started before the writing thread lowers its priority
    (``writer_nice``), so it keeps the process's: behind a busy loop the pipes are still emptied."""

    def __init__(self, fds: list[int], topics: list[str], received: dict[str, int], wake_period: float,
                 sim_clock: str | None = None):
        from collections import deque
        self.fds = list(fds)
        self.topics = list(topics)
        self.received = received
        self.wake_period = wake_period
        self.clock_index = self.topics.index(sim_clock) if sim_clock in self.topics else None
        self.sim = sim_clock is not None
        self.sim_ns = 0
        self.frames: deque = deque()
        self.parsers = {fd: FrameParser(len(self.topics)) for fd in self.fds}
        self.open = set(self.fds)
        self.wakeups = 0
        self.error: str | None = None
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="quadmanip_tap", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def ended(self) -> bool:
        """Every pipe has reached its end (the writers have exited or closed their taps)."""
        return not self.open

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop = True
        if self._thread.ident is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        poller = select.poll()
        for fd in self.fds:
            poller.register(fd, select.POLLIN | select.POLLHUP | select.POLLERR)
        try:
            while self.open and not self._stop:
                events = poller.poll(50)
                if not events:
                    continue
                woke = time.monotonic()
                self.wakeups += 1
                for fd, _ in events:
                    self._read(fd, poller)
                rest = woke + self.wake_period - time.monotonic()
                if rest > 0 and self.open:
                    time.sleep(rest)
        except Exception as exc:     # reported by the writing thread (write_pending): the bag is not whole
            self.error = f"reading the record tap failed: {exc!r}"
            self.open.clear()

    def _read(self, fd: int, poller) -> None:
        try:
            chunk = os.read(fd, 1 << 20)
        except BlockingIOError:
            return
        if not chunk:
            poller.unregister(fd)
            self.open.discard(fd)
            os.close(fd)
            return
        topics, received, append, clock_i = self.topics, self.received, self.frames.append, self.clock_index
        now = time.time_ns()
        for i, data, pub_ns in self.parsers[fd].feed(chunk):
            topic = topics[i]
            if self.sim:
                if i == clock_i and len(data) >= 12:   # CDR header (byte 1: 1 little, 0 big endian), int32 sec, uint32 nanosec
                    order = "little" if data[1] & 1 else "big"
                    sec, nsec = int.from_bytes(data[4:8], order, signed=True), int.from_bytes(data[8:12], order)
                    self.sim_ns = sec * 1_000_000_000 + nsec
                log_ns = self.sim_ns
            else:
                log_ns = now
            append((topic, data, log_ns, pub_ns))
            received[topic] += 1

    def summary(self) -> dict[str, Any]:
        """Per pipe whether it ended and the end frame's counts, and the totals over the pipes."""
        published: dict[str, int] = {}
        dropped: dict[str, int] = {}
        for p in self.parsers.values():
            for key, total in (("published", published), ("dropped", dropped)):
                for t, n in ((p.end or {}).get(key) or {}).items():
                    total[t] = total.get(t, 0) + int(n)
        return {"pipes": len(self.fds), "ended": sum(p.end is not None for p in self.parsers.values()),
                "open": len(self.open), "partial_bytes": sum(p.pending_bytes for p in self.parsers.values()),
                "published": published, "dropped": dropped, "wakeups": self.wakeups, "error": self.error}


class HeapTrim:
    """``malloc_trim(0)`` at most every ``period_s`` seconds (glibc; a no-op elsewhere). ``calls`` and
    ``seconds`` count what it cost."""

    def __init__(self, period_s: float):
        import ctypes
        import ctypes.util
        self.period_s = period_s
        self.calls = 0
        self.seconds = 0.0
        self._next = time.monotonic() + period_s
        try:
            self._fn = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
            self._fn.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            self._fn = None

    @property
    def available(self) -> bool:
        return self._fn is not None

    def maybe(self) -> bool:
        now = time.monotonic()
        if self._fn is None or now < self._next:
            return False
        self._fn(0)
        done = time.monotonic()
        self.calls += 1
        self.seconds += done - now
        self._next = done + self.period_s
        return True


class MemoryProbe:
    """tracemalloc snapshots for the memory probe: one ``after_s`` seconds in, one at the end."""

    def __init__(self, after_s: float):
        import tracemalloc
        self.after_s = after_s
        self._tm = tracemalloc
        self._first: Any = None
        self._first_rss = 0
        tracemalloc.start(4)

    @classmethod
    def from_env(cls) -> "MemoryProbe | None":
        raw = os.environ.get("QUADMANIP_TRACEMALLOC", "")
        if not raw:
            return None
        try:
            after = float(raw)
        except ValueError:
            raise SystemExit(f"QUADMANIP_TRACEMALLOC = {raw!r}: a number of seconds is required") from None
        return cls(after)

    @staticmethod
    def _rss_kb() -> int:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        return 0

    def first(self) -> None:
        if self._first is None:
            self._first = self._tm.take_snapshot()
            self._first_rss = self._rss_kb()

    def report(self) -> dict[str, Any]:
        end = self._tm.take_snapshot()
        out: dict[str, Any] = {"traced_kb_end": self._tm.get_traced_memory()[0] // 1024,
                               "rss_kb_end": self._rss_kb()}
        if self._first is None:
            out["error"] = "the run ended before the first snapshot"
            return out
        stats = end.compare_to(self._first, "traceback")
        out["rss_kb_first"] = self._first_rss
        out["traced_kb_first"] = sum(s.size for s in self._first.statistics("filename")) // 1024
        out["top"] = [{"kb": s.size_diff / 1024, "count": s.count_diff,
                       "where": [f"{f.filename}:{f.lineno}" for f in s.traceback]} for s in stats[:15]]
        return out


def _lower_this_thread(nice: int) -> None:
    """Lower the priority of the calling thread only (Linux: a thread id in PRIO_PROCESS); the DDS
    threads, created with the node, keep the process's priority and go on filling the reader queues."""
    if nice:
        import threading
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                       os.getpriority(os.PRIO_PROCESS, 0) + nice)


def record(executor: Executor, recorder: Recorder, stop: dict) -> dict[str, Any]:
    """The recorder's life after construction, in the calling thread: announce it (``RECORDER_READY``),
    take and write until ``stop`` has a ``signal`` (a second one -- ``count`` > 1 -- skips waiting for
    ``expect_count``), drain, close the bag and print ``RECORDER_SUMMARY``. Returns the summary."""
    _lower_this_thread(recorder.writer_nice)
    probe = MemoryProbe.from_env()
    if probe is not None:
        recorder.create_timer(probe.after_s, probe.first, clock=Clock())
    print("RECORDER_READY " + json.dumps({"bag": str(recorder.writer.directory),
                                          "topics": sorted(recorder.received)}), flush=True)
    try:
        # a loop in Python: Python runs signal handlers only between bytecodes of the main
        # thread, so the loop returns to Python at least every 0.05 s (spin_until_stopped).
        # rclpy.experimental.EventsExecutor is not used: its spin_once raises SystemError for
        # these raw subscriptions whose callback takes the message info, and its spin() never
        # returns to Python for signals.
        profile_dir = os.environ.get("QUADMANIP_PROFILE")   # cProfile of the loop, as spin.py does
        if profile_dir:
            import cProfile
            os.makedirs(profile_dir, exist_ok=True)
            prof = cProfile.Profile()
            prof.enable()
        spin_until_stopped(executor, recorder, stop)
        if profile_dir:
            prof.disable()
            prof.dump_stats(os.path.join(profile_dir, f"recorder-{os.getpid()}.prof"))
        recorder.note_stop()
        drain(executor, recorder, abort=lambda: stop.get("count", 0) > 1)
    finally:
        summary = recorder.close()
        print("RECORDER_SUMMARY " + json.dumps(summary), flush=True)
        if probe is not None:
            print("RECORDER_TRACEMALLOC " + json.dumps(probe.report()), flush=True)
    return summary


class HostedRecorder:
    """The recorder inside another node process (``quadmanip_bringup.container ... recorder``; the
    runner's ``QUADMANIP_RECORDER_HOST=controllers``): the same :class:`Recorder` with its own
    executor and loop (:func:`record`) in a thread of that process, so that the topics published in
    the process reach it without crossing a process boundary (Fast DDS delivers them in-process).
    The host's loop does not spin it: :func:`quadmanip_ros.spin.run_nodes` calls :meth:`start` after
    creating the nodes and :meth:`finish` after its own loop and drain, before destroying them."""

    def __init__(self, recorder: Recorder):
        import threading
        self.node = recorder
        self.stop: dict[str, int] = {}
        self.summary: dict[str, Any] | None = None
        self.error: BaseException | None = None
        self._executor = SingleThreadedExecutor()
        self._executor.add_node(recorder)
        self._thread = threading.Thread(target=self._run, name="quadmanip_recorder", daemon=True)

    def _run(self) -> None:
        try:
            self.summary = record(self._executor, self.node, self.stop)
        except BaseException as exc:     # reported by finish(), in the host's thread
            self.error = exc

    def start(self) -> None:
        self._thread.start()

    def finish(self, second: bool = False, timeout_s: float = 60.0) -> dict[str, Any] | None:
        """Ask the loop to stop (as SIGINT does to the recorder process), wait for the bag to be
        closed and return the summary (None if it did not finish in ``timeout_s``)."""
        self.stop.setdefault("signal", signal.SIGINT)
        self.stop["count"] = self.stop.get("count", 0) + (2 if second else 1)
        if self._thread.ident is None:      # never started (the host failed first): close the bag here
            self.summary = self.node.close()
        else:
            self._thread.join(timeout_s)
        self._executor.remove_node(self.node)
        if self.error is not None:
            raise self.error
        return self.summary


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv if argv is None else argv)
    # rclpy's own handlers would shut the context down before the last messages are taken; ours only
    # set a flag that the spin loop checks (nothing else: a handler must not take locks).
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop: dict[str, int] = {}

    def request_stop(signum: int, _frame: Any) -> None:
        stop.setdefault("signal", signum)
        stop["count"] = stop.get("count", 0) + 1   # a second signal: stop without waiting for expect_count

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            recorder = Recorder()
        except (RecorderConfigError, BagError) as exc:
            print(f"{NODE_NAME}: {exc}", file=sys.stderr, flush=True)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(recorder)
        try:
            summary = record(executor, recorder, stop)
        finally:
            executor.remove_node(recorder)
            recorder.destroy_node()
        return 1 if summary["failed"] else 0
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
