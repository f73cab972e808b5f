"""The flight-computer nodes (impedance, DOb, FTRLS, reference in one container) against a fake plant
in the test: one measurement in -> exactly one actuator command out, stamped with the measurement's
stamp and tick; the contact-wrench estimate is one per tick and reaches a best-effort subscriber."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from quadmanip_model.input_map import hover_input
from quadmanip_model.params import Params

pytestmark = pytest.mark.ros
N_TICKS = 300


def test_one_command_per_measurement_and_best_effort_wrench(rclpy_context, ros_domain):
    from geometry_msgs.msg import WrenchStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from quadmanip_msgs.msg import ActuatorCommand, EnvironmentEstimate, Measurement
    from quadmanip_ros import convert, topics

    cont = subprocess.Popen([sys.executable, "-m", "quadmanip_bringup.container", "impedance", "dob", "ftrls",
                             "reference", "--", "--ros-args", "-p", "clock:=lockstep"],
                            env=ros_domain.env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        node = Node("fake_plant", namespace=topics.NAMESPACE, context=rclpy_context)
        ex = SingleThreadedExecutor(context=rclpy_context)
        ex.add_node(node)
        pub = node.create_publisher(Measurement, topics.MEASUREMENT.name, topics.reliable())
        cmds, wrench_be, env_est = [], [], []
        node.create_subscription(ActuatorCommand, topics.ACTUATOR_CMD.name, cmds.append, topics.reliable())
        node.create_subscription(WrenchStamped, topics.CONTACT_WRENCH_ESTIMATE.name, wrench_be.append,
                                 topics.best_effort(depth=1000))
        node.create_subscription(EnvironmentEstimate, topics.ENVIRONMENT_ESTIMATE.name, env_est.append,
                                 topics.reliable())
        # wait until the container's four nodes subscribe to the measurement
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() < 4 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
            assert cont.poll() is None, cont.stdout.read()
        assert pub.get_subscription_count() == 4
        for _ in range(20):  # settle discovery of the reverse direction
            ex.spin_once(timeout_sec=0.05)
        rng = np.random.default_rng(3)
        q0 = np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0])
        m = Measurement()
        for k in range(N_TICKS):
            q = q0 + rng.normal(1e-3, 5e-3, 8)
            pub.publish(convert.measurement(m, k, k * 1_000_000, q))
            # lockstep like the plant: the next measurement only after this tick's command
            end = time.monotonic() + 10
            while len(cmds) <= k and time.monotonic() < end:
                ex.spin_once(timeout_sec=0.01)
            assert len(cmds) == k + 1, f"no command for tick {k}"
        for _ in range(50):
            ex.spin_once(timeout_sec=0.01)
        assert [c.tick for c in cmds] == list(range(N_TICKS)), "exactly one command per measurement"
        for c in cmds:
            assert c.header.stamp.sec * 1_000_000_000 + c.header.stamp.nanosec == c.tick * 1_000_000
            assert np.all(np.isfinite(c.u))
        # the first command answers a level hover measurement: close to the hover input
        assert np.allclose(cmds[0].u[:4], hover_input(Params.load())[:4], atol=0.5)
        assert [e.tick for e in env_est] == list(range(N_TICKS))
        assert len(wrench_be) >= N_TICKS * 0.95, "best-effort subscriber must receive the wrench estimate"
        stamps = {w.header.stamp.nanosec + w.header.stamp.sec * 10**9 for w in wrench_be}
        assert stamps <= {k * 1_000_000 for k in range(N_TICKS)}
        assert all(w.header.frame_id == "world" for w in wrench_be)
        node.destroy_node()
    finally:
        if cont.poll() is None:
            os.killpg(cont.pid, signal.SIGINT)
            try:
                cont.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(cont.pid, signal.SIGKILL)
                cont.wait()
    assert cont.returncode == 0, "the container must shut down cleanly on SIGINT"
