"""Impedance controller node: measurement + reference + contact-wrench estimate -> joint acceleration
command (eq:xe_des, eq:qdd_des). A thin adapter around `quadmanip_control.controller.ImpedanceStage`.

Every input goes through an `InputGuard` (finite, documented bounds, increasing ticks; the reference
also inside the workspace box `workspace_min`/`workspace_max`); a rejected message is counted and
dropped. Failsafes (docs/integration.md, "Failsafe chain"), decided by the watchdogs of
`quadmanip_model.supervision` and carried out by the stage:

- lockstep (parameter `clock: lockstep`): tick k is computed once the measurement of tick k, the
  reference of tick k and the estimate of tick k-1 have all arrived (architecture guide, section 2).
  An input the tick has waited for longer than `lockstep_timeout` [s, wall] trips and latches: from
  then on ticks are computed at once without it, until it arrives again.
- realtime: computed on each measurement with the newest reference and estimate; an input older than
  its `*_timeout` [s] counts as stale.
- measurement stale: the last command is held (status HOLD | MEASUREMENT_STALE, diagnostics ERROR);
  reference stale: the last good pose is held at rest (REFERENCE_STALE, WARN); estimate stale: a zero
  contact wrench is used (ESTIMATE_STALE, WARN).
"""
from __future__ import annotations

import sys
import time

from rclpy.node import Node

from quadmanip_control.controller import Controller
from quadmanip_model.supervision import STATUS_ESTIMATE_STALE, STATUS_REFERENCE_STALE
from quadmanip_msgs.msg import EnvironmentEstimate, JointAccelCommand, Measurement, TaskReference
from quadmanip_ros import convert, topics
from quadmanip_ros import diagnostics as diag
from quadmanip_ros.parameters import DeclaredParams, box, choice, positive
from quadmanip_ros.readiness import ReadinessAnnouncer
from quadmanip_ros.spin import Stopper, latest_only, run_nodes
from quadmanip_ros.stamps import stamp_ns
from quadmanip_ros.supervised import (CHI_MAX, DCHI_MAX, DDCHI_MAX, LOCKSTEP_TIMEOUT, Q_MAX, REALTIME_TIMEOUT,
                                      WRENCH_MAX, LoopStats, SupervisedInputs, make_guard)

TIMEOUTS = {"measurement": "measurement_timeout", "reference": "reference_timeout", "estimate": "estimate_timeout"}
WORKSPACE_MIN = [-5.0, -5.0, 0.05]
WORKSPACE_MAX = [5.0, 5.0, 5.0]


class ImpedanceNode(Node):
    def __init__(self, stopper: Stopper, name: str = "impedance", namespace: str = topics.NAMESPACE, **kw):
        super().__init__(name, namespace=namespace, **kw)
        runtime = ("control.impedance.stiffness", "control.impedance.damping", "lockstep_timeout",
                   "workspace_min", "workspace_max", *TIMEOUTS.values())
        self.decl = DeclaredParams(self, ["robot", "control"], runtime=runtime, extra={
            "clock": "lockstep", "graph_recorder": False, "skip_backlog": True, "lockstep_timeout": LOCKSTEP_TIMEOUT,
            **{k: REALTIME_TIMEOUT for k in TIMEOUTS.values()},
            "workspace_min": WORKSPACE_MIN, "workspace_max": WORKSPACE_MAX},
            checks=[choice("clock", ("lockstep", "realtime")), positive("lockstep_timeout"),
                    *(positive(k) for k in TIMEOUTS.values()), box("workspace_min", "workspace_max")])
        v = self.decl.value
        self.clock_mode = v("clock")
        self.ctrl = Controller(self.decl.params)
        self.stage = self.ctrl.impedance
        self.dt_ns = int(round(1e9 * self.ctrl.cfg.dt))
        qos = topics.reliable()
        self.pub = self.create_publisher(JointAccelCommand, topics.JOINT_ACCEL_CMD.name, qos)
        guards = {
            "measurement": make_guard("measurement", {"q": Q_MAX}),
            "reference": make_guard("reference", {"chi": CHI_MAX, "dchi": DCHI_MAX, "ddchi": DDCHI_MAX},
                                    {"chi": (v("workspace_min"), v("workspace_max"))}),
            "estimate": make_guard("estimate", {"contact_wrench": WRENCH_MAX}),
        }
        self.inputs = SupervisedInputs(self, self.clock_mode, guards, float(v("lockstep_timeout")),
                                       {n: float(v(k)) for n, k in TIMEOUTS.items()},
                                       offsets={"estimate": -1}, on_poll=self._poll)
        # realtime: compute on the newest measurement only, never work off a backlog (docs/integration.md)
        latest_only(self.create_subscription(Measurement, topics.MEASUREMENT.name, self._on_meas, qos),
                    self.clock_mode == "realtime" and bool(v("skip_backlog")))
        self.create_subscription(TaskReference, topics.REFERENCE.name, self._on_ref, qos)
        self.create_subscription(EnvironmentEstimate, topics.ENVIRONMENT_ESTIMATE.name, self._on_est, qos)
        self._out = JointAccelCommand()
        self.stats = LoopStats(self.ctrl.cfg.dt)
        self.counters = {"held_ticks": 0, "estimate_stale": 0, "reference_stale": 0, "catch_up_ticks": 0}
        self.diag = diag.DiagnosticsTask(self, self._diagnostics)
        rec = 1 if v("graph_recorder") else 0
        self.ready = ReadinessAnnouncer(self, [(self.pub, 1 + rec)])

    # ------------------------------------------------------------------ inputs
    def _on_meas(self, m: Measurement) -> None:
        now = self.inputs.accept("measurement", m, q=m.q)
        if now is None:
            return
        if self.inputs.lockstep:
            self._drain(now)
        else:
            lat = self.inputs.latest
            lat.start(now)
            est = lat.get("estimate", now)
            self._compute(m.tick, m, lat.get("reference", now), est, lat.tripped("estimate"))

    def _on_ref(self, r: TaskReference) -> None:
        now = self.inputs.accept("reference", r, chi=r.chi, dchi=r.dchi, ddchi=r.ddchi)
        if now is not None and self.inputs.lockstep:
            self._drain(now)

    def _on_est(self, e: EnvironmentEstimate) -> None:
        now = self.inputs.accept("estimate", e, contact_wrench=e.contact_wrench)
        if now is not None and self.inputs.lockstep:
            self._drain(now)

    def _drain(self, now: float) -> None:
        for k, got, stale in self.inputs.join.ready(now):
            self._compute(k, got["measurement"], got["reference"], got["estimate"], "estimate" in stale)

    def _poll(self, now: float) -> None:
        if self.inputs.lockstep:                     # realtime: the watchdogs are refreshed by SupervisedInputs
            self._drain(now)
        self._apply_pending(self.decl.take_pending())

    # ------------------------------------------------------------------ one tick
    def _compute(self, k: int, m: Measurement | None, r: TaskReference | None, e: EnvironmentEstimate | None,
                 estimate_stale: bool) -> None:
        st = self.stage
        if m is not None and (k == 0 or not st.primed):
            st.reset(m.q)
        if not st.primed:
            return                                   # nothing measured yet: nothing to hold
        t0 = time.perf_counter()
        if m is not None:                            # ticks not computed since the last one: filters caught up
            self.counters["catch_up_ticks"] += st.catch_up_to(k, m.q)
        ref = (r.chi, r.dchi, r.ddchi) if r is not None else None
        dd = st.step(m.q if m is not None else None, ref, e.contact_wrench if e is not None else None,
                     estimate_stale=estimate_stale)
        status = st.status
        ns = stamp_ns(m.header.stamp) if m is not None else k * self.dt_ns
        self.pub.publish(convert.joint_accel(self._out, k, ns, dd, st.ddchi_des, 0.0, status))
        self.stats.record(t0)
        c = self.counters
        if m is None:
            c["held_ticks"] += 1
        if status & STATUS_ESTIMATE_STALE:
            c["estimate_stale"] += 1
        if status & STATUS_REFERENCE_STALE:
            c["reference_stale"] += 1
        self._apply_pending(self.decl.take_pending())

    def _apply_pending(self, new) -> None:
        if new is None:                              # between cycles: what may change at run time
            return
        v = self.decl.value
        self.stage.law.S[:] = new.control.impedance.stiffness
        self.stage.law.D[:] = new.control.impedance.damping
        self.inputs.set_timeouts(float(v("lockstep_timeout")), {n: float(v(k)) for n, k in TIMEOUTS.items()})
        self.inputs.guards["reference"].set_box("chi", v("workspace_min"), v("workspace_max"))

    # ------------------------------------------------------------------ diagnostics
    def _diagnostics(self):
        return self.inputs.report(self.clock_mode, self.stats, self.counters, {
            "measurement": (True, "measurement stale: holding the last command"),
            "reference": (False, "reference stale: holding the last good pose"),
            "estimate": (False, "estimate stale: zero contact wrench (degraded)")})


def main(args=None) -> int:
    return run_nodes([lambda s: ImpedanceNode(s)], args=args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
