"""DOb controller node: measurement + joint acceleration command -> actuator command u (eq:tau,
eq:sigmad, eq:K_sig, eq:ufinal), plus the DOb outputs tau and tau_dis_hat for the estimator.
A thin adapter around `quadmanip_control.controller.DObStage`.

The command answering measurement k carries tick k and the measurement's stamp. Lockstep: computed
when the measurement and the acceleration command of tick k have both arrived. Realtime: computed
on each acceleration command with the newest measurement of the same tick.
"""
from __future__ import annotations

import sys

from rclpy.node import Node

from quadmanip_control.controller import Controller
from quadmanip_msgs.msg import ActuatorCommand, DObOutput, JointAccelCommand, Measurement
from quadmanip_model.kinematics import SIGMA_IDX, ZETA_IDX
from quadmanip_ros import convert, topics
from quadmanip_ros.parameters import DeclaredParams
from quadmanip_ros.readiness import ReadinessAnnouncer
from quadmanip_ros.spin import Stopper, run_nodes
from quadmanip_ros.stamps import stamp_ns
from quadmanip_ros.tickbuffer import TickJoin

import numpy as np

STATUS_HOLD = 1


class DObNode(Node):
    def __init__(self, stopper: Stopper, name: str = "dob", namespace: str = topics.NAMESPACE, **kw):
        super().__init__(name, namespace=namespace, **kw)
        self.decl = DeclaredParams(self, ["robot", "control"], extra={"clock": "lockstep", "graph_recorder": False})
        self.ctrl = Controller(self.decl.params)   # eq:gi_gv is checked here: refuses to start
        self.stage = self.ctrl.dob
        qos = topics.reliable()
        self.pub_u = self.create_publisher(ActuatorCommand, topics.ACTUATOR_CMD.name, qos)
        self.pub_dob = self.create_publisher(DObOutput, topics.DOB_OUTPUT.name, qos)
        self.join = TickJoin(["meas", "acc"])
        self.create_subscription(Measurement, topics.MEASUREMENT.name, lambda m: self._put("meas", m), qos)
        self.create_subscription(JointAccelCommand, topics.JOINT_ACCEL_CMD.name, lambda a: self._put("acc", a), qos)
        self._m_u, self._m_dob = ActuatorCommand(), DObOutput()
        self._ddq_des = np.zeros(8)
        rec = 1 if self.decl.value("graph_recorder") else 0
        self.ready = ReadinessAnnouncer(self, [(self.pub_u, 1 + rec), (self.pub_dob, 1 + rec)])

    def _put(self, name, msg) -> None:
        self.join.put(name, msg.tick, msg)
        for _k, got in self.join.ready():
            self._compute(got["meas"], got["acc"])

    def _compute(self, m: Measurement, a: JointAccelCommand) -> None:
        k = m.tick
        st = self.stage
        if k == 0 or not st.primed:
            st.reset(m.q, self.ctrl.dynamics.gravity(m.q))
        faults = st.faults
        u, tau, tau_dis = st.step(m.q, a.ddzeta_des)
        status = STATUS_HOLD if st.faults != faults else 0
        ns = stamp_ns(m.header.stamp)
        self.pub_u.publish(convert.actuator(self._m_u, k, ns, u, status))
        self._ddq_des[ZETA_IDX] = a.ddzeta_des
        self._ddq_des[SIGMA_IDX] = st.ddsigma_des
        self.pub_dob.publish(convert.dob_output(self._m_dob, k, ns, tau, tau_dis, self._ddq_des, st.sigma_r, status))


def main(args=None) -> int:
    return run_nodes([lambda s: DObNode(s)], args=args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
