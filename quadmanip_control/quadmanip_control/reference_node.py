"""Reference generator node: the scenario's end-effector trajectory (helix + quintic orientation) as
`reference` messages, one per tick, published one tick ahead so that it is off the critical path.
An external reference (`reference_external`, e.g. a teleoperation console) is validated
(`ReferenceValidator`: finite, inside the workspace box, bounded rates); once one is accepted it
replaces the generated trajectory; a rejected one is counted and the last good pose is held.
"""
from __future__ import annotations

import sys

import numpy as np
from rclpy.node import Node

from quadmanip_control._node_common import load_scenario_file
from quadmanip_control.reference import ReferenceValidator, reference_from_scenario
from quadmanip_model.kinematics import Kinematics
from quadmanip_msgs.msg import Measurement, TaskReference
from quadmanip_ros import convert, topics
from quadmanip_ros.parameters import DeclaredParams
from quadmanip_ros.readiness import ReadinessAnnouncer
from quadmanip_ros.spin import Stopper, run_nodes


class ReferenceNode(Node):
    def __init__(self, stopper: Stopper, name: str = "reference", namespace: str = topics.NAMESPACE, **kw):
        super().__init__(name, namespace=namespace, **kw)
        self.decl = DeclaredParams(self, ["robot", "sensors"], extra={
            "scenario_file": "", "duration": 30.0, "graph_recorder": False, "workspace_min": [-5.0, -5.0, 0.05], "workspace_max": [5.0, 5.0, 5.0],
            "max_rate": [1.0, 1.0, 1.0, 2.0, 2.0, 2.0], "max_accel": [5.0, 5.0, 5.0, 20.0, 20.0, 20.0]})
        v = self.decl.value
        self.scenario = load_scenario_file(v("scenario_file"))
        self.kin = Kinematics(self.decl.params.robot)
        self.dt = 1.0 / self.decl.params.sensors.rate
        self.dt_ns = int(round(1e9 * self.dt))
        self.n_ticks = int(round(float(v("duration")) / self.dt))
        self.gen = None
        self.validator = ReferenceValidator(v("workspace_min"), v("workspace_max"), v("max_rate"), v("max_accel"),
                                            dt=self.dt)
        self.external = False
        qos = topics.reliable()
        self.pub = self.create_publisher(TaskReference, topics.REFERENCE.name, qos)
        self.create_subscription(Measurement, topics.MEASUREMENT.name, self._on_meas, qos)
        self.create_subscription(TaskReference, topics.REFERENCE_EXTERNAL.name, self._on_external, topics.reliable(10))
        self._msg = TaskReference()
        self._ext = None
        rec = 1 if v("graph_recorder") else 0
        self.ready = ReadinessAnnouncer(self, [(self.pub, 1 + rec)])

    def _publish(self, k: int) -> None:
        if self.external:
            chi, dchi, ddchi = self._ext
        else:
            chi, dchi, ddchi = self.gen.sample(k * self.dt)
        self.pub.publish(convert.reference(self._msg, k, k * self.dt_ns, chi, dchi, ddchi))

    def _on_meas(self, m: Measurement) -> None:
        if m.tick == 0 or self.gen is None:
            self.gen = reference_from_scenario(self.kin.end_effector(m.q), self.scenario)
            self._publish(m.tick)
        if m.tick + 1 < self.n_ticks:   # one message per tick of the run, none beyond its end
            self._publish(m.tick + 1)

    def _on_external(self, r: TaskReference) -> None:
        chi, dchi, ddchi, ok = self.validator.step(r.chi, r.dchi, r.ddchi)
        if ok or self.external:
            self._ext = (chi.copy(), dchi.copy(), ddchi.copy())
            self.external = True
        if not ok:
            self.get_logger().warning(f"external reference rejected ({self.validator.last_reason}); "
                                      f"{self.validator.rejected} so far")


def main(args=None) -> int:
    return run_nodes([lambda s: ReferenceNode(s)], args=args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
