"""Plant node in lockstep: one measurement per tick, never a tick without a command, and a missing
command becomes a reported fault (exit code 3) within the timeout instead of a hang (policy
``command_failsafe: end``; the default ``hold`` policy is tested in tests/test_watchdog_nodes.py)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from typing import Iterator

import numpy as np
import pytest

from quadmanip_bringup.isolation import acquire_domain
from quadmanip_model.input_map import hover_input
from quadmanip_model.params import Params

pytestmark = pytest.mark.ros


def _start_plant(env, *ros_args):
    return subprocess.Popen([sys.executable, "-m", "quadmanip_sim.plant_node", "--ros-args", *ros_args],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def _kill(p):
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
    p.wait(timeout=10)


@contextmanager
def _fake_controller(*plant_args: str) -> Iterator[tuple]:
    """A plant process with ``plant_args`` on a leased domain and, in this process, a node that can
    answer it: yields (plant process, node, executor, actuator command publisher, hover input);
    everything is cleaned up after."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from quadmanip_msgs.msg import ActuatorCommand
    from quadmanip_ros import topics

    lease = acquire_domain()
    plant = _start_plant(lease.env(), *plant_args)
    try:
        with lease.applied():
            ctx = Context()
            rclpy.init(context=ctx)
            try:
                node = Node("fake_controller", namespace=topics.NAMESPACE, context=ctx)
                ex = SingleThreadedExecutor(context=ctx)
                ex.add_node(node)
                pub = node.create_publisher(ActuatorCommand, topics.ACTUATOR_CMD.name, topics.reliable())
                yield plant, node, ex, pub, hover_input(Params.load())
                node.destroy_node()
            finally:
                ctx.try_shutdown()
    finally:
        _kill(plant)
        lease.release()


def _spin_until_exit(plant, ex) -> str:
    deadline = time.monotonic() + 60.0   # failure bound only
    while plant.poll() is None and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    for _ in range(20):                 # drain what is still in flight
        ex.spin_once(timeout_sec=0.01)
    return plant.stdout.read()


def test_lockstep_one_measurement_per_command_then_timeout_fault():
    from quadmanip_msgs.msg import ActuatorCommand, Measurement
    from quadmanip_ros import convert, topics

    answer_until = 150          # answer ticks 0..149, then go silent
    timeout_s = 1.0
    with _fake_controller("-p", "duration:=0.5", "-p", f"command_timeout:={timeout_s}",
                          "-p", "wait_for_subscribers:=1", "-p", "command_failsafe:=end") as (plant, node, ex, pub, u):
        ticks, silent_since = [], [None]
        cmd = ActuatorCommand()

        def on_meas(m: Measurement):
            ticks.append(m.tick)
            if m.tick < answer_until:
                pub.publish(convert.actuator(cmd, m.tick, m.tick * 1_000_000, u, 0))
            elif silent_since[0] is None:
                silent_since[0] = time.monotonic()

        node.create_subscription(Measurement, topics.MEASUREMENT.name, on_meas, topics.reliable())
        out = _spin_until_exit(plant, ex)
        exited_at = time.monotonic()
        assert plant.returncode == 3, f"plant exit code {plant.returncode}, log:\n{out}"
        assert ticks == list(range(answer_until + 1)), "one measurement per tick, none without a command"
        assert "FAULT: no actuator command for tick 150" in out, out
        assert silent_since[0] is not None and exited_at - silent_since[0] < timeout_s + 5.0


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_clock_topic_only_in_lockstep(clock):
    """The plant publishes sim time on /clock in lockstep, where the graph runs on it, and not in
    realtime, where every node runs on the system clock (the stamps carry t_k either way)."""
    from rosgraph_msgs.msg import Clock

    from quadmanip_msgs.msg import ActuatorCommand, Measurement
    from quadmanip_ros import convert, topics

    with _fake_controller("-p", f"clock:={clock}", "-p", "duration:=0.3",
                          "-p", "wait_for_subscribers:=1") as (plant, node, ex, pub, u):
        stamps, clocks, publishers, last = [], [], [], [None]
        cmd = ActuatorCommand()

        def on_meas(m: Measurement):
            stamps.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec - m.tick * 1_000_000)
            last[0] = (m.header.stamp.sec, m.header.stamp.nanosec)
            publishers.append(node.count_publishers("/clock"))
            pub.publish(convert.actuator(cmd, m.tick, m.tick * 1_000_000, u, 0))

        node.create_subscription(Measurement, topics.MEASUREMENT.name, on_meas, topics.reliable())
        node.create_subscription(Clock, "/clock", lambda c: clocks.append(c), topics.reliable())
        out = _spin_until_exit(plant, ex)
        assert plant.returncode is not None, out
        assert len(stamps) >= 100, out                   # the run flew and measured
        assert set(stamps) == {0}                        # stamp = t_k = k dt in both modes
        if clock == "lockstep":                          # one /clock per tick, the last one = the last tick
            assert clocks and (clocks[-1].clock.sec, clocks[-1].clock.nanosec) == last[0]
            assert set(publishers) == {1}
        else:
            assert clocks == [] and set(publishers) == {0}
