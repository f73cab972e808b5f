"""Impedance controller node: measurement + reference + contact-wrench estimate -> joint acceleration
command (eq:xe_des, eq:qdd_des). A thin adapter around `quadmanip_control.controller.ImpedanceStage`.

Lockstep (parameter `clock: lockstep`): tick k is computed once the measurement of tick k, the
reference of tick k and the estimate of tick k-1 have all arrived (architecture guide, section 2).
Realtime: computed on each measurement with the newest reference and estimate; an estimate older
than `estimate_timeout` [s] is replaced by a zero wrench and flagged (status bit 8, degraded).
"""
from __future__ import annotations

import sys

import numpy as np
from rclpy.node import Node

from quadmanip_control.controller import Controller
from quadmanip_msgs.msg import EnvironmentEstimate, JointAccelCommand, Measurement, TaskReference
from quadmanip_ros import convert, topics
from quadmanip_ros.parameters import DeclaredParams
from quadmanip_ros.readiness import ReadinessAnnouncer
from quadmanip_ros.spin import Stopper, run_nodes
from quadmanip_ros.stamps import stamp_ns
from quadmanip_ros.tickbuffer import TickJoin

STATUS_DAMPED = 4
STATUS_ESTIMATE_STALE = 8


class ImpedanceNode(Node):
    def __init__(self, stopper: Stopper, name: str = "impedance", namespace: str = topics.NAMESPACE, **kw):
        super().__init__(name, namespace=namespace, **kw)
        self.decl = DeclaredParams(self, ["robot", "control"], runtime=(
            "control.impedance.stiffness", "control.impedance.damping"),
            extra={"clock": "lockstep", "estimate_timeout": 0.05, "graph_recorder": False})
        self.clock_mode = self.decl.value("clock")
        self.ctrl = Controller(self.decl.params)
        self.stage = self.ctrl.impedance
        self.dt_ns = int(round(1e9 * self.ctrl.cfg.dt))
        self.estimate_timeout_ticks = int(round(self.decl.value("estimate_timeout") / self.ctrl.cfg.dt))
        qos = topics.reliable()
        self.pub = self.create_publisher(JointAccelCommand, topics.JOINT_ACCEL_CMD.name, qos)
        self.join = TickJoin(["meas", "ref", "est"], offsets={"est": -1})
        self.create_subscription(Measurement, topics.MEASUREMENT.name, self._on_meas, qos)
        self.create_subscription(TaskReference, topics.REFERENCE.name, self._on_ref, qos)
        self.create_subscription(EnvironmentEstimate, topics.ENVIRONMENT_ESTIMATE.name, self._on_est, qos)
        self._out = JointAccelCommand()
        self._latest_ref = None
        self._latest_est = None
        self.counters = {"ticks": 0, "estimate_stale": 0}
        rec = 1 if self.decl.value("graph_recorder") else 0
        self.ready = ReadinessAnnouncer(self, [(self.pub, 1 + rec)])

    def _on_meas(self, m: Measurement) -> None:
        if self.clock_mode == "lockstep":
            self.join.put("meas", m.tick, m)
            self._drain()
        else:
            self._compute(m, self._latest_ref, self._latest_est)

    def _on_ref(self, r: TaskReference) -> None:
        if self.clock_mode == "lockstep":
            self.join.put("ref", r.tick, r)
            self._drain()
        else:
            self._latest_ref = r

    def _on_est(self, e: EnvironmentEstimate) -> None:
        if self.clock_mode == "lockstep":
            self.join.put("est", e.tick, e)
            self._drain()
        else:
            self._latest_est = e

    def _drain(self) -> None:
        for _k, got in self.join.ready():
            self._compute(got["meas"], got["ref"], got["est"])

    def _compute(self, m: Measurement, r: TaskReference | None, e: EnvironmentEstimate | None) -> None:
        k = m.tick
        if k == 0 or not self.stage.primed:
            self.stage.reset(m.q)
        status = 0
        F = None
        if e is not None:
            if self.clock_mode == "realtime" and k - e.tick > self.estimate_timeout_ticks:
                status |= STATUS_ESTIMATE_STALE
                self.counters["estimate_stale"] += 1
            else:
                F = e.contact_wrench
        ref = (r.chi, r.dchi, r.ddchi) if r is not None else (np.full(6, np.nan),) * 3
        sing_before = self.stage.singular_count
        dd = self.stage.step(m.q, ref, F)
        if self.stage.singular_count != sing_before:
            status |= STATUS_DAMPED
        self.pub.publish(convert.joint_accel(self._out, k, stamp_ns(m.header.stamp),
                                             dd, self.stage.ddchi_des, 0.0, status))
        self.counters["ticks"] += 1
        new = self.decl.take_pending()
        if new is not None:  # between cycles: the gains that may change at run time
            self.stage.law.S[:] = new.control.impedance.stiffness
            self.stage.law.D[:] = new.control.impedance.damping


def main(args=None) -> int:
    return run_nodes([lambda s: ImpedanceNode(s)], args=args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
