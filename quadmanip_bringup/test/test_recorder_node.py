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

    def __init__(self, env: dict[str, str], *params: str):
        args = [sys.executable, "-m", "quadmanip_bringup.recorder_node", "--ros-args"]
        for p in params:
            args += ["-p", p]
        self.proc = subprocess.Popen(args, env=env, start_new_session=True, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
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
    deadline = time.monotonic() + DEADLINE_S
    while any(p.get_subscription_count() < 1 for p in pubs.values()):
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


def expected(ticks: int) -> dict[str, int]:
    return {"/clock": ticks, "/qm/measurement": ticks, "/qm/wrench": (ticks + 1) // 2}


def topic_params() -> str:
    return "topics:=[" + ", ".join(f"'{n}:{t}'" for n, t in TOPICS.items()) + "]"


def measurement_ticks(bag: Path) -> list[int]:
    from quadmanip_msgs.msg import Measurement
    return [deserialize_message(m.data, Measurement).tick
            for m in BagReader(bag).messages(["/qm/measurement"])]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_recorder_writes_exactly_what_was_published(tmp_path, domain, recorders, publisher_node, sig):
    bag = tmp_path / "rec"
    rec = Recorder(domain.env(), f"output:={bag}", topic_params())
    recorders.append(rec)
    rec.wait_ready()
    pubs = make_publishers(publisher_node)
    wait_matched(pubs, rec)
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


def test_recorder_uses_sim_time_when_asked(tmp_path, domain, recorders, publisher_node):
    bag = tmp_path / "sim"
    rec = Recorder(domain.env(), f"output:={bag}", topic_params(), "use_sim_time:=true")
    recorders.append(rec)
    rec.wait_ready()
    pubs = make_publishers(publisher_node)
    wait_matched(pubs, rec)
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
    rec = Recorder(domain.env(), f"output:={bag}", topic_params())
    recorders.append(rec)
    rec.wait_ready()
    pubs = make_publishers(publisher_node)
    wait_matched(pubs, rec)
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
