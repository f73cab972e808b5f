"""FTRLS node: measurement + DOb outputs -> contact-wrench estimate (eq:SPRLS_hd .. eq:SPRLS_thl).
A thin adapter around `quadmanip_estimation.estimator.ContactEstimator`.

Publishes every tick, stamped with the measurement it answers: `contact_wrench_estimate`
(geometry_msgs/WrenchStamped, frame `world`; reliable publisher, which best-effort subscribers match
too) and the full `estimation/environment` estimate.
"""
from __future__ import annotations

import sys

from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node

from quadmanip_estimation.estimator import ContactEstimator
from quadmanip_msgs.msg import DObOutput, EnvironmentEstimate, Measurement
from quadmanip_ros import convert, topics
from quadmanip_ros.parameters import DeclaredParams
from quadmanip_ros.readiness import ReadinessAnnouncer
from quadmanip_ros.spin import Stopper, run_nodes
from quadmanip_ros.stamps import stamp_ns
from quadmanip_ros.tickbuffer import TickJoin


class FTRLSNode(Node):
    def __init__(self, stopper: Stopper, name: str = "ftrls", namespace: str = topics.NAMESPACE, **kw):
        super().__init__(name, namespace=namespace, **kw)
        self.decl = DeclaredParams(self, ["robot", "control", "estimation"], runtime=(
            "estimation.forgetting_gain", "estimation.min_forgetting_factor"), extra={"graph_recorder": False})
        self.est = ContactEstimator(self.decl.params)
        qos = topics.reliable()
        self.pub_w = self.create_publisher(WrenchStamped, topics.CONTACT_WRENCH_ESTIMATE.name, qos)
        self.pub_e = self.create_publisher(EnvironmentEstimate, topics.ENVIRONMENT_ESTIMATE.name, qos)
        self.join = TickJoin(["meas", "dob"])
        self.create_subscription(Measurement, topics.MEASUREMENT.name, lambda m: self._put("meas", m), qos)
        self.create_subscription(DObOutput, topics.DOB_OUTPUT.name, lambda d: self._put("dob", d), qos)
        self._m_w, self._m_e = WrenchStamped(), EnvironmentEstimate()
        rec = 1 if self.decl.value("graph_recorder") else 0
        self.ready = ReadinessAnnouncer(self, [(self.pub_e, 1 + rec), (self.pub_w, rec)])

    def _put(self, name, msg) -> None:
        self.join.put(name, msg.tick, msg)
        for _k, got in self.join.ready():
            self._compute(got["meas"], got["dob"])

    def _compute(self, m: Measurement, d: DObOutput) -> None:
        e = self.est
        F = e.step(m.q, d.tau, d.tau_dis_hat)
        ns = stamp_ns(m.header.stamp)
        self.pub_w.publish(convert.wrench(self._m_w, ns, F))
        self.pub_e.publish(convert.environment(self._m_e, m.tick, ns, F, e.stiffness, e.damping, e.wind,
                                               e.forgetting_factor, e.residual_norm, e.skipped,
                                               0 if e.accepted else 1))
        new = self.decl.take_pending()
        if new is not None:  # between cycles
            e.ftrls.eta_min = new.estimation.min_forgetting_factor
            e.ftrls.gamma_g = new.estimation.forgetting_gain


def main(args=None) -> int:
    return run_nodes([lambda s: FTRLSNode(s)], args=args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
