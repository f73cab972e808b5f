"""The recorder node in its own process on a leased, localhost-only DDS domain: what the test publishes is
exactly what the bag holds; SIGINT/SIGTERM finalise the bag, SIGKILL leaves one that repair recovers."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import pytest
from rclpy.serialization import deserialize_message

from quadmanip_bringup.bagfile import BagError, BagReader, read_metadata, repair
from quadmanip_bringup.isolation import DomainLease, acquire_domain

pytestmark = pytest.mark.ros

TOPICS = {"/qm/measurement": "quadmanip_msgs/msg/Measurement",
          "/qm/wrench": "geometry_msgs/msg/WrenchStamped",
          "/clock": "rosgraph_msgs/msg/Clock"}
DEADLINE_S = 30.0  # failure bound only: discovery on a loaded machine


class Recorder:
    """A recorder process; its stdout is collected by a thread so that it never blocks on a full pipe."""

    def __init__(self, env: dict[str, str], *params: str, pass_fds: tuple = ()):
        args = [sys.executable, "-m", "quadmanip_bringup.recorder_node", "--ros-args"]
        for p in params:
            args += ["-p", p]
        self.proc = subprocess.Popen(args, env=env, start_new_session=True, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, pass_fds=pass_fds)
        self.lines: list[str] = []
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if line.startswith("RECORDER_READY"):
                self._ready.set()
        self._ready.set()

    def wait_ready(self) -> None:
        assert self._ready.wait(DEADLINE_S), "recorder did not start"
        assert self.proc.poll() is None, "recorder exited:\n" + self.output()

    def signal(self, sig: int) -> int:
        os.killpg(self.proc.pid, sig)
        rc = self.proc.wait(timeout=DEADLINE_S)
        self._reader.join(timeout=5)
        return rc

    def summary(self) -> dict:
        for line in self.lines:
            if line.startswith("RECORDER_SUMMARY "):
                return json.loads(line[len("RECORDER_SUMMARY "):])
        raise AssertionError("no summary line:\n" + self.output())

    def output(self) -> str:
        return "\n".join(self.lines)

    def close(self) -> None:
        if self.proc.poll() is None:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(self.proc.pid, sig)
                    self.proc.wait(timeout=5)
                    break
                except ProcessLookupError:
                    break
                except subprocess.TimeoutExpired:
                    continue
        if self.proc.stdout:
            self.proc.stdout.close()


@pytest.fixture
def domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[DomainLease]:
    lease = acquire_domain()
    for key, value in lease.env({}).items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("ROS_LOCALHOST_ONLY", raising=False)
    yield lease
    lease.release()


@pytest.fixture
def recorders(domain: DomainLease) -> Iterator[list[Recorder]]:
    started: list[Recorder] = []
    yield started
    for r in started:
        r.close()


@pytest.fixture
def publisher_node(domain: DomainLease):
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain.domain_id)
    node = Node("qm_recorder_test", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    yield node
    ex.shutdown()
    node.destroy_node()
    ctx.try_shutdown()


def make_publishers(node) -> dict[str, object]:
    from geometry_msgs.msg import WrenchStamped
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    from quadmanip_msgs.msg import Measurement

    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    classes = {"/qm/measurement": Measurement, "/qm/wrench": WrenchStamped, "/clock": Clock}
    return {name: node.create_publisher(cls, name, qos) for name, cls in classes.items()}


def wait_matched(pubs: dict[str, object], recorder: Recorder) -> None:
    """Both sides of every match: the writers see the recorder's readers, and the recorder's readers
    (``RECORDER_MATCHED``) see the writers. The writer's side alone is not enough: a volatile reader
    that matches later receives only what is published after (a full-suite run once lost all but the
    last 3 of 600 /qm/wrench messages that way)."""
    deadline = time.monotonic() + DEADLINE_S

    def reader_side() -> dict[str, int]:
        seen: dict[str, int] = {}
        for line in list(recorder.lines):
            if line.startswith("RECORDER_MATCHED "):
                seen.update(json.loads(line[len("RECORDER_MATCHED "):]))
        return seen

    while (any(p.get_subscription_count() < 1 for p in pubs.values())
           or any(reader_side().get(name, 0) < 1 for name in pubs)):
        assert time.monotonic() < deadline, "recorder never subscribed:\n" + recorder.output()
        assert recorder.proc.poll() is None, "recorder exited:\n" + recorder.output()
        time.sleep(0.05)


def publish_ticks(pubs: dict[str, object], ticks: int, rate_hz: float = 1000.0) -> None:
    """Per tick: /clock, a measurement, and a wrench every other tick, paced at rate_hz."""
    from geometry_msgs.msg import WrenchStamped
    from rosgraph_msgs.msg import Clock

    from quadmanip_msgs.msg import Measurement

    t0 = time.perf_counter()
    for k in range(ticks):
        c = Clock()
        c.clock.sec, c.clock.nanosec = divmod(k * 1_000_000, 10**9)
        pubs["/clock"].publish(c)
        m = Measurement()
        m.tick = k
        m.q[0] = 0.5 * k
        pubs["/qm/measurement"].publish(m)
        if k % 2 == 0:
            w = WrenchStamped()
            w.wrench.force.z = float(k)
            pubs["/qm/wrench"].publish(w)
        while time.perf_counter() < t0 + (k + 1) / rate_hz:
            time.sleep(0.0002)


def start_recording(domain: DomainLease, recorders: list, publisher_node, bag: Path, *params: str):
    """A recorder of TOPICS into ``bag`` (with ``params``), ready and matched by the test's publishers."""
    rec = Recorder(domain.env(), f"output:={bag}", topic_params(), *params)
    recorders.append(rec)
    rec.wait_ready()
    pubs = make_publishers(publisher_node)
    wait_matched(pubs, rec)
    return rec, pubs


def expected(ticks: int) -> dict[str, int]:
    return {"/clock": ticks, "/qm/measurement": ticks, "/qm/wrench": (ticks + 1) // 2}


def topic_params() -> str:
    return "topics:=[" + ", ".join(f"'{n}:{t}'" for n, t in TOPICS.items()) + "]"


def first_ticks(bag: Path) -> dict[str, int]:
    """The tick of the first message of each topic in the bag (the one publish_ticks gave it)."""
    from geometry_msgs.msg import WrenchStamped
    from rosgraph_msgs.msg import Clock

    from quadmanip_msgs.msg import Measurement
    tick = {"/clock": lambda m: (m.clock.sec * 10**9 + m.clock.nanosec) // 1_000_000,
            "/qm/measurement": lambda m: m.tick, "/qm/wrench": lambda m: int(m.wrench.force.z)}
    classes = {"/qm/measurement": Measurement, "/qm/wrench": WrenchStamped, "/clock": Clock}
    first: dict[str, int] = {}
    for m in BagReader(bag).messages():
        if m.topic not in first:
            first[m.topic] = tick[m.topic](deserialize_message(m.data, classes[m.topic]))
    return first


def measurement_ticks(bag: Path) -> list[int]:
    from quadmanip_msgs.msg import Measurement
    return [deserialize_message(m.data, Measurement).tick
            for m in BagReader(bag).messages(["/qm/measurement"])]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_recorder_writes_exactly_what_was_published(tmp_path, domain, recorders, publisher_node, sig):
    bag = tmp_path / "rec"
    rec, pubs = start_recording(domain, recorders, publisher_node, bag)
    ticks = 1500
    publish_ticks(pubs, ticks)
    time.sleep(0.3)  # the recorder drains what DDS still holds after the signal as well
    assert rec.signal(sig) == 0, rec.output()

    summary = rec.summary()
    assert summary["received"] == expected(ticks), rec.output()
    assert summary["written"] == expected(ticks)
    info = read_metadata(bag)
    assert info["message_count"] == sum(expected(ticks).values())
    with BagReader(bag) as r:
        assert {n: t.message_count for n, t in r.topics.items()} == expected(ticks)
        assert r.types == TOPICS
        assert sum(1 for _ in r.messages()) == r.message_count
    assert measurement_ticks(bag) == list(range(ticks))  # reliable: nothing lost, nothing reordered


def test_recorder_takes_in_batches_one_wake_up_per_period(tmp_path, domain, recorders, publisher_node):
    """With ``wake_period`` the loop sleeps between wake-ups: messages gather in the reader queues and
    are taken together, and nothing is lost or reordered."""
    bag = tmp_path / "batched"
    rec, pubs = start_recording(domain, recorders, publisher_node, bag, "wake_period:=0.02")
    ticks = 1500
    t0 = time.monotonic()
    publish_ticks(pubs, ticks)
    time.sleep(0.3)
    elapsed = time.monotonic() - t0
    assert rec.signal(signal.SIGTERM) == 0, rec.output()
    summary = rec.summary()
    assert summary["written"] == expected(ticks)
    assert measurement_ticks(bag) == list(range(ticks))
    # 3750 messages; one wake-up per 20 ms at most while they came (plus the matching's few samples
    # before t0: none are published then, so only the bound's +2 slack)
    assert 1 <= summary["wakeups"] <= elapsed / 0.02 + 2, summary["wakeups"]


def test_recorder_uses_sim_time_when_asked(tmp_path, domain, recorders, publisher_node):
    bag = tmp_path / "sim"
    rec, pubs = start_recording(domain, recorders, publisher_node, bag, "use_sim_time:=true")
    ticks = 400
    publish_ticks(pubs, ticks)
    time.sleep(0.3)
    assert rec.signal(signal.SIGINT) == 0, rec.output()
    assert rec.summary()["written"] == expected(ticks)
    times = [m.log_time_ns for m in BagReader(bag).messages(["/qm/measurement"])]
    # log time is the recorder's /clock time at receipt: within the published sim time, not wall time
    assert 0 <= min(times) and max(times) <= (ticks - 1) * 1_000_000
    assert times == sorted(times)


def test_sigkilled_recorder_leaves_a_repairable_bag(tmp_path, domain, recorders, publisher_node):
    bag = tmp_path / "killed"
    rec, pubs = start_recording(domain, recorders, publisher_node, bag)
    ticks = 1200
    publish_ticks(pubs, ticks)
    time.sleep(1.5)  # longer than the chunk's wall-clock bound (0.5 s): everything is on disk
    rec.signal(signal.SIGKILL)
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(BagError):
        BagReader(bag)
    report = repair(bag)
    assert report.topic_counts == expected(ticks), report
    assert measurement_ticks(bag) == list(range(ticks))

    from rosbags.rosbag2 import Reader
    with Reader(bag) as reader:
        assert reader.message_count == sum(expected(ticks).values())


def test_invalid_parameters_are_refused(tmp_path, domain, recorders):
    env = domain.env()
    for params, needle in [
        (["topics:=['/a:not_a_type']"], "parameter 'topics'"),
        (["topics:=['/a:quadmanip_msgs/msg/NoSuch']"], "not importable"),
        (["qos_depth:=0"], "parameter 'qos_depth' = 0"),
        (["compression:=brotli"], "parameter 'compression'"),
        ([topic_params(), "expect_topics:=['/not/recorded']"], "parameter 'expect_topics'"),
        (["qos_depth:=100", "wake_period:=0.05"], "parameter 'wake_period' = 0.05"),
        (["wake_period:=0.5"], "parameter 'wake_period' = 0.5"),
    ]:
        rec = Recorder(env, f"output:={tmp_path / 'x'}", *params)
        recorders.append(rec)
        rc = rec.proc.wait(timeout=DEADLINE_S)
        rec._reader.join(timeout=5)
        assert rc == 2, rec.output()
        assert needle in rec.output(), rec.output()
    assert not (tmp_path / "x").exists()


def test_recorder_discovers_topics_when_none_are_listed(tmp_path, domain, recorders, publisher_node):
    pubs = make_publishers(publisher_node)  # before the recorder: it subscribes what it finds
    bag = tmp_path / "all"
    rec = Recorder(domain.env(), f"output:={bag}", "discover_period:=0.1")
    recorders.append(rec)
    rec.wait_ready()
    wait_matched(pubs, rec)
    ticks = 300
    publish_ticks(pubs, ticks)
    time.sleep(0.3)
    assert rec.signal(signal.SIGINT) == 0, rec.output()
    with BagReader(bag) as r:
        assert {n: r.topics[n].message_count for n in TOPICS} == expected(ticks)
        assert {n: r.types[n] for n in TOPICS} == TOPICS
        assert "/rosout" not in r.topics and "/parameter_events" not in r.topics
        offered = r.topics["/qm/measurement"].qos_yaml
    # discovered topics store the publishers' offers as the graph reports them; DDS does not
    # propagate history/depth, so those read "unknown"/0, as in bags of ros2 bag record
    assert "reliability: reliable" in offered and "durability: volatile" in offered


class _Arrivals:
    """A stand-in executor for :func:`drain`: each spin_once delivers the next step's messages,
    taking 0.5 s of (fake) time when ``pause_at`` is reached, as a stalled machine would."""

    def __init__(self, recorder, steps: list[dict[str, int]], clock: list[float], pause_at: int):
        self.recorder, self.steps, self.clock, self.pause_at, self.calls = recorder, steps, clock, pause_at, 0

    def spin_once(self, timeout_sec: float) -> None:
        self.clock[0] += 0.5 if self.calls == self.pause_at else timeout_sec
        if self.calls < len(self.steps):
            for t, n in self.steps[self.calls].items():
                self.recorder.received[t] += n
        self.calls += 1


def _fake_drain(monkeypatch, expect_topics: list[str], pause_at: int = 3):
    from types import SimpleNamespace

    from quadmanip_bringup import recorder_node
    clock = [0.0]
    monkeypatch.setattr(recorder_node.time, "monotonic", lambda: clock[0])
    rec = SimpleNamespace(received={"/clock": 0, "/m": 0, "/ctl": 0, "/diagnostics": 0},
                          expect_count=10, expect_topics=expect_topics)
    # the plant's topics reach 10 only after a pause longer than idle_s; the controller's never do
    steps = [{"/clock": 2, "/m": 2, "/ctl": 1}] * 3 + [{"/clock": 4, "/m": 4}]
    ex = _Arrivals(rec, steps, clock, pause_at)
    recorder_node.drain(ex, rec, idle_s=0.2, expect_limit_s=8.0)
    return rec, clock[0]


def test_drain_waits_for_the_expected_topics_only(monkeypatch):
    rec, t = _fake_drain(monkeypatch, ["/clock", "/m"])
    # a pause of 0.5 s (> idle_s) did not end the drain: /clock and /m were short of expect_count
    assert rec.received["/clock"] == rec.received["/m"] == 10
    assert t < 1.0, "it waited for /ctl, which is not expected to be complete"


def test_drain_without_expect_topics_waits_for_every_topic_but_diagnostics(monkeypatch):
    rec, t = _fake_drain(monkeypatch, [])
    assert rec.received["/clock"] == 10 and rec.received["/ctl"] == 3
    assert 8.0 <= t < 8.2, "every topic but /diagnostics is expected: /ctl keeps it waiting to the limit"


def test_drain_after_the_taps_ended_does_not_wait_for_expect_count(monkeypatch):
    """Every topic came through the record tap and its streams have ended: the drain returns without
    waiting ``expect_limit_s`` for counts that can no longer grow (realtime: a controller's topics)."""
    from types import SimpleNamespace

    from quadmanip_bringup import recorder_node
    clock = [0.0]
    monkeypatch.setattr(recorder_node.time, "monotonic", lambda: clock[0])
    tap = SimpleNamespace(open={3}, ended=lambda: not tap.open)
    rec = SimpleNamespace(received={"/m": 5}, expect_count=10, expect_topics=["/m"], tap=tap, tap_limit=20.0,
                          _topic_subs={}, written=0)
    rec.write_pending = lambda: setattr(rec, "written", rec.written + 1)

    class Ex:
        calls = 0

        def spin_once(self, timeout_sec):
            clock[0] += timeout_sec
            Ex.calls += 1
            if Ex.calls == 3:
                tap.open.clear()        # the last writer exited
    recorder_node.drain(Ex(), rec, idle_s=0.2, expect_limit_s=8.0)
    assert Ex.calls == 3 and rec.written == 1 and clock[0] < 0.1


def test_recorder_counts_the_samples_dds_reports_lost(tmp_path, domain, recorders, publisher_node):
    """Publishers with a keep-last 1 history and the recorder process stopped for 0.5 s: what the
    reliable protocol cannot repair DDS reports as lost, and received + lost is what was published
    (each topic, exactly: the counter misses no event)."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    from quadmanip_msgs.msg import Measurement

    bag = tmp_path / "lossy"
    # reader queues deep enough for the burst that comes when the process resumes: with the default
    # 1000, ~45 samples per 1 kHz topic were overwritten in the keep-last reader history before the
    # recorder took them, which DDS does not report (the runner's published-vs-written count does)
    rec = Recorder(domain.env(), f"output:={bag}", topic_params(), "qos_depth:=10000")
    recorders.append(rec)
    rec.wait_ready()
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    classes = {"/qm/measurement": Measurement, "/qm/wrench": WrenchStamped, "/clock": Clock}
    pubs = {name: publisher_node.create_publisher(cls, name, qos) for name, cls in classes.items()}
    wait_matched(pubs, rec)
    ticks = 4000

    # The stall stays well under Fast DDS's shared-memory health check (healthy_check_timeout_ms,
    # 1000 ms by default). A listener frozen across two checks more than that apart gets its port
    # marked bad (SharedMemGlobal::Port::WatchTask::update_status_all_listeners), and then writer and
    # reader each regenerate it; when they end up on different segments the recorder hears nothing
    # more and no loss is reported. A 2 s stall did that in CI 1 time in ~40 (received: exactly what
    # was published before the stop, 0 lost); /dev/shm showed the port regenerated after 2 s stalls
    # and never after 0.5 s ones (docs/performance.md, session 18). 0.5 s still overflows the port's
    # 512-descriptor queue: ~1000 samples are lost at these rates.
    def stall() -> None:
        time.sleep(0.5)
        os.killpg(rec.proc.pid, signal.SIGSTOP)
        time.sleep(0.5)
        os.killpg(rec.proc.pid, signal.SIGCONT)

    staller = threading.Thread(target=stall)
    staller.start()
    try:
        publish_ticks(pubs, ticks)
    finally:
        staller.join()
        os.killpg(rec.proc.pid, signal.SIGCONT)
    # What the stall left unacknowledged is repaired, or reported lost, only when the reader hears the
    # writer's next heartbeat; after the last write that is the periodic one, every 3 s by Fast DDS's
    # default (WriterTimes::heartbeat_period). One second was too short on a loaded machine: the last
    # samples then arrived 1-2 s after publishing ended and the balance missed them (4 of 15 runs with
    # the cores busy; 0 of 12 with 4 s; issue 9, session 11 note).
    time.sleep(4.0)
    assert rec.signal(signal.SIGINT) == 0, rec.output()
    summary = rec.summary()
    lost, received = summary["dds_lost"], summary["received"]
    assert sum(lost.values()) > 0, f"the stall lost nothing: the test did not exercise the counter {summary}"
    assert summary["written"] == received
    # A volatile reader expects the samples from the first one it gets on: with a keep-last 1 writer
    # the few published while the recorder's side of the match was still being discovered (the
    # writer had matched it) are not in its history and not lost either. From there on, each topic:
    first = first_ticks(bag)
    for topic, n in expected(ticks).items():
        published_since = n - (first[topic] + 1) // 2 if topic == "/qm/wrench" else n - first[topic]
        assert received[topic] + lost[topic] == published_since, (topic, first, summary)


def test_summary_has_the_allocator_early_and_at_the_end(tmp_path, domain, recorders, publisher_node):
    from quadmanip_bringup import mallocstats
    if not mallocstats.available():
        pytest.skip("not glibc")
    bag = tmp_path / "malloc"
    rec, pubs = start_recording(domain, recorders, publisher_node, bag, "malloc_stats_after:=0.1")
    publish_ticks(pubs, 300)
    assert rec.signal(signal.SIGINT) == 0, rec.output()
    m = rec.summary()["malloc"]
    assert m["after_s"] == 0.1
    for snap in (m["first"], m["stop"], m["end"]):
        assert snap["arenas"] == len(snap["arena_kB"]) >= 1 and snap["in_use_kB"] > 0
        assert snap["pymalloc"]["arenas"] >= 1 and snap["process"]["rss_anon"] > 0
    assert m["difference"]["in_use_kB"] == m["stop"]["in_use_kB"] - m["first"]["in_use_kB"]


def _tap_frames(tap, ticks: range) -> None:
    """Per tick: /clock (sim time k ms), the measurement, and every other tick the wrench, as the
    node processes' taps send them (CDR bytes from rclpy's serializer)."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    from quadmanip_msgs.msg import Measurement
    names = list(TOPICS)
    clock, meas, wrench = Clock(), Measurement(), WrenchStamped()
    for k in ticks:
        clock.clock.sec, clock.clock.nanosec = divmod(k * 1_000_000, 1_000_000_000)
        tap.put(names.index("/clock"), serialize_message(clock), time.time_ns())
        meas.tick = k
        tap.put(names.index("/qm/measurement"), serialize_message(meas), time.time_ns())
        if k % 2 == 0:
            wrench.wrench.force.z = float(k)
            tap.put(names.index("/qm/wrench"), serialize_message(wrench), time.time_ns())


def test_recorder_reads_the_tap_to_its_end_after_the_signal(tmp_path, domain, recorders):
    """The record tap (quadmanip_ros.tap): the listed topics come through a pipe, not DDS. After
    SIGINT the recorder keeps reading until the writer has ended its stream; log time follows the
    tapped /clock (``tap_sim_time``); the summary carries the writer's own counts."""
    from quadmanip_ros.tap import RecordTap, make_pipe
    r, w = make_pipe()
    bag = tmp_path / "tapped"
    rec = Recorder(dict(os.environ), f"output:={bag}", topic_params(), f"tap_fds:=[{r}]", "tap_sim_time:=true",
                   pass_fds=(r,))
    recorders.append(rec)
    os.close(r)
    rec.wait_ready()
    tap = RecordTap(w, list(TOPICS), "block")
    _tap_frames(tap, range(0, 1000))
    os.killpg(rec.proc.pid, signal.SIGINT)
    time.sleep(0.5)                      # stopped, but the stream has not ended: it must still read
    _tap_frames(tap, range(1000, 1500))
    assert rec.proc.poll() is None, rec.output()
    assert tap.close()
    assert rec.proc.wait(timeout=DEADLINE_S) == 0, rec.output()
    rec._reader.join(timeout=5)
    summary = rec.summary()
    assert summary["written"] == expected(1500), rec.output()
    assert summary["tap"]["ended"] == 1 and summary["tap"]["open"] == 0 and summary["tap"]["partial_bytes"] == 0
    assert summary["tap"]["published"] == expected(1500) and not summary["tap"]["dropped"]
    assert measurement_ticks(bag) == list(range(1500))
    # each measurement came right after the /clock of its tick: logged at that sim time
    times = [m.log_time_ns for m in BagReader(bag).messages(["/qm/measurement"])]
    assert times == [k * 1_000_000 for k in range(1500)]
    assert first_ticks(bag) == {"/clock": 0, "/qm/measurement": 0, "/qm/wrench": 0}


def test_tap_fds_must_be_open_descriptors(tmp_path, domain, recorders):
    rec = Recorder(dict(os.environ), f"output:={tmp_path / 'x'}", topic_params(), "tap_fds:=[987]")
    recorders.append(rec)
    assert rec.proc.wait(timeout=DEADLINE_S) == 2
    rec._reader.join(timeout=5)
    assert "'tap_fds': 987 is not an open file descriptor" in rec.output()
