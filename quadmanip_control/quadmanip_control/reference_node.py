"""Reference generator node: the scenario's end-effector trajectory (helix + quintic orientation) as
`reference` messages, one per tick, published one tick ahead so that it is off the critical path.
An external reference (`reference_external`, e.g. a teleoperation console) is validated
(`ReferenceValidator`: finite, inside the workspace box, bounded rates); once one is accepted it
replaces the generated trajectory; a rejected one is counted and the last good pose is held.

Input hygiene (docs/interfaces.md): the measurement goes through an `InputGuard` (finite, |q| bound,
increasing ticks); a rejected one is dropped, so no reference is published for the tick after it
(the impedance node's reference watchdog then holds the last good pose). The external reference goes
through an `InputGuard` (finite, bounds; no tick ordering: a console may not count ticks) and then
the `ReferenceValidator`; rejections are counted per reason (workspace, rate, accel, jump).
"""
from __future__ import annotations

import sys
import time

import numpy as np
from rclpy.node import Node

from quadmanip_control._node_common import load_scenario_file
from quadmanip_control.reference import ReferenceValidator, reference_from_scenario
from quadmanip_model.kinematics import Kinematics
from quadmanip_msgs.msg import Measurement, TaskReference
from quadmanip_ros import convert, topics
from quadmanip_ros import diagnostics as diag
from quadmanip_ros.parameters import DeclaredParams, box, choice
from quadmanip_ros.readiness import ReadinessAnnouncer
from quadmanip_ros.spin import Stopper, latest_only, run_nodes
from quadmanip_ros.supervised import CHI_MAX, DCHI_MAX, DDCHI_MAX, Q_MAX, LoopStats, make_guard

#: ReferenceValidator reasons -> diagnostics keys
VALIDATOR_REASONS = {"outside workspace": "workspace", "rate too high": "rate", "acceleration too high": "accel",
                     "jump": "jump", "not finite": "nonfinite", "shape": "shape"}


class ReferenceNode(Node):
    def __init__(self, stopper: Stopper, name: str = "reference", namespace: str = topics.NAMESPACE, **kw):
        super().__init__(name, namespace=namespace, **kw)
        self.decl = DeclaredParams(self, ["robot", "sensors"], extra={
            "scenario_file": "", "duration": 30.0, "graph_recorder": False, "clock": "lockstep", "skip_backlog": True, "workspace_min": [-5.0, -5.0, 0.05], "workspace_max": [5.0, 5.0, 5.0],
            "max_rate": [1.0, 1.0, 1.0, 2.0, 2.0, 2.0], "max_accel": [5.0, 5.0, 5.0, 20.0, 20.0, 20.0]},
            checks=[box("workspace_min", "workspace_max"), choice("clock", ("lockstep", "realtime"))])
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
        # realtime: compute on the newest measurement only, never work off a backlog (docs/integration.md)
        latest_only(self.create_subscription(Measurement, topics.MEASUREMENT.name, self._on_meas, qos),
                    v("clock") == "realtime" and bool(v("skip_backlog")))
        self.create_subscription(TaskReference, topics.REFERENCE_EXTERNAL.name, self._on_external, topics.reliable(10))
        self._msg = TaskReference()
        self._ext = None
        self.guard_meas = make_guard("measurement", {"q": Q_MAX})
        self.guard_ext = make_guard("reference_external", {"chi": CHI_MAX, "dchi": DCHI_MAX, "ddchi": DDCHI_MAX})
        self.ext_rejected = {r: 0 for r in sorted(set(VALIDATOR_REASONS.values()))}
        self.stats = LoopStats(self.dt)
        self._period = diag.PeriodDeltas()
        self.diag = diag.DiagnosticsTask(self, self._diagnostics)
        rec = 1 if v("graph_recorder") else 0
        self.ready = ReadinessAnnouncer(self, [(self.pub, 1 + rec)])

    def _publish(self, k: int) -> None:
        if self.external:
            chi, dchi, ddchi = self._ext
        else:
            chi, dchi, ddchi = self.gen.sample(k * self.dt)
        self.pub.publish(convert.reference(self._msg, k, k * self.dt_ns, chi, dchi, ddchi))

    def _on_meas(self, m: Measurement) -> None:
        if self.guard_meas.check(m.tick, q=m.q) is not None:
            self.get_logger().warning(f"measurement rejected ({self.guard_meas.last_reason})", throttle_duration_sec=1.0)
            return
        t0 = time.perf_counter()
        if m.tick == 0 or self.gen is None:
            self.gen = reference_from_scenario(self.kin.end_effector(m.q), self.scenario)
            self._publish(m.tick)
        if m.tick + 1 < self.n_ticks:   # one message per tick of the run, none beyond its end
            self._publish(m.tick + 1)
        self.stats.record(t0)

    def _on_external(self, r: TaskReference) -> None:
        if self.guard_ext.check(None, chi=r.chi, dchi=r.dchi, ddchi=r.ddchi) is not None:
            self.get_logger().warning(f"external reference rejected ({self.guard_ext.last_reason})",
                                      throttle_duration_sec=1.0)
            return
        chi, dchi, ddchi, ok = self.validator.step(r.chi, r.dchi, r.ddchi)
        if ok or self.external:
            self._ext = (chi.copy(), dchi.copy(), ddchi.copy())
            self.external = True
        if not ok:
            key = VALIDATOR_REASONS.get(self.validator.last_reason, "other")
            self.ext_rejected[key] = self.ext_rejected.get(key, 0) + 1
            self.get_logger().warning(f"external reference rejected ({self.validator.last_reason}); "
                                      f"{self.validator.rejected} so far", throttle_duration_sec=1.0)

    def _diagnostics(self):
        p = self._period
        p.begin(time.monotonic())
        vals = {**self.stats.counters(), "external": self.external, **self.guard_meas.counters(),
                **self.guard_ext.counters(),
                **{f"reference_external.rejected.{k}": n for k, n in self.ext_rejected.items()
                   if k not in self.guard_ext.rejected}}
        vals["rate_hz"] = p.rate("ticks", self.stats.ticks)
        rej = p.delta("rejected", self.guard_meas.rejected_total + self.guard_ext.rejected_total + self.validator.rejected)
        warnings = [f"{int(rej)} input(s) rejected in the last period"] if rej else []
        level, msg = diag.level_of([], warnings)
        return level, msg, vals


def main(args=None) -> int:
    return run_nodes([lambda s: ReferenceNode(s)], args=args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
