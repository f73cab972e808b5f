"""Plant node: the simulated aircraft on the ROS graph (a thin adapter around `quadmanip_sim.plant.Plant`).

Publishes each tick k (stamped t_k = k dt): `/clock`, `sim/measurement` (noisy q_k), `sim/ground_truth`,
`sim/contact_wrench_true` (geometry_msgs/WrenchStamped, frame `world`); subscribes
`control/actuator_cmd`.

Clocks (parameter `clock`):
- `lockstep`: the plant owns time. It publishes tick k, waits for the command answering tick k (same
  `tick` field), applies it (zero-order hold) and integrates to k+1. Deterministic. If no command
  arrives within `command_timeout` [s] of wall time, the fault is logged and the run ends with exit
  code 3 (a lockstep run without a controller cannot go on; nothing hangs).
- `realtime`: a 1 kHz wall-clock loop; each tick applies the newest command received. Commands that
  answer an older tick than k-1 are counted late; ticks with no new command are counted missing; after
  `command_timeout` without any command the documented failsafe applies (docs/integration.md): the
  last command is held, then the nominal hover input.

Parameters: the `robot`, `environment`, `wind`, `sensors` sections of the parameter file, plus
`scenario_file`, `clock`, `duration`, `seed`, `command_timeout`, `wait_for_subscribers`, `start_timeout`.
"""
from __future__ import annotations

import sys
import time

import numpy as np
import yaml
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from quadmanip_msgs.msg import ActuatorCommand, GroundTruth, Measurement
from quadmanip_ros import convert
from quadmanip_ros import diagnostics as diag
from quadmanip_ros import topics
from quadmanip_ros.parameters import DeclaredParams
from quadmanip_ros.readiness import READY_QOS, READY_TOPIC
from std_msgs.msg import String
from quadmanip_ros.spin import Stopper, run_nodes
from quadmanip_sim.plant import Plant

EXIT_COMMAND_TIMEOUT = 3
EXIT_PLANT_FAULT = 4


class PlantNode(Node):
    def __init__(self, stopper: Stopper, name: str = "plant", namespace: str = topics.NAMESPACE, **kw):
        super().__init__(name, namespace=namespace, **kw)
        self._stopper = stopper
        self.decl = DeclaredParams(self, ["robot", "environment", "wind", "sensors"], extra={
            "scenario_file": "", "clock": "lockstep", "duration": 30.0, "seed": 1,
            "command_timeout": 2.0, "wait_for_subscribers": 1, "start_timeout": 60.0,
            "wait_for_graph": False, "graph_recorder": False, "graph_settle": 0.5,
            "exit_on_complete": True})
        v = self.decl.value
        self.clock_mode = v("clock")
        if self.clock_mode not in ("lockstep", "realtime"):
            raise ValueError(f"parameter 'clock' = {self.clock_mode!r}: must be 'lockstep' or 'realtime'")
        scenario = {}
        if v("scenario_file"):
            with open(v("scenario_file")) as f:
                scenario = (yaml.safe_load(f) or {}).get("plant") or {}
        params = self.decl.params
        self.plant = Plant(params, scenario, np.random.default_rng(int(v("seed"))))
        self.dt_ns = int(round(1e9 / params.sensors.rate))
        self.n_ticks = int(round(float(v("duration")) * params.sensors.rate))
        self.command_timeout = float(v("command_timeout"))
        qos = topics.reliable()
        self.pub_clock = self.create_publisher(Clock, topics.CLOCK.name, qos)
        self.pub_meas = self.create_publisher(Measurement, topics.MEASUREMENT.name, qos)
        self.pub_truth = self.create_publisher(GroundTruth, topics.GROUND_TRUTH.name, qos)
        self.pub_wrench = self.create_publisher(WrenchStamped, topics.CONTACT_WRENCH_TRUE.name, qos)
        self.pub_diag = self.create_publisher(diag.DiagnosticArray, topics.DIAGNOSTICS.name, topics.reliable(10))
        self.sub_cmd = self.create_subscription(ActuatorCommand, topics.ACTUATOR_CMD.name, self._on_command, qos)
        # preallocated messages (one publish per tick each)
        self._m_clock, self._m_meas, self._m_truth, self._m_wrench = Clock(), Measurement(), GroundTruth(), WrenchStamped()
        self.counters = {"ticks": 0, "commands": 0, "late_commands": 0, "missing_commands": 0,
                         "rejected_commands": 0, "command_timeouts": 0}
        self._started = False
        self._ready_since = None
        self._waiting_since = None
        self._u = np.zeros(6)
        self._latest_cmd_tick = -1
        self._start_wall = time.monotonic()
        self._wait_subs = int(v("wait_for_subscribers"))
        self._start_timeout = float(v("start_timeout"))
        self._ready_nodes: set = set()
        self.create_subscription(String, READY_TOPIC, lambda m: self._ready_nodes.add(m.data), READY_QOS)
        self._poll = self.create_timer(0.01, self._poll_timer)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)

    # ------------------------------------------------------------------ lockstep + realtime
    def _graph_ready(self) -> bool:
        """Lockstep start-up barrier. A message published before its reader is matched is lost (volatile
        QoS), which would stop the lockstep chain. So tick 0 waits until the measurement has its
        subscribers and the command its publisher, and (``wait_for_graph``) until every link of the
        loop is visible in the graph (with the recorder, one more reader each), then ``graph_settle``
        seconds more so that the other participants' matching completes too."""
        rec = 1 if self.decl.value("graph_recorder") else 0
        if not (self.pub_meas.get_subscription_count() >= self._wait_subs
                and self.sub_cmd.get_publisher_count() >= 1
                and self.pub_clock.get_subscription_count() >= rec
                and self.pub_truth.get_subscription_count() >= rec
                and self.pub_wrench.get_subscription_count() >= rec):
            self._ready_since = None
            return False
        if self.decl.value("wait_for_graph"):
            # every loop node has matched its readers (writer side), see quadmanip_ros.readiness
            if not {"impedance", "dob", "ftrls", "reference"} <= self._ready_nodes:
                self._ready_since = None
                return False
            extra = 1 if self.decl.value("graph_recorder") else 0
            ns = topics.NAMESPACE
            for t, subs in ((topics.REFERENCE, 1), (topics.JOINT_ACCEL_CMD, 1), (topics.ACTUATOR_CMD, 1),
                            (topics.DOB_OUTPUT, 1), (topics.ENVIRONMENT_ESTIMATE, 1),
                            (topics.CONTACT_WRENCH_ESTIMATE, 0)):
                name = t.full(ns)
                if self.count_publishers(name) < 1 or self.count_subscribers(name) < subs + extra:
                    self._ready_since = None
                    return False
            if extra and any(self.count_subscribers(t.full(ns)) < 1 for t in
                             (topics.CLOCK, topics.GROUND_TRUTH, topics.CONTACT_WRENCH_TRUE)):
                self._ready_since = None
                return False
        now = time.monotonic()
        if self._ready_since is None:
            self._ready_since = now
        return now - self._ready_since >= float(self.decl.value("graph_settle"))

    def _poll_timer(self) -> None:
        now = time.monotonic()
        if not self._started:
            if self._graph_ready():
                self._started = True
                self.get_logger().info(f"graph ready; starting {self.n_ticks} ticks ({self.clock_mode})")
                if self.clock_mode == "lockstep":
                    self._publish_tick()
                    self._waiting_since = now
                else:
                    self._rt_next = time.perf_counter()
                    self._poll.cancel()
                    self._poll = self.create_timer(0.001, self._realtime_tick)
            elif now - self._start_wall > self._start_timeout:
                self.get_logger().error("graph not ready within start_timeout: no controller subscribed")
                self._stopper.stop("start timeout", EXIT_COMMAND_TIMEOUT)
            return
        if self.clock_mode == "lockstep" and self._waiting_since is not None:
            if now - self._waiting_since > self.command_timeout:
                self.counters["command_timeouts"] += 1
                self.get_logger().error(
                    f"FAULT: no actuator command for tick {self.plant.tick} within {self.command_timeout} s; "
                    "ending the lockstep run")
                self._publish_diagnostics()
                self._stopper.stop("command timeout", EXIT_COMMAND_TIMEOUT)

    def _on_command(self, msg: ActuatorCommand) -> None:
        u = msg.u
        if not np.all(np.isfinite(u)):
            self.counters["rejected_commands"] += 1
            return
        if self.clock_mode == "lockstep":
            if not self._started or msg.tick != self.plant.tick:
                self.counters["late_commands"] += 1
                return
            self.counters["commands"] += 1
            self._advance(u)
            if self.plant.tick >= self.n_ticks:
                self._finish()
                return
            self._publish_tick()
            self._waiting_since = time.monotonic()
        else:
            if msg.tick <= self._latest_cmd_tick:
                self.counters["late_commands"] += 1
                return
            self._latest_cmd_tick = msg.tick
            self._u[:] = u
            self.counters["commands"] += 1

    def _realtime_tick(self) -> None:
        # Pacing by a 1 ms wall timer; the tick index follows wall time so that overruns show as
        # missing commands instead of a slower clock.
        k = self.plant.tick
        if self._latest_cmd_tick < k - 1:
            self.counters["missing_commands"] += 1
        self._advance(self._u)
        if self.plant.tick >= self.n_ticks:
            self._finish()
            return
        self._publish_tick()

    def _advance(self, u) -> None:
        try:
            self.plant.step(u)
        except (FloatingPointError, ValueError) as exc:
            self.get_logger().error(f"FAULT: plant: {exc}")
            self._stopper.stop("plant fault", EXIT_PLANT_FAULT)
            raise
        self.counters["ticks"] += 1
        if self.plant.tick % 500 == 0:   # progress for the runner (sim time), twice per sim second
            print(f"PROGRESS {self.plant.tick} {self.n_ticks}", flush=True)

    def _finish(self) -> None:
        self._waiting_since = None
        self.get_logger().info(f"scenario complete: {self.plant.tick} ticks; {self.counters}")
        self._publish_diagnostics()
        print("SCENARIO_COMPLETE", flush=True)
        # A runner that records keeps the plant alive (exit_on_complete false) until the recorder has
        # taken everything: a reliable writer that is destroyed drops what it has not yet delivered.
        if self.decl.value("exit_on_complete"):
            self._stopper.stop("scenario complete", 0)

    def _publish_tick(self) -> None:
        p = self.plant
        k = p.tick
        ns = k * self.dt_ns
        tr = p.truth()
        self.pub_clock.publish(convert.clock(self._m_clock, ns))
        self.pub_meas.publish(convert.measurement(self._m_meas, k, ns, p.measure()))
        self.pub_truth.publish(convert.ground_truth(self._m_truth, k, ns, tr))
        self.pub_wrench.publish(convert.wrench(self._m_wrench, ns, tr.F_e))

    def _publish_diagnostics(self) -> None:
        c = dict(self.counters)
        c["tick"] = self.plant.tick
        c["clip_counts"] = list(map(int, self.plant.clip_counts))
        level = diag.OK
        msg = "running"
        if c["command_timeouts"]:
            level, msg = diag.ERROR, "command timeout"
        elif c["missing_commands"] or c["late_commands"] or sum(c["clip_counts"]):
            level, msg = diag.WARN, "late/missing commands or actuator saturation"
        st = diag.status(f"{self.get_name()}: plant", level, msg, c)
        stamp = self._m_clock.clock
        self.pub_diag.publish(diag.array(stamp, [st]))


def main(args=None) -> int:
    return run_nodes([lambda stopper: PlantNode(stopper)], args=args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
