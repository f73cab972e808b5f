"""Fuzz every node (issue #10): each node runs in its own process on the session's leased domain
(localhost discovery); the test drives it in lockstep, one tick at a time, and publishes to each of
its inputs valid messages (random, plausible) mixed with hostile ones (fixed seed):

- ``nonfinite``: a NaN, +Inf or -Inf in one element, the tick of the valid message that follows;
- ``magnitude``: 1e300, -1e300 or 10x the documented bound in one element;
- ``workspace``: a reference position outside the impedance node's workspace box;
- ``out_of_order``: a valid payload with a repeated or older tick;
- ``tick_jump``: a valid payload with a tick far ahead (last + 1e5 .. 1e9, 2**63, 2**64 - 1 = "-1");
- external references at the reference node also: out of the workspace, too fast, too hard, a jump;
- now and then the valid message of an input is withheld, so that its lockstep watchdog must trip
  (``lockstep_timeout`` 0.3 s here) and the node go on without it (no deadlock).

Asserted: the process stays alive and exits cleanly on SIGINT (no exception), every output is
finite, the node answers every tick it can, and the rejection counters in its ``/diagnostics``
equal, per input and reason, the number of hostile messages sent.
"""
from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest

from quadmanip_model.input_map import hover_input
from quadmanip_model.kinematics import Kinematics
from quadmanip_model.params import Params

pytestmark = pytest.mark.ros

SEED = 20261213
TIMEOUT = 0.3            # lockstep_timeout (and the plant's command_timeout) of the node under test [s]
P_ARRAY, P_TICK = 0.3, 0.15
NAN_LIKE = (math.nan, math.inf, -math.inf)
REASONS = ("nonfinite", "magnitude", "workspace", "out_of_order", "tick_jump")


class Input:
    """One input of the node under test: how to build its message from arrays."""

    def __init__(self, diag, cls, topic, fields, bound, fill, valid, offset=0, box=None, withhold=()):
        self.diag, self.cls, self.topic, self.fields, self.bound = diag, cls, topic, fields, bound
        self.fill, self.valid, self.offset, self.box, self.withhold = fill, valid, offset, box, set(withhold)
        self.sent = 0
        self.expected = {r: 0 for r in REASONS}
        self.last_valid: int | None = None
        self.pub = None


class Driver:
    def __init__(self, ctx, rng):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from quadmanip_ros import topics
        self.topics = topics
        self.rng = rng
        self.node = Node("fuzzer", namespace=topics.NAMESPACE, context=ctx)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.diag: list = []
        self.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS.name, self.diag.append, topics.reliable(100))

    def spin_until(self, cond, timeout, proc):
        end = time.monotonic() + timeout
        while not cond() and time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.002)
            if proc.poll() is not None:
                raise AssertionError(f"the node process died (exit {proc.returncode}):\n{proc.stdout.read()}")
        return cond()

    def collect(self, cls, topic, depth=1000):
        sink: list = []
        self.node.create_subscription(cls, topic.name, sink.append, self.topics.reliable(depth))
        return sink

    def connect(self, inputs, proc):
        for i in inputs:
            i.pub = self.node.create_publisher(i.cls, i.topic.name, self.topics.reliable())
        assert self.spin_until(lambda: all(i.pub.get_subscription_count() >= 1 for i in inputs), 60.0, proc), \
            "the node did not subscribe"
        self.spin_until(lambda: False, 0.7, proc)   # the node's publishers match us too

    def _publish(self, inp, tick, arrays):
        inp.pub.publish(inp.fill(inp.cls(), int(tick), arrays))
        inp.sent += 1

    def hostile_array(self, inp, tick):
        arrays = {k: np.array(v, dtype=float) for k, v in inp.valid(tick).items()}
        kinds = ["nonfinite", "magnitude"] + (["workspace"] if inp.box is not None else [])
        kind = kinds[self.rng.integers(len(kinds))]
        if kind == "workspace":
            lo, hi = inp.box
            a = arrays["chi"]
            j = int(self.rng.integers(3))
            a[j] = (lo[j] - 0.5 - self.rng.random()) if self.rng.random() < 0.5 else (hi[j] + 0.5 + self.rng.random())
        else:
            key = inp.fields[int(self.rng.integers(len(inp.fields)))]
            a = arrays[key]
            j = int(self.rng.integers(a.size))
            if kind == "nonfinite":
                a[j] = NAN_LIKE[self.rng.integers(3)]
            else:
                a[j] = (1e300, -1e300, 10.0 * inp.bound[key])[self.rng.integers(3)]
        inp.expected[kind] += 1
        self._publish(inp, tick, arrays)

    def hostile_tick(self, inp):
        if inp.last_valid is None:
            return
        if self.rng.random() < 0.5:
            kind, tick = "out_of_order", max(0, inp.last_valid - int(self.rng.integers(0, 5)))
        else:
            kind = "tick_jump"
            tick = (inp.last_valid + 100_001 + int(self.rng.integers(0, 10**9)), 2**63, 2**64 - 1)[self.rng.integers(3)]
        inp.expected[kind] += 1
        self._publish(inp, tick, inp.valid(max(0, inp.last_valid)))

    def send_tick(self, inputs, k):
        """Tick k to every input: maybe a hostile array message, the valid one (unless withheld),
        maybe a hostile tick message."""
        for inp in inputs:
            t = k + inp.offset
            if t < 0:
                continue
            if self.rng.random() < P_ARRAY:
                self.hostile_array(inp, t)
            if k not in inp.withhold:
                self._publish(inp, t, inp.valid(t))
                inp.last_valid = t
            if self.rng.random() < P_TICK:
                self.hostile_tick(inp)

    def diagnostics(self, node_name):
        for arr in reversed(self.diag):
            for st in arr.status:
                if st.name == f"quadmanip/{node_name}":
                    return {kv.key: kv.value for kv in st.values}
        return None

    def check_counters(self, node_name, inputs, proc):
        def done():
            d = self.diagnostics(node_name)
            return d is not None and all(d.get(f"{i.diag}.received") == str(i.sent) for i in inputs)
        assert self.spin_until(done, 5.0, proc), (
            f"diagnostics never reported every message received: sent "
            f"{ {i.diag: i.sent for i in inputs} }, last {self.diagnostics(node_name)}")
        d = self.diagnostics(node_name)
        got = {i.diag: {r: int(d[f"{i.diag}.rejected.{r}"]) for r in REASONS} for i in inputs}
        want = {i.diag: i.expected for i in inputs}
        assert got == want
        return d

    def close(self):
        self.node.destroy_node()


def _finite_msg(msg, fields):
    return all(np.all(np.isfinite(np.asarray(getattr(msg, f), dtype=float))) for f in fields)


def _stop(proc):
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=15)
    except Exception:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    log = proc.stdout.read()
    assert proc.returncode == 0, f"exit {proc.returncode}:\n{log}"
    assert "Traceback" not in log, log
    return log


def _container(processes, node, *params):
    args = [x for p in params for x in ("-p", p)]
    return processes.python("-m", "quadmanip_bringup.container", node, "--", "--ros-args", *args)


# ------------------------------------------------------------------ valid random messages
P = Params.load()
KIN = Kinematics(P.robot)
Q0 = np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0])
CHI0 = KIN.end_effector(Q0)
U0 = hover_input(P)


def _stamp(msg, tick):
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod((tick % 10**9) * 1_000_000, 10**9)
    msg.header.frame_id = "world"
    msg.tick = tick
    return msg


def fill_meas(m, tick, a):
    _stamp(m, tick)
    m.q = a["q"]
    return m


def fill_ref(m, tick, a):
    _stamp(m, tick)
    m.chi, m.dchi, m.ddchi = a["chi"], a["dchi"], a["ddchi"]
    return m


def fill_est(m, tick, a):
    _stamp(m, tick)
    m.contact_wrench = a["contact_wrench"]
    return m


def fill_acc(m, tick, a):
    _stamp(m, tick)
    m.ddzeta_des = a["ddzeta_des"]
    return m


def fill_dob(m, tick, a):
    _stamp(m, tick)
    m.tau, m.tau_dis_hat = a["tau"], a["tau_dis_hat"]
    return m


def fill_cmd(m, tick, a):
    _stamp(m, tick)
    m.u = a["u"]
    return m


def _valid(rng):
    g = np.zeros(8)
    g[2] = P.robot.weight
    return {
        "meas": lambda t: {"q": Q0 + rng.normal(1e-3, 5e-3, 8)},
        "ref": lambda t: {"chi": CHI0 + rng.normal(0, 1e-3, 6), "dchi": rng.normal(0, 1e-2, 6),
                          "ddchi": rng.normal(0, 1e-2, 6)},
        "est": lambda t: {"contact_wrench": rng.normal(0, 0.1, 6)},
        "acc": lambda t: {"ddzeta_des": rng.normal(0, 0.2, 6)},
        "dob": lambda t: {"tau": g + rng.normal(0, 0.05, 8), "tau_dis_hat": g + rng.normal(0, 0.05, 8)},
        "cmd": lambda t: {"u": U0 + np.r_[rng.normal(0, 0.02, 4), rng.normal(0, 1e-3, 2)]},
    }


def _withhold(rng, n_ticks, count):
    return set(int(x) for x in rng.choice(np.arange(50, n_ticks - 50), size=count, replace=False))


def _drive(drv, inputs, n_ticks, proc, answered, allow_missing=()):
    """Lockstep: send tick k, wait for its answer (``answered(k)``); a withheld tick waits for the
    node's watchdog. Returns the ticks without an answer."""
    missing = []
    for k in range(n_ticks):
        drv.send_tick(inputs, k)
        wait = 1.0 if k in allow_missing else 10.0
        if not drv.spin_until(lambda: answered(k), wait, proc):
            missing.append(k)
    return missing


# ------------------------------------------------------------------ the nodes
def test_fuzz_impedance(rclpy_context, processes):
    from quadmanip_msgs.msg import EnvironmentEstimate, JointAccelCommand, Measurement, TaskReference
    from quadmanip_ros import topics
    from quadmanip_control.impedance_node import WORKSPACE_MAX, WORKSPACE_MIN
    rng = np.random.default_rng(SEED)
    n = 2000
    v = _valid(rng)
    proc = _container(processes, "impedance", "clock:=lockstep", f"lockstep_timeout:={TIMEOUT}")
    drv = Driver(rclpy_context, rng)
    try:
        out = drv.collect(JointAccelCommand, topics.JOINT_ACCEL_CMD)
        inputs = [
            Input("measurement", Measurement, topics.MEASUREMENT, ["q"], {"q": 1e3}, fill_meas, v["meas"],
                  withhold=_withhold(rng, n, 3)),
            Input("reference", TaskReference, topics.REFERENCE, ["chi", "dchi", "ddchi"],
                  {"chi": 1e3, "dchi": 1e2, "ddchi": 1e4}, fill_ref, v["ref"], box=(WORKSPACE_MIN, WORKSPACE_MAX),
                  withhold=_withhold(rng, n, 3)),
            Input("estimate", EnvironmentEstimate, topics.ENVIRONMENT_ESTIMATE, ["contact_wrench"],
                  {"contact_wrench": 1e4}, fill_est, v["est"], offset=-1, withhold=_withhold(rng, n, 3)),
        ]
        drv.connect(inputs, proc)
        t0 = time.monotonic()
        missing = _drive(drv, inputs, n, proc, lambda k: len(out) > k)
        assert missing == [], f"no command for ticks {missing}"
        assert [o.tick for o in out] == list(range(n)), "exactly one command per tick"
        assert all(_finite_msg(o, ("ddzeta_des", "ddchi_des", "jacobian_sigma_min")) for o in out)
        assert any(o.status & 16 for o in out) and any(o.status & 32 for o in out) and any(o.status & 8 for o in out)
        d = drv.check_counters("impedance", inputs, proc)
        print(f"\nimpedance: {n} ticks in {time.monotonic() - t0:.1f} s, sent "
              f"{ {i.diag: i.sent for i in inputs} }, rejected { {i.diag: i.expected for i in inputs} }, "
              f"trips {d['measurement.trips']}/{d['reference.trips']}/{d['estimate.trips']}")
    finally:
        drv.close()
    _stop(proc)


def test_fuzz_dob(rclpy_context, processes):
    from quadmanip_msgs.msg import ActuatorCommand, DObOutput, JointAccelCommand, Measurement
    from quadmanip_ros import topics
    rng = np.random.default_rng(SEED + 1)
    n = 2000
    v = _valid(rng)
    proc = _container(processes, "dob", "clock:=lockstep", f"lockstep_timeout:={TIMEOUT}")
    drv = Driver(rclpy_context, rng)
    try:
        cmds = drv.collect(ActuatorCommand, topics.ACTUATOR_CMD)
        dobs = drv.collect(DObOutput, topics.DOB_OUTPUT)
        inputs = [
            Input("measurement", Measurement, topics.MEASUREMENT, ["q"], {"q": 1e3}, fill_meas, v["meas"],
                  withhold=_withhold(rng, n, 3)),
            Input("accel_cmd", JointAccelCommand, topics.JOINT_ACCEL_CMD, ["ddzeta_des"], {"ddzeta_des": 1e5},
                  fill_acc, v["acc"], withhold=_withhold(rng, n, 3)),
        ]
        drv.connect(inputs, proc)
        t0 = time.monotonic()
        missing = _drive(drv, inputs, n, proc, lambda k: len(cmds) > k and len(dobs) > k)
        assert missing == [], f"no command for ticks {missing}"
        assert [c.tick for c in cmds] == list(range(n)) and [o.tick for o in dobs] == list(range(n))
        assert all(_finite_msg(c, ("u",)) for c in cmds)
        assert all(_finite_msg(o, ("tau", "tau_dis_hat", "ddq_des", "sigma_ref")) for o in dobs)
        assert any(c.status & 2 for c in cmds) and any(c.status & 16 for c in cmds)
        d = drv.check_counters("dob", inputs, proc)
        print(f"\ndob: {n} ticks in {time.monotonic() - t0:.1f} s, rejected "
              f"{ {i.diag: i.expected for i in inputs} }, trips {d['measurement.trips']}/{d['accel_cmd.trips']}")
    finally:
        drv.close()
    _stop(proc)


def test_fuzz_ftrls(rclpy_context, processes):
    from geometry_msgs.msg import WrenchStamped
    from quadmanip_msgs.msg import DObOutput, EnvironmentEstimate, Measurement
    from quadmanip_ros import topics
    rng = np.random.default_rng(SEED + 2)
    n = 2300                                    # past the 2 s warm-up: the FTRLS updates too
    v = _valid(rng)
    proc = _container(processes, "ftrls", "clock:=lockstep", f"lockstep_timeout:={TIMEOUT}")
    drv = Driver(rclpy_context, rng)
    try:
        env = drv.collect(EnvironmentEstimate, topics.ENVIRONMENT_ESTIMATE)
        wr = drv.collect(WrenchStamped, topics.CONTACT_WRENCH_ESTIMATE)
        held = {"measurement": _withhold(rng, n, 3), "dob_output": _withhold(rng, n, 3)}
        inputs = [
            Input("measurement", Measurement, topics.MEASUREMENT, ["q"], {"q": 1e3}, fill_meas, v["meas"],
                  withhold=held["measurement"]),
            Input("dob_output", DObOutput, topics.DOB_OUTPUT, ["tau", "tau_dis_hat"],
                  {"tau": 1e4, "tau_dis_hat": 1e4}, fill_dob, v["dob"], withhold=held["dob_output"]),
        ]
        drv.connect(inputs, proc)
        gone = held["measurement"] | held["dob_output"]
        near = gone | {k + 1 for k in gone}     # the tick after a withheld one may be released latched
        t0 = time.monotonic()
        got = set()
        missing = _drive(drv, inputs, n, proc, lambda k: (got.update(e.tick for e in env[len(got):]) or k in got),
                         allow_missing=near)
        # a tick whose inputs were all sent has its estimate (a machine stalled for longer than the
        # watchdog may cost a tick or two more: at most 2 allowed)
        assert len(set(missing) - near) <= 2, f"no estimate for ticks {sorted(set(missing) - near)}"
        assert gone <= set(missing), "a tick without an input has no estimate"
        ticks = [e.tick for e in env]
        assert ticks == sorted(set(ticks)), "at most one estimate per tick, in order"
        assert all(_finite_msg(e, ("contact_wrench", "stiffness", "damping", "wind", "forgetting_factor",
                                   "residual_norm")) for e in env)
        assert all(np.isfinite([w.wrench.force.x, w.wrench.force.y, w.wrench.force.z, w.wrench.torque.x,
                                w.wrench.torque.y, w.wrench.torque.z]).all() for w in wr)
        d = drv.check_counters("ftrls", inputs, proc)
        assert float(d["forgetting_factor"]) > 0 and math.isfinite(float(d["residual_norm"]))
        print(f"\nftrls: {n} ticks in {time.monotonic() - t0:.1f} s, {len(env)} estimates, rejected "
              f"{ {i.diag: i.expected for i in inputs} }, skipped ticks {d['skipped_ticks']}")
    finally:
        drv.close()
    _stop(proc)


def test_fuzz_reference(rclpy_context, processes):
    from quadmanip_msgs.msg import Measurement, TaskReference
    from quadmanip_ros import topics
    rng = np.random.default_rng(SEED + 3)
    n = 2000
    v = _valid(rng)
    proc = _container(processes, "reference", f"duration:={n / 1000 + 1}")
    drv = Driver(rclpy_context, rng)
    try:
        refs = drv.collect(TaskReference, topics.REFERENCE)
        meas = Input("measurement", Measurement, topics.MEASUREMENT, ["q"], {"q": 1e3}, fill_meas, v["meas"])
        ext = Input("reference_external", TaskReference, topics.REFERENCE_EXTERNAL, ["chi", "dchi", "ddchi"],
                    {"chi": 1e3, "dchi": 1e2, "ddchi": 1e4}, fill_ref, v["ref"])
        drv.connect([meas, ext], proc)
        ext_expected = {"nonfinite": 0, "magnitude": 0, "workspace": 0, "rate": 0, "accel": 0, "jump": 0}
        seen = set()

        def answered(k):
            seen.update(r.tick for r in refs[len(seen):])
            return (k + 1) in seen

        t0 = time.monotonic()
        for k in range(n):
            drv.send_tick([meas], k)
            if k >= 100 and rng.random() < 0.2:         # the console: valid, then hostile ones now and then
                a = v["ref"](k)
                a["dchi"][:] = 0.0
                a["ddchi"][:] = 0.0
                kind = ("valid", "nonfinite", "magnitude", "workspace", "rate", "accel", "jump")[
                    rng.integers(7) if k > 100 else 0]
                if kind == "nonfinite":
                    a["chi"][rng.integers(6)] = NAN_LIKE[rng.integers(3)]
                elif kind == "magnitude":
                    a["ddchi"][rng.integers(6)] = 1e300
                elif kind == "workspace":
                    a["chi"][2] = 6.0 + rng.random()
                elif kind == "rate":
                    a["dchi"][0] = 1.5 + rng.random()
                elif kind == "accel":
                    a["ddchi"][1] = 6.0 + rng.random()
                elif kind == "jump":
                    a["chi"][0] += 0.5 + rng.random()
                if kind != "valid":
                    ext_expected[kind] += 1
                ext.pub.publish(fill_ref(TaskReference(), 0, a))
                ext.sent += 1
            assert drv.spin_until(lambda: answered(k), 10.0, proc), f"no reference after measurement {k}"
        ticks = [r.tick for r in refs]
        assert ticks == list(range(n + 1)), "one reference per accepted measurement, one tick ahead"
        assert all(_finite_msg(r, ("chi", "dchi", "ddchi")) for r in refs)
        def done():   # both inputs counted: the console's messages come on their own topic and may lag
            d = drv.diagnostics("reference")
            return (d is not None and d.get("measurement.received") == str(meas.sent)
                    and d.get("reference_external.received") == str(ext.sent))
        assert drv.spin_until(done, 5.0, proc), (
            f"diagnostics never reported every message received: sent measurement {meas.sent}, "
            f"reference_external {ext.sent}; last {drv.diagnostics('reference')}")
        d = drv.diagnostics("reference")
        assert {r: int(d[f"measurement.rejected.{r}"]) for r in REASONS} == meas.expected
        assert {r: int(d[f"reference_external.rejected.{r}"]) for r in ext_expected} == ext_expected
        assert d["reference_external.received"] == str(ext.sent)
        print(f"\nreference: {n} ticks in {time.monotonic() - t0:.1f} s, rejected measurement {meas.expected}, "
              f"external {ext_expected} of {ext.sent}")
    finally:
        drv.close()
    _stop(proc)


def test_fuzz_plant(rclpy_context, processes):
    from quadmanip_msgs.msg import ActuatorCommand, GroundTruth, Measurement
    from quadmanip_ros import topics
    rng = np.random.default_rng(SEED + 4)
    n = 2000
    v = _valid(rng)
    proc = _container(processes, "plant", "clock:=lockstep", f"duration:={n / 1000}", f"command_timeout:={TIMEOUT}",
                      "wait_for_subscribers:=1", "exit_on_complete:=false")
    drv = Driver(rclpy_context, rng)
    try:
        cmd = Input("command", ActuatorCommand, topics.ACTUATOR_CMD, ["u"], {"u": 1e3}, fill_cmd, v["cmd"],
                    withhold=_withhold(rng, n, 2))
        truth = drv.collect(GroundTruth, topics.GROUND_TRUTH)
        meas: list = []

        def on_meas(m):
            meas.append(m)
            drv.send_tick([cmd], m.tick)                # the fuzzing controller answers every measurement
        drv.node.create_subscription(Measurement, topics.MEASUREMENT.name, on_meas, topics.reliable())
        cmd.pub = drv.node.create_publisher(ActuatorCommand, topics.ACTUATOR_CMD.name, topics.reliable())
        t0 = time.monotonic()
        assert drv.spin_until(lambda: len(truth) >= n, 120.0, proc), f"the plant stopped at {len(truth)} ticks"
        drv.spin_until(lambda: False, 0.2, proc)
        assert [m.tick for m in meas] == list(range(n)) and [t.tick for t in truth] == list(range(n))
        assert all(_finite_msg(m, ("q",)) for m in meas)
        assert all(_finite_msg(t, ("q", "dq", "ddq", "chi_e", "dchi_e", "contact_wrench", "wind_force",
                                   "u_applied")) for t in truth)
        d = drv.check_counters("plant", [cmd], proc)
        # every withheld command trips the failsafe (a loaded machine may add a stall of its own)
        assert int(d["failsafe.trips"]) >= len(cmd.withhold), d
        print(f"\nplant: {n} ticks in {time.monotonic() - t0:.1f} s, {cmd.sent} commands, rejected "
              f"{cmd.expected}, failsafe trips {d['failsafe.trips']}, late {d['late_commands']}")
    finally:
        drv.close()
    log = _stop(proc)
    assert "PLANT_FAULT command failsafe" in log
