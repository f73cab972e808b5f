"""Lockstep determinism: for the same seed, the ROS graph in each deployment (aircraft, processes,
single) and the in-process engine produce bit-identical message sequences on every loop topic.

Compared on the decoded values (every float64 bit pattern, every integer, every string), not on the
CDR bytes: rclpy's serializer leaves alignment padding uninitialised, so two equal messages can differ
in their padding bytes."""
from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import deserialize_message

from quadmanip_bringup.bagfile import BagReader
from quadmanip_bringup.engine import Engine
from quadmanip_bringup.bagfile import BagWriter
from quadmanip_bringup.runner import run_ros
from quadmanip_bringup.scenario import load
from quadmanip_ros.topics import msg_class

pytestmark = pytest.mark.ros

DURATION = 2.0


def _plain(msg):
    if hasattr(msg, "get_fields_and_field_types"):
        return tuple((f, _plain(getattr(msg, f))) for f in msg.get_fields_and_field_types())
    if isinstance(msg, np.ndarray):
        return ("f8", msg.astype(np.float64).view(np.uint64).tobytes())
    if isinstance(msg, float):
        return ("f8", np.float64(msg).view(np.uint64).item())
    return msg


def _sequences(bag):
    out = {}
    with BagReader(bag) as r:
        types = {name: t.type_name for name, t in r.topics.items()}
        for m in r.messages():
            out.setdefault(m.topic, []).append(_plain(deserialize_message(bytes(m.data), msg_class(types[m.topic]))))
    return out


@pytest.fixture(scope="module")
def inprocess(tmp_path_factory):
    scenario = load("paper", [f"duration={DURATION}"])
    ip = tmp_path_factory.mktemp("inprocess") / "bag"
    with BagWriter(ip) as w:
        Engine(scenario, w).run()
    return scenario, _sequences(ip)


@pytest.mark.parametrize("deploy", ["aircraft", "processes", "single"])
def test_ros_graph_reproduces_inprocess_engine(tmp_path, inprocess, deploy):
    scenario, a = inprocess
    ros = tmp_path / "ros"
    res = run_ros(scenario, ros, deploy=deploy)
    b = _sequences(ros)
    ticks = int(round(DURATION * 1000))
    loop_topics = [t for t in a if t != "/diagnostics"]
    assert len(loop_topics) == 10
    for topic in loop_topics:
        assert len(a[topic]) == ticks, topic
        assert len(b[topic]) == ticks, f"{topic}: {len(b[topic])} messages through the graph, want one per tick"
        first = next((i for i, (x, y) in enumerate(zip(a[topic], b[topic])) if x != y), None)
        assert first is None, f"{topic}: ROS graph differs from the in-process engine at message {first}"
    # nothing lost between publishers and the bag
    rec = res["recorder"]
    assert rec["written"] == rec["received"]


@pytest.mark.parametrize("deploy", ["aircraft", "single"])
def test_hosted_recorder_records_the_same_bag(tmp_path, inprocess, deploy, monkeypatch):
    """QUADMANIP_RECORDER_HOST=controllers: the recorder runs in a node process (a thread of the
    controllers' container; in `single` of the only one), not its own. The bag is the same: every loop
    topic bit-identical to the in-process engine, nothing lost, and the run's configuration beside it."""
    scenario, a = inprocess
    monkeypatch.setenv("QUADMANIP_RECORDER_HOST", "controllers")
    ros = tmp_path / "ros"
    res = run_ros(scenario, ros, deploy=deploy)
    host = "impedance+dob+ftrls+reference" if deploy == "aircraft" else "plant+impedance+dob+ftrls+reference"
    assert res["recorder_host"] == host
    logs = sorted(p.name for p in (ros / "logs").glob("*.log"))
    assert logs == sorted(["plant.log", f"{host}+recorder.log"] if deploy == "aircraft" else [f"{host}+recorder.log"])
    assert (ros / "params.yaml").is_file() and (ros / "scenario.yaml").is_file()
    b = _sequences(ros)
    ticks = int(round(DURATION * 1000))
    for topic in (t for t in a if t != "/diagnostics"):
        assert len(b[topic]) == ticks, f"{topic}: {len(b[topic])} messages, want one per tick"
        first = next((i for i, (x, y) in enumerate(zip(a[topic], b[topic])) if x != y), None)
        assert first is None, f"{topic}: differs from the in-process engine at message {first}"
    rec = res["recorder"]
    assert rec["written"] == rec["received"] and not rec["failed"]
    assert not any(rec["dds_lost"].values())
