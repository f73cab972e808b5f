"""Watchdogs and the failsafe chain on real node processes (docs/integration.md, "Failsafe chain"):
lockstep watchdogs run on wall time but latch, so a dead producer costs one timeout and the node then
computes at once on what still arrives; an input that comes back re-arms it. Timeouts are validated
at start-up and at run time. Each test runs on the session's leased domain (localhost discovery) and
ends every process it starts."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from quadmanip_model.input_map import hover_input
from quadmanip_model.params import Params

pytestmark = pytest.mark.ros


def _container(processes, *nodes_and_params):
    nodes = [a for a in nodes_and_params if ":=" not in a]
    params = [x for a in nodes_and_params if ":=" in a for x in ("-p", a)]
    return processes.python("-m", "quadmanip_bringup.container", *nodes, "--", "--ros-args", *params)


class Fake:
    """A test node: publishers/subscribers by topic, a spin helper, diagnostics by node name."""

    def __init__(self, ctx, name="fake"):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from quadmanip_ros import topics
        self.topics = topics
        self.node = Node(name, namespace=topics.NAMESPACE, context=ctx)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.diag: list = []
        self.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS.name, self.diag.append, topics.reliable(100))

    def pub(self, cls, topic):
        return self.node.create_publisher(cls, topic.name, self.topics.reliable())

    def sub(self, cls, topic, sink):
        return self.node.create_subscription(cls, topic.name, sink.append, self.topics.reliable())

    def spin_until(self, cond, timeout, proc=None):
        end = time.monotonic() + timeout
        while not cond() and time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.005)
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"process exited ({proc.returncode}):\n{proc.stdout.read()}")
        return cond()

    def wait_matched(self, pubs, subs_per_pub, proc, timeout=60):
        ok = self.spin_until(lambda: all(p.get_subscription_count() >= n for p, n in zip(pubs, subs_per_pub)),
                             timeout, proc)
        assert ok, "the node under test did not subscribe"
        self.spin_until(lambda: False, 0.5, proc)      # let the reverse direction match too

    def last_diag(self, name):
        for arr in reversed(self.diag):
            for st in arr.status:
                if st.name.endswith(name):
                    return st.level, st.message, {kv.key: kv.value for kv in st.values}
        return None

    def close(self):
        self.node.destroy_node()


def _level(b) -> int:
    return b if isinstance(b, int) else int.from_bytes(bytes(b), "little")


def test_dob_lockstep_watchdog_latches_position_hold_and_rearms(rclpy_context, processes):
    from quadmanip_msgs.msg import ActuatorCommand, JointAccelCommand, Measurement
    from quadmanip_ros import convert, topics

    timeout = 1.0                   # the default: no spurious trip on a loaded machine
    proc = _container(processes, "dob", "clock:=lockstep", f"lockstep_timeout:={timeout}")
    f = Fake(rclpy_context)
    try:
        pm, pa = f.pub(Measurement, topics.MEASUREMENT), f.pub(JointAccelCommand, topics.JOINT_ACCEL_CMD)
        cmds: list = []
        f.sub(ActuatorCommand, topics.ACTUATOR_CMD, cmds)
        f.wait_matched([pm, pa], [1, 1], proc)
        q = np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0])
        m, a = Measurement(), JointAccelCommand()
        t_tick = {}

        def tick(k, with_acc):
            pm.publish(convert.measurement(m, k, k * 1_000_000, q))
            if with_acc:
                pa.publish(convert.joint_accel(a, k, k * 1_000_000, np.zeros(6), np.zeros(6), 0.0, 0))
            t0 = time.monotonic()
            assert f.spin_until(lambda: len(cmds) > k, 10.0, proc), f"no command for tick {k}"
            t_tick[k] = time.monotonic() - t0

        for k in range(100):
            tick(k, True)
        assert all(c.status == 0 for c in cmds)
        for k in range(100, 300):                   # the impedance node is gone
            tick(k, False)
        assert t_tick[100] >= timeout * 0.9, "the first tick without a command waits for the timeout"
        latched = [t_tick[k] for k in range(101, 300)]
        assert sum(latched) < 0.5 * timeout * len(latched) / 10, "latched: no wait per tick"
        assert all(c.status & 2 for c in cmds[100:300]), "failsafe position hold flagged"
        assert f.spin_until(lambda: (d := f.last_diag("dob")) is not None and d[2].get("accel_cmd.stale") == "True",
                            3.0, proc)
        level, msg, vals = f.last_diag("dob")
        assert _level(level) == 2 and "position hold" in msg and vals["accel_cmd.trips"] == "1"
        for k in range(300, 350):                   # it is back: re-armed
            tick(k, True)
        # tick 300 is released on its measurement at once (still latched), its command arriving just
        # after it re-arms the watchdog. DDS orders messages per topic, not across topics: under load
        # measurement 301 may be taken before command 300, so tick 301 may still be released latched;
        # command 300 is taken in that same wake-up, so from tick 302 on the DOb waits for the command again
        assert all(c.status == 0 for c in cmds[302:350]), [(c.tick, c.status) for c in cmds[295:350] if c.status]
        tick(350, False)                            # and waited for again: a second trip
        assert t_tick[350] >= timeout * 0.9
        assert [c.tick for c in cmds] == list(range(351))
        for c in cmds:
            assert np.all(np.isfinite(c.u))
        u = np.array([c.u for c in cmds[100:300]])
        assert np.abs(u[:, :4] - hover_input(Params.load())[:4]).max() < 0.5, "holding a level hover"
        print(f"\nfirst tick without a command waited {t_tick[100]:.2f} s, then "
              f"{1e3 * np.mean(latched):.2f} ms per tick under position hold")
    finally:
        f.close()


def test_dob_realtime_position_hold_on_each_measurement_then_rearm(rclpy_context, processes):
    from quadmanip_msgs.msg import ActuatorCommand, JointAccelCommand, Measurement
    from quadmanip_ros import convert, topics

    proc = _container(processes, "dob", "clock:=realtime", "accel_cmd_timeout:=0.2", "measurement_timeout:=0.2")
    f = Fake(rclpy_context)
    try:
        pm, pa = f.pub(Measurement, topics.MEASUREMENT), f.pub(JointAccelCommand, topics.JOINT_ACCEL_CMD)
        cmds: list = []
        f.sub(ActuatorCommand, topics.ACTUATOR_CMD, cmds)
        f.wait_matched([pm, pa], [1, 1], proc)
        q = np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0])
        m, a = Measurement(), JointAccelCommand()

        def tick(k, with_acc):
            pm.publish(convert.measurement(m, k, k * 1_000_000, q))
            if with_acc:
                pa.publish(convert.joint_accel(a, k, k * 1_000_000, np.zeros(6), np.zeros(6), 0.0, 0))
            f.spin_until(lambda: False, 0.002, proc)

        for k in range(100):
            tick(k, True)
        n_healthy = len(cmds)
        for k in range(100, 500):                   # no acceleration command any more
            tick(k, False)
        for k in range(500, 600):
            tick(k, True)
        f.spin_until(lambda: False, 0.3, proc)
        by_tick = {c.tick: c for c in cmds}
        assert n_healthy >= 95 and all(by_tick[k].status == 0 for k in range(100) if k in by_tick)
        hold = [k for k in range(100, 500) if k in by_tick]
        assert len(hold) > 150, "the position hold is computed on each measurement"
        assert all(by_tick[k].status & 2 for k in hold)
        assert min(hold) > 100, "not before the command is older than accel_cmd_timeout"
        back = [by_tick[k].status for k in range(520, 600) if k in by_tick]
        assert len(back) > 60 and all(s == 0 for s in back), "re-armed when the commands are back"
        assert len(by_tick) == len(cmds), "one command per tick at most"
        assert all(np.all(np.isfinite(c.u)) for c in cmds)
    finally:
        f.close()


def test_impedance_lockstep_estimate_stale_continues_with_a_zero_wrench(rclpy_context, processes):
    from quadmanip_msgs.msg import JointAccelCommand, Measurement, TaskReference
    from quadmanip_ros import convert, topics
    from quadmanip_model.kinematics import Kinematics

    timeout = 1.0                   # the default: no spurious trip on a loaded machine
    proc = _container(processes, "impedance", "clock:=lockstep", f"lockstep_timeout:={timeout}")
    f = Fake(rclpy_context)
    try:
        pm, pr = f.pub(Measurement, topics.MEASUREMENT), f.pub(TaskReference, topics.REFERENCE)
        out: list = []
        f.sub(JointAccelCommand, topics.JOINT_ACCEL_CMD, out)
        f.wait_matched([pm, pr], [1, 1], proc)
        q = np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0])
        chi = Kinematics(Params.load().robot).end_effector(q)
        m, r = Measurement(), TaskReference()
        t0 = time.monotonic()
        for k in range(200):                        # no estimator at all: tick 1 waits for estimate 0
            pr.publish(convert.reference(r, k, k * 1_000_000, chi, np.zeros(6), np.zeros(6)))
            pm.publish(convert.measurement(m, k, k * 1_000_000, q))
            assert f.spin_until(lambda: len(out) > k, 10.0, proc), f"no command for tick {k}"
        wall = time.monotonic() - t0
        assert out[0].status & 8 == 0, "tick 0 needs no estimate"
        assert all(o.status & 8 for o in out[1:]), "every later tick flagged: estimate stale"
        assert wall < timeout + 3.0, f"one timeout, not one per tick ({wall:.1f} s)"
        assert all(np.all(np.isfinite(o.ddzeta_des)) for o in out)
        assert f.spin_until(lambda: (d := f.last_diag("impedance")) is not None and d[2].get("estimate.stale") == "True",
                            3.0, proc)
        level, msg, _ = f.last_diag("impedance")
        assert _level(level) == 1 and "zero contact wrench" in msg
    finally:
        f.close()


def test_plant_lockstep_command_failsafe_holds_then_hovers_and_fails_at_the_end(rclpy_context, processes):
    from quadmanip_msgs.msg import ActuatorCommand, GroundTruth, Measurement
    from quadmanip_ros import convert, topics

    answer_until, timeout = 150, 1.0
    proc = _container(processes, "plant", "clock:=lockstep", "duration:=0.6", f"command_timeout:={timeout}",
                      "command_hold:=0.05", "wait_for_subscribers:=1")
    f = Fake(rclpy_context)
    try:
        pc = f.pub(ActuatorCommand, topics.ACTUATOR_CMD)
        truth: list = []
        f.sub(GroundTruth, topics.GROUND_TRUTH, truth)
        u0 = hover_input(Params.load())
        u_last = u0 + np.array([0.01, -0.01, 0.01, -0.01, 0.0, 0.0])
        cmd = ActuatorCommand()

        def on_meas(msg):
            if msg.tick < answer_until:
                pc.publish(convert.actuator(cmd, msg.tick, msg.tick * 1_000_000, u0 if msg.tick < answer_until - 1
                                            else u_last, 0))
        f.node.create_subscription(Measurement, topics.MEASUREMENT.name, on_meas, topics.reliable())
        assert f.spin_until(lambda: proc.poll() is not None, 60.0)
        f.spin_until(lambda: False, 0.3)
        log = proc.stdout.read()
        assert proc.returncode == 3, log
        assert f"FAULT: no actuator command for tick {answer_until}" in log, log
        assert "PLANT_FAULT command failsafe tripped 1 time(s): 50 ticks held" in log, log
        assert "SCENARIO_COMPLETE" in log
        ticks = [t.tick for t in truth]
        assert ticks == list(range(600)), "the scenario runs to its end under the failsafe"
        ua = np.array([t.u_applied for t in truth])      # the command held at t_k (tick k applies u_{k-1})
        assert np.allclose(ua[answer_until + 1:answer_until + 51], u_last)
        hover = ua[answer_until + 51:]
        assert np.allclose(hover, hover[0]) and not np.allclose(hover[0], u_last)
        assert np.allclose(hover[0][:4], u0[:4], atol=0.2), "the nominal hover input"
    finally:
        f.close()


def test_timeouts_and_workspace_are_validated_at_start(ros_domain):
    env = ros_domain.env()

    def run(node, *params):
        args = [x for p in params for x in ("-p", p)]
        return subprocess.run([sys.executable, "-m", "quadmanip_bringup.container", node, "--", "--ros-args", *args],
                              env=env, capture_output=True, text=True, timeout=120)

    r = run("impedance", "lockstep_timeout:=-1.0")
    assert r.returncode == 2 and "lockstep_timeout" in r.stderr and "-1.0" in r.stderr and "> 0" in r.stderr, r.stderr
    r = run("dob", "accel_cmd_timeout:=.nan")
    assert r.returncode == 2 and "accel_cmd_timeout" in r.stderr and "nan" in r.stderr, r.stderr
    r = run("impedance", "workspace_min:=[0.0, 0.0, 2.0]", "workspace_max:=[1.0, 1.0, 1.0]")
    assert r.returncode == 2 and "workspace_min" in r.stderr and "workspace_max" in r.stderr, r.stderr
    r = run("plant", "command_hold:=-0.1")
    assert r.returncode == 2 and "command_hold" in r.stderr and ">= 0" in r.stderr, r.stderr
    r = run("dob", "control.dob.hold_damping:=[15.0, 15.0, 25.0, 100.0, 100.0, 0.0]")
    assert r.returncode == 2 and "control.dob.hold_damping" in r.stderr, r.stderr
    assert not any("Traceback" in x for x in (r.stderr,))


def test_timeouts_are_validated_at_run_time(rclpy_context, processes):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    proc = _container(processes, "ftrls", "clock:=lockstep")
    f = Fake(rclpy_context)
    try:
        cli = f.node.create_client(SetParameters, "/quadmanip/ftrls/set_parameters")
        assert f.spin_until(lambda: cli.service_is_ready(), 60.0, proc)

        def set_double(name, value):
            req = SetParameters.Request(parameters=[Parameter(name=name, value=ParameterValue(
                type=ParameterType.PARAMETER_DOUBLE, double_value=value))])
            fut = cli.call_async(req)
            assert f.spin_until(fut.done, 10.0, proc)
            return fut.result().results[0]

        bad = set_double("dob_timeout", 0.0)
        assert not bad.successful and "dob_timeout" in bad.reason and "0.0" in bad.reason and "> 0" in bad.reason
        bad = set_double("lockstep_timeout", float("inf"))
        assert not bad.successful and "lockstep_timeout" in bad.reason and "inf" in bad.reason
        assert set_double("lockstep_timeout", 2.5).successful
    finally:
        f.close()
