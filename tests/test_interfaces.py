"""Every custom message type of quadmanip_msgs crosses a process boundary with all fields intact."""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from interface_types import as_plain, fill, message_types

HERE = Path(__file__).parent
pytestmark = pytest.mark.ros


def test_every_type_has_header_and_tick():
    names = [n for n, _ in message_types()]
    assert {"Measurement", "GroundTruth", "ActuatorCommand", "TaskReference", "JointAccelCommand",
            "DObOutput", "EnvironmentEstimate"} <= set(names)
    for name, cls in message_types():
        fields = cls.get_fields_and_field_types()
        assert fields.get("header") == "std_msgs/Header", name
        assert fields.get("tick") == "uint64", name


def test_roundtrip_across_processes(rclpy_context, processes, ros_domain):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    env_path = os.pathsep.join([str(HERE), processes.env.get("PYTHONPATH", "")])
    processes.env["PYTHONPATH"] = env_path
    echo = processes.python(str(HERE / "ros_echo.py"))
    assert echo.stdout.readline().strip() == "ready", "echo node did not start"

    node = Node("qm_roundtrip_test", context=rclpy_context)
    ex = SingleThreadedExecutor(context=rclpy_context)
    ex.add_node(node)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    rng = np.random.default_rng(7)
    sent, got, pubs, subs = {}, {}, {}, []
    for name, cls in message_types():
        sent[name] = fill(cls(), rng)
        pubs[name] = node.create_publisher(cls, f"/qm_rt/in/{name}", qos)
        subs.append(node.create_subscription(cls, f"/qm_rt/out/{name}",
                                             lambda m, n=name: got.setdefault(n, m), qos))
    deadline = time.monotonic() + 30.0  # failure bound only: discovery on a loaded machine
    while len(got) < len(sent) and time.monotonic() < deadline:
        for name, pub in pubs.items():
            if name not in got:
                pub.publish(sent[name])
        ex.spin_once(timeout_sec=0.05)
    node.destroy_node()
    missing = sorted(set(sent) - set(got))
    assert not missing, f"no echo for {missing} (domain {ros_domain.domain_id})"
    for name in sent:
        assert as_plain(got[name]) == as_plain(sent[name]), name
