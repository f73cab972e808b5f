"""FTRLS node: measurement + DOb outputs -> contact-wrench estimate (eq:SPRLS_hd .. eq:SPRLS_thl).
A thin adapter around `quadmanip_estimation.estimator.ContactEstimator`.

Publishes every tick it can compute, stamped with the measurement it answers: `contact_wrench_estimate`
(geometry_msgs/WrenchStamped, frame `world`; reliable publisher, which best-effort subscribers match
too) and the full `estimation/environment` estimate.

Inputs go through an `InputGuard` each (finite, documented bounds, increasing ticks); a rejected
message is counted and dropped. Lockstep: tick k is computed when the measurement and the DOb output
of tick k are there; an input the tick has waited for longer than `lockstep_timeout` [s, wall] trips
and latches. Realtime: computed on each DOb output with the measurement of its tick (else the newest
one younger than `measurement_timeout`). A tick without both inputs is not estimated and nothing is
published for it (``skipped_ticks``): the impedance node's estimate watchdog then continues with a
zero wrench (docs/integration.md, "Failsafe chain").
"""
from __future__ import annotations

import sys
import time

from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node

from quadmanip_estimation.estimator import ContactEstimator
from quadmanip_msgs.msg import DObOutput, EnvironmentEstimate, Measurement
from quadmanip_ros import convert, topics
from quadmanip_ros import diagnostics as diag
from quadmanip_ros.parameters import DeclaredParams, choice, positive
from quadmanip_ros.readiness import ReadinessAnnouncer
from quadmanip_ros.spin import Stopper, background, latest_only, run_nodes
from quadmanip_ros.stamps import stamp_ns
from quadmanip_ros.supervised import (LOCKSTEP_TIMEOUT, Q_MAX, REALTIME_TIMEOUT, TAU_MAX, LoopStats,
                                      SupervisedInputs, make_guard)

TIMEOUTS = {"measurement": "measurement_timeout", "dob_output": "dob_timeout"}


class FTRLSNode(Node):
    def __init__(self, stopper: Stopper, name: str = "ftrls", namespace: str = topics.NAMESPACE, **kw):
        super().__init__(name, namespace=namespace, **kw)
        self.decl = DeclaredParams(self, ["robot", "control", "estimation"], runtime=(
            "estimation.forgetting_gain", "estimation.min_forgetting_factor", "lockstep_timeout",
            *TIMEOUTS.values()), extra={
            "clock": "lockstep", "graph_recorder": False, "skip_backlog": True, "lockstep_timeout": LOCKSTEP_TIMEOUT,
            **{k: REALTIME_TIMEOUT for k in TIMEOUTS.values()}},
            checks=[choice("clock", ("lockstep", "realtime")), positive("lockstep_timeout"),
                    *(positive(k) for k in TIMEOUTS.values())])
        v = self.decl.value
        self.clock_mode = v("clock")
        self.est = ContactEstimator(self.decl.params)
        qos = topics.reliable()
        self.pub_w = self.create_publisher(WrenchStamped, topics.CONTACT_WRENCH_ESTIMATE.name, qos)
        self.pub_e = self.create_publisher(EnvironmentEstimate, topics.ENVIRONMENT_ESTIMATE.name, qos)
        guards = {"measurement": make_guard("measurement", {"q": Q_MAX}),
                  "dob_output": make_guard("dob_output", {"tau": TAU_MAX, "tau_dis_hat": TAU_MAX})}
        self.inputs = SupervisedInputs(self, self.clock_mode, guards, float(v("lockstep_timeout")),
                                       {n: float(v(k)) for n, k in TIMEOUTS.items()},
                                       keep_by_tick=("measurement",), on_poll=self._poll)
        # realtime: compute on the newest measurement only, never work off a backlog (docs/integration.md)
        latest_only(self.create_subscription(Measurement, topics.MEASUREMENT.name, self._on_meas, qos),
                    self.clock_mode == "realtime" and bool(v("skip_backlog")))
        # realtime: the estimate is used one tick later; with local delivery and QUADMANIP_LOCAL_BACKGROUND=1
        # it yields to the control path (quadmanip_ros.localbus, "Background priority")
        background(self.create_subscription(DObOutput, topics.DOB_OUTPUT.name, self._on_dob, qos),
                   self.clock_mode == "realtime" and bool(v("skip_backlog")))
        self._m_w, self._m_e = WrenchStamped(), EnvironmentEstimate()
        self._last_out = -1
        self.stats = LoopStats(self.est.dt)
        self.counters = {"skipped_ticks": 0, "catch_up_ticks": 0}
        self.diag = diag.DiagnosticsTask(self, self._diagnostics)
        rec = 1 if v("graph_recorder") else 0
        self.ready = ReadinessAnnouncer(self, [(self.pub_e, 1 + rec), (self.pub_w, rec)])

    # ------------------------------------------------------------------ inputs
    def _on_meas(self, m: Measurement) -> None:
        now = self.inputs.accept("measurement", m, q=m.q)
        if now is None:
            return
        if self.inputs.lockstep:
            self._drain(now)
        else:
            self.inputs.latest.start(now)

    def _on_dob(self, d: DObOutput) -> None:
        now = self.inputs.accept("dob_output", d, tau=d.tau, tau_dis_hat=d.tau_dis_hat)
        if now is None:
            return
        if self.inputs.lockstep:
            self._drain(now)
        else:
            lat = self.inputs.latest
            self._compute(d.tick, lat.at("measurement", d.tick, now), d)

    def _drain(self, now: float) -> None:
        for k, got, _stale in self.inputs.join.ready(now):
            self._compute(k, got["measurement"], got["dob_output"])

    def _poll(self, now: float) -> None:
        if self.inputs.lockstep:                # realtime: the watchdogs are refreshed by SupervisedInputs
            self._drain(now)
        self._apply_pending(self.decl.take_pending())

    # ------------------------------------------------------------------ one tick
    def _compute(self, k: int, m: Measurement | None, d: DObOutput | None) -> None:
        if m is None or d is None or (not self.inputs.lockstep and k <= self._last_out):
            self.counters["skipped_ticks"] += 1
            return
        t0 = time.perf_counter()
        e = self.est
        self.counters["catch_up_ticks"] += e.catch_up_to(k, m.q)   # ticks not computed since the last one
        F = e.step(m.q, d.tau, d.tau_dis_hat)
        ns = stamp_ns(m.header.stamp)
        self.pub_w.publish(convert.wrench(self._m_w, ns, F))
        self.pub_e.publish(convert.environment(self._m_e, k, ns, F, e.stiffness, e.damping, e.wind,
                                               e.forgetting_factor, e.residual_norm, e.skipped,
                                               0 if e.accepted else 1))
        self._last_out = k
        self.stats.record(t0)
        self._apply_pending(self.decl.take_pending())

    def _apply_pending(self, new) -> None:
        if new is None:  # between cycles
            return
        e = self.est
        e.ftrls.eta_min = new.estimation.min_forgetting_factor
        e.ftrls.gamma_g = new.estimation.forgetting_gain
        v = self.decl.value
        self.inputs.set_timeouts(float(v("lockstep_timeout")), {n: float(v(k)) for n, k in TIMEOUTS.items()})

    # ------------------------------------------------------------------ diagnostics
    def _diagnostics(self):
        e = self.est
        extra = {"residual_norm": float(e.residual_norm), "forgetting_factor": float(e.forgetting_factor),
                 "skipped_updates": int(e.skipped)}
        if e.n_h > e.regressor.n_h:   # estimation.input_effectiveness: c, the share of B u that does not act
            extra["input_loss"] = float(e.h[-1])
        return self.inputs.report(self.clock_mode, self.stats, self.counters, {
            "measurement": (False, "measurement stale: no estimate published"),
            "dob_output": (False, "DOb output stale: no estimate published")}, extra)


def main(args=None) -> int:
    return run_nodes([lambda s: FTRLSNode(s)], args=args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
