"""DOb controller node: measurement + joint acceleration command -> actuator command u (eq:tau,
eq:sigmad, eq:K_sig, eq:ufinal), plus the DOb outputs tau and tau_dis_hat for the estimator.
A thin adapter around `quadmanip_control.controller.DObStage`.

The command answering measurement k carries tick k and the measurement's stamp. Lockstep: computed
when the measurement and the acceleration command of tick k have both arrived; an input the tick has
waited for longer than `lockstep_timeout` [s, wall] trips and latches (ticks are then computed at
once without it, until it comes back). Realtime: computed on each acceleration command with the
measurement of the same tick (else the newest one younger than `measurement_timeout`).

Failsafes (docs/integration.md, "Failsafe chain"), carried out by the stage: measurement stale ->
the last command is held (status HOLD | MEASUREMENT_STALE, diagnostics ERROR); acceleration command
stale -> position hold at the pose latched at the trip (PD `control.dob.hold_stiffness`,
`control.dob.hold_damping`; status FAILSAFE_HOLD, diagnostics ERROR), computed on each measurement.
The impedance node's status bits (damped inverse, estimate / measurement / reference stale) are
carried into the ActuatorCommand and DObOutput status.
"""
from __future__ import annotations

import sys
import time

import numpy as np
from rclpy.node import Node

from quadmanip_control.controller import _EXTRA_DEFAULTS, Controller
from quadmanip_model.kinematics import SIGMA_IDX, ZETA_IDX
from quadmanip_model.supervision import STATUS_PROPAGATED
from quadmanip_msgs.msg import ActuatorCommand, DObOutput, JointAccelCommand, Measurement
from quadmanip_ros import convert, topics
from quadmanip_ros import diagnostics as diag
from quadmanip_ros.parameters import DeclaredParams, choice, positive
from quadmanip_ros.readiness import ReadinessAnnouncer
from quadmanip_ros.spin import Stopper, latest_only, run_nodes
from quadmanip_ros.stamps import stamp_ns
from quadmanip_ros.supervised import (ACCEL_MAX, LOCKSTEP_TIMEOUT, Q_MAX, REALTIME_TIMEOUT, LoopStats,
                                      SupervisedInputs, make_guard)

TIMEOUTS = {"measurement": "measurement_timeout", "accel_cmd": "accel_cmd_timeout"}
HOLD_KEYS = ("control.dob.hold_stiffness", "control.dob.hold_damping")


class DObNode(Node):
    def __init__(self, stopper: Stopper, name: str = "dob", namespace: str = topics.NAMESPACE, **kw):
        super().__init__(name, namespace=namespace, **kw)
        self.decl = DeclaredParams(self, ["robot", "control"], runtime=("lockstep_timeout", *TIMEOUTS.values()), extra={
            "clock": "lockstep", "graph_recorder": False, "skip_backlog": True, "lockstep_timeout": LOCKSTEP_TIMEOUT,
            **{k: REALTIME_TIMEOUT for k in TIMEOUTS.values()},
            **{k: list(_EXTRA_DEFAULTS[k]) for k in HOLD_KEYS}},
            checks=[choice("clock", ("lockstep", "realtime")), positive("lockstep_timeout"),
                    *(positive(k) for k in TIMEOUTS.values())])
        v = self.decl.value
        self.clock_mode = v("clock")
        self.ctrl = Controller(self.decl.params)   # eq:gi_gv and the hold gains are checked here
        self.stage = self.ctrl.dob
        self.dt_ns = int(round(1e9 * self.ctrl.cfg.dt))
        qos = topics.reliable()
        self.pub_u = self.create_publisher(ActuatorCommand, topics.ACTUATOR_CMD.name, qos)
        self.pub_dob = self.create_publisher(DObOutput, topics.DOB_OUTPUT.name, qos)
        guards = {"measurement": make_guard("measurement", {"q": Q_MAX}),
                  "accel_cmd": make_guard("accel_cmd", {"ddzeta_des": ACCEL_MAX})}
        self.inputs = SupervisedInputs(self, self.clock_mode, guards, float(v("lockstep_timeout")),
                                       {n: float(v(k)) for n, k in TIMEOUTS.items()},
                                       keep_by_tick=("measurement",), on_poll=self._poll)
        # realtime: compute on the newest measurement only, never work off a backlog (docs/integration.md)
        latest_only(self.create_subscription(Measurement, topics.MEASUREMENT.name, self._on_meas, qos),
                    self.clock_mode == "realtime" and bool(v("skip_backlog")))
        self.create_subscription(JointAccelCommand, topics.JOINT_ACCEL_CMD.name, self._on_acc, qos)
        self._m_u, self._m_dob = ActuatorCommand(), DObOutput()
        self._ddq_des = np.zeros(8)
        self._last_out = -1
        self.stats = LoopStats(self.ctrl.cfg.dt)
        self.counters = {"held_ticks": 0, "position_hold_ticks": 0, "catch_up_ticks": 0}
        self.diag = diag.DiagnosticsTask(self, self._diagnostics)
        rec = 1 if v("graph_recorder") else 0
        self.ready = ReadinessAnnouncer(self, [(self.pub_u, 1 + rec), (self.pub_dob, 1 + rec)])

    # ------------------------------------------------------------------ inputs
    def _on_meas(self, m: Measurement) -> None:
        now = self.inputs.accept("measurement", m, q=m.q)
        if now is None:
            return
        if self.inputs.lockstep:
            self._drain(now)
            return
        lat = self.inputs.latest
        lat.start(now)
        if lat.stale("accel_cmd", now):     # no acceleration command: position hold, paced by the measurement
            self._compute(m.tick, m, None)

    def _on_acc(self, a: JointAccelCommand) -> None:
        now = self.inputs.accept("accel_cmd", a, ddzeta_des=a.ddzeta_des)
        if now is None:
            return
        if self.inputs.lockstep:
            self._drain(now)
            return
        lat = self.inputs.latest
        self._compute(a.tick, lat.at("measurement", a.tick, now), a)

    def _drain(self, now: float) -> None:
        for k, got, _stale in self.inputs.join.ready(now):
            self._compute(k, got["measurement"], got["accel_cmd"])

    def _poll(self, now: float) -> None:
        if self.inputs.lockstep:                # realtime: the watchdogs are refreshed by SupervisedInputs
            self._drain(now)
        new = self.decl.take_pending()
        if new is not None:                     # between cycles
            v = self.decl.value
            self.inputs.set_timeouts(float(v("lockstep_timeout")), {n: float(v(k)) for n, k in TIMEOUTS.items()})

    # ------------------------------------------------------------------ one tick
    def _compute(self, k: int, m: Measurement | None, a: JointAccelCommand | None) -> None:
        st = self.stage
        if m is not None and (k == 0 or not st.primed):
            st.reset(m.q, self.ctrl.dynamics.gravity(m.q))
        if not st.primed or (not self.inputs.lockstep and k <= self._last_out):
            return                  # nothing measured yet / this tick was answered already (realtime)
        t0 = time.perf_counter()
        if m is not None:                  # ticks not computed since the last one: filters caught up
            self.counters["catch_up_ticks"] += st.catch_up_to(k, m.q)
        u, tau, tau_dis = st.step(m.q if m is not None else None, a.ddzeta_des if a is not None else None)
        status = st.status | ((a.status & STATUS_PROPAGATED) if a is not None else 0)
        ns = stamp_ns(m.header.stamp) if m is not None else k * self.dt_ns
        self.pub_u.publish(convert.actuator(self._m_u, k, ns, u, status))
        if m is not None:
            self._ddq_des[ZETA_IDX] = a.ddzeta_des if a is not None else st.ddzeta_hold
            self._ddq_des[SIGMA_IDX] = st.ddsigma_des
        self.pub_dob.publish(convert.dob_output(self._m_dob, k, ns, tau, tau_dis, self._ddq_des, st.sigma_r, status))
        self._last_out = k
        self.stats.record(t0)
        if m is None:
            self.counters["held_ticks"] += 1
        elif a is None:
            self.counters["position_hold_ticks"] += 1

    # ------------------------------------------------------------------ diagnostics
    def _diagnostics(self):
        st = self.stage
        extra = {"position_hold": st.holding, "faults": st.faults}
        if st.holding:
            extra["hold_pose"] = [round(float(x), 4) for x in st.zeta_hold]
        return self.inputs.report(self.clock_mode, self.stats, self.counters, {
            "measurement": (True, "measurement stale: holding the last command"),
            "accel_cmd": (True, "acceleration command stale: failsafe position hold")}, extra)


def main(args=None) -> int:
    return run_nodes([lambda s: DObNode(s)], args=args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
