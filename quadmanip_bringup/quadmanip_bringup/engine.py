"""The in-process engine: the same cores, in the same order, as the ROS graph in lockstep, in one
Python loop with no ROS transport (architecture guide, section 3). It is the reference the graph must
reproduce bit for bit, and the fast path for sweeps.

One tick k (t_k = k dt), exactly as the nodes do it:
1. plant: measurement y_k (noisy), ground truth at t_k;
2. reference: at k = 0 the generator is built from chi_e(y_0); ref_k = sample(t_k);
3. impedance: y_k, ref_k, the estimate of tick k-1 (none at k = 0) -> ddzeta_des (eq:xe_des, eq:qdd_des);
4. DOb: y_k, ddzeta_des -> u_k, tau, tau_dis_hat (eq:tau, eq:sigmad, eq:K_sig, eq:ufinal);
5. FTRLS: y_k, tau, tau_dis_hat -> F_e_hat (eq:SPRLS_*), used at tick k+1;
6. plant: apply u_k (zero-order hold), integrate to t_{k+1}.

Without recording, outages, realtime effects or ``on_tick`` (a sweep, the bench), the nominal ticks
run many at a time in one compiled call (``compiled_engine``: the same kernels in the same order, bit
for bit the per-tick path; ``run(fused=False)`` forces the per-tick path; ``EngineResult.fused_ticks``
counts them). Tick 0 and any tick whose inputs the NaN policy must repair run per tick.

With a `BagWriter` it records the same topics, as the same CDR bytes (the messages are filled by
`quadmanip_ros.convert`, the code the nodes use), with log time = the sim time t_k.

Outages (``run(outages={block: (t_start, t_end or None)})``, block one of ``impedance``, ``dob``,
``estimator``, ``reference``): the block produces nothing from t_start (and again from t_end); the
others react as the nodes' latched watchdogs make them react once tripped (docs/integration.md,
"Failsafe chain"), with the same cores: no impedance -> DOb position hold; no estimator -> zero
contact wrench, flagged; no reference -> the last good pose held; no DOb -> the plant's command
failsafe (`quadmanip_sim.failsafe`: the last command for ``command_hold`` s, then hover). The wall
time a watchdog waits before it trips costs no sim time in lockstep, so the reaction starts at once.

Realtime effects (``run(realtime=RealtimeEffects(...))``; none by default): what a realtime graph on
a loaded machine does to the loop, reproduced deterministically with the same cores, to study how much
of it the loop tolerates (docs/performance.md, "Realtime effects in the engine"). Not a lockstep
reproduction: with any effect the run is no longer the graph's lockstep.
- ``delay`` ticks: the plant applies at tick k the newest command computed at or before k - delay
  (the sensor-to-actuator latency; u_0 before the first arrives). The cores believe, as the nodes
  do, that their command acts at once. With ``delay_p99`` each command gets its own delay, log-normal
  with median ``delay`` and that 99th percentile (the measured latency has a long tail); a command
  that arrives after a newer one is refused, as the plant's input guard refuses it.
- ``compute_fraction`` (0, 1]: each tick the controllers (reference, impedance, DOb, FTRLS: the
  `aircraft` container) compute with this probability (seeded ``seed``), else the tick goes
  uncomputed, as the nodes skip a backlog; ``stalls`` [(t_start s, duration s)]: no tick computed in
  those spans (a machine stall of the container). On the next computed tick every stage first
  catches up over the gap (``catch_up``, as the nodes do).
- ``command_timeout`` s: a plant that receives no command for that long trips its command failsafe
  (the plant node's ``realtime_command_timeout``), re-armed when one arrives.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from quadmanip_control.controller import Controller
from quadmanip_control.reference import reference_from_scenario
from quadmanip_estimation.estimator import ContactEstimator
from quadmanip_model.kinematics import SIGMA_IDX, ZETA_IDX
from quadmanip_model.supervision import STATUS_PROPAGATED
from quadmanip_sim.failsafe import DEFAULT_COMMAND_HOLD, CommandFailsafe, nominal_hover_input
from quadmanip_sim.plant import Plant

from .scenario import Scenario

@dataclass(frozen=True)
class RealtimeEffects:
    """See the module docstring, "Realtime effects". Validated on construction (ValueError naming the field)."""
    delay: int = 0
    delay_p99: int = 0
    compute_fraction: float = 1.0
    stalls: tuple = ()
    command_timeout: float = 0.05
    seed: int = 0

    def __post_init__(self):
        if not isinstance(self.delay, int) or isinstance(self.delay, bool) or self.delay < 0:
            raise ValueError(f"delay = {self.delay!r}: allowed an integer >= 0 (ticks)")
        if not isinstance(self.delay_p99, int) or isinstance(self.delay_p99, bool) or not (
                self.delay_p99 == 0 or self.delay_p99 >= max(self.delay, 1)):
            raise ValueError(f"delay_p99 = {self.delay_p99!r}: allowed 0 (a fixed delay) or an integer "
                             f">= delay ({self.delay}) and >= 1 (ticks)")
        if not (isinstance(self.compute_fraction, (int, float)) and 0.0 < self.compute_fraction <= 1.0):
            raise ValueError(f"compute_fraction = {self.compute_fraction!r}: allowed (0, 1]")
        for span in self.stalls:
            if len(span) != 2 or not (span[0] >= 0.0 and span[1] > 0.0):
                raise ValueError(f"stalls: {span!r}: allowed (t_start >= 0, duration > 0) in s")
        if not self.command_timeout > 0.0:
            raise ValueError(f"command_timeout = {self.command_timeout!r}: allowed > 0 s")


    def draw_delay(self, rng: np.random.Generator) -> int:
        """The delay of one command [ticks]: ``delay``, or with ``delay_p99`` log-normal with median
        ``max(delay, 1)`` and 99th percentile ``delay_p99`` (at most 1000)."""
        if not self.delay_p99:
            return self.delay
        med = max(self.delay, 1)
        sigma = math.log(self.delay_p99 / med) / 2.3263478740408408     # z of the 99th percentile
        return min(1000, int(round(med * math.exp(sigma * rng.standard_normal()))))


STATUS_DAMPED = 4
STATUS_HOLD = 1
BLOCKS = ("impedance", "dob", "estimator", "reference")


@dataclass
class EngineResult:
    ticks: int
    wall_s: float
    sim_s: float
    counts: dict = field(default_factory=dict)
    faults: dict = field(default_factory=dict)
    fused_ticks: int = 0        # ticks flown by the compiled block (compiled_engine), the rest per tick

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


class Engine:
    """Build every core from one `Scenario`; `run()` flies it."""

    def __init__(self, scenario: Scenario, writer=None, record_truth: bool = True):
        self.scenario = scenario
        params = scenario.params
        self.params = params
        self.plant = Plant(params, scenario.section("plant"), np.random.default_rng(scenario.seed))
        self.ctrl = Controller(params)
        self.estimator = ContactEstimator(params)
        self.dt = 1.0 / params.sensors.rate
        self.dt_ns = int(round(1e9 / params.sensors.rate))
        self.writer = writer
        self.record_truth = record_truth
        self._ref_scenario = {"reference": scenario.data.get("reference")} if scenario.data.get("reference") else {}
        if writer is not None:
            self._setup_recording()

    # ------------------------------------------------------------------ recording
    def _setup_recording(self):
        from geometry_msgs.msg import WrenchStamped
        from rosgraph_msgs.msg import Clock

        from quadmanip_msgs.msg import (ActuatorCommand, DObOutput, EnvironmentEstimate, GroundTruth,
                                        JointAccelCommand, Measurement, TaskReference)
        from quadmanip_ros import topics
        from quadmanip_ros.cdr import default_serializer

        self._ser = default_serializer()    # serialize_message's CDR, without the C conversion
        self._msgs = {
            "clock": Clock(), "meas": Measurement(), "truth": GroundTruth(), "wtrue": WrenchStamped(),
            "ref": TaskReference(), "acc": JointAccelCommand(), "u": ActuatorCommand(), "dob": DObOutput(),
            "west": WrenchStamped(), "env": EnvironmentEstimate()}
        self._topic = {
            "clock": topics.CLOCK, "meas": topics.MEASUREMENT, "truth": topics.GROUND_TRUTH,
            "wtrue": topics.CONTACT_WRENCH_TRUE, "ref": topics.REFERENCE, "acc": topics.JOINT_ACCEL_CMD,
            "u": topics.ACTUATOR_CMD, "dob": topics.DOB_OUTPUT, "west": topics.CONTACT_WRENCH_ESTIMATE,
            "env": topics.ENVIRONMENT_ESTIMATE}
        for key, t in self._topic.items():
            if key == "truth" and not self.record_truth:
                continue
            self.writer.add_topic(t.full(), t.type_name)

    def _rec(self, key: str, msg, ns: int) -> None:
        self.writer.write(self._topic[key].full(), self._ser(msg), ns)

    # ------------------------------------------------------------------ the loop
    def run(self, ticks: int | None = None, progress: Callable[[int, int, float], None] | None = None,
            on_tick: Callable[[int, dict], None] | None = None, outages: dict | None = None,
            command_hold: float = DEFAULT_COMMAND_HOLD, realtime: RealtimeEffects | None = None,
            fused: bool = True) -> EngineResult:
        from collections import deque

        from quadmanip_ros import convert  # message filling shared with the nodes (no rclpy.init needed)

        n = self.scenario.ticks if ticks is None else int(ticks)
        rt = realtime
        in_flight: deque = deque()          # realtime: (arrival tick, tick computed, u) on their way to the plant
        stalled: set[int] = set()
        if rt is not None:
            for t_s, d_s in rt.stalls:
                k_s = int(round(t_s / self.dt))
                stalled.update(range(k_s, k_s + max(1, int(round(d_s / self.dt)))))
            rt_rng = np.random.default_rng(rt.seed)
            timeout_ticks = int(round(rt.command_timeout / self.dt))
        last_computed = None
        last_arrival = 0
        applied_tick = -1
        uncomputed = catch_up_ticks = 0
        down = {}
        for block, span in (outages or {}).items():
            if block not in BLOCKS:
                raise ValueError(f"outage of {block!r}: blocks are {', '.join(BLOCKS)}")
            t0_, t1_ = span
            down[block] = (int(round(t0_ / self.dt)), None if t1_ is None else int(round(t1_ / self.dt)))

        def is_down(block: str, k: int) -> bool:
            span = down.get(block)
            return span is not None and k >= span[0] and (span[1] is None or k < span[1])

        failsafe = CommandFailsafe(command_hold, self.dt, lambda q: nominal_hover_input(
            self.plant.input_map, self.plant.dynamics, q))
        plant, ctrl, est = self.plant, self.ctrl, self.estimator
        imp, dob = ctrl.impedance, ctrl.dob
        rec = self.writer is not None
        m = getattr(self, "_msgs", None)
        F_prev = None
        gen = None
        ddq_des = np.zeros(8)
        # the nominal ticks many at a time in one compiled call (compiled_engine; the same arithmetic),
        # only without recording, outages, realtime effects and per-tick callback; loaded before t0
        fuse = None
        if fused and not rec and rt is None and not down and on_tick is None and n > 1:
            from .compiled_engine import FusedTicks
            fuse = FusedTicks.bind(plant, ctrl, est)
            if fuse is not None:
                fuse.warm()
        t0 = time.perf_counter()
        last_progress = t0
        u_last = np.zeros(6)
        status_ticks: dict[int, int] = {}
        fused_ticks = 0
        k = 0
        while k < n:
            if fuse is not None and k > 0 and F_prev is est.F_e_hat and not failsafe.active and fuse.ready():
                done, _ = fuse.run(k, n - k, gen)       # 0: tick k's inputs need the per-tick path
                if done:
                    fused_ticks += done
                    for s_, c_ in fuse.status_ticks().items():
                        status_ticks[s_] = status_ticks.get(s_, 0) + c_
                    k += done
                    last_computed = k - 1       # no gap for the next per-tick tick to catch up over
                    if progress is not None:
                        now = time.perf_counter()
                        if now - last_progress >= 1.0 or k == n:
                            last_progress = now
                            progress(k, n, now - t0)
                    continue
            ns = k * self.dt_ns
            q_meas = plant.measure()
            # 2. reference (the node samples k * dt with the same dt)
            if k == 0:
                gen = reference_from_scenario(ctrl.kin.end_effector(q_meas), self._ref_scenario)
            chi_r, dchi_r, ddchi_r = gen.sample(k * self.dt)
            if k == 0:
                imp.reset(q_meas)
            computed = rt is None or k == 0 or (
                k not in stalled and (rt.compute_fraction >= 1.0 or rt_rng.random() < rt.compute_fraction))
            if not computed:
                uncomputed += 1
            elif last_computed is not None and k - last_computed > 1:      # realtime: a gap to catch up
                gap = k - last_computed
                catch_up_ticks += imp.catch_up(q_meas, gap)
                dob.catch_up(q_meas, gap)
                est.catch_up(q_meas, gap)
            if computed:
                last_computed = k
            ref_alive = computed and not is_down("reference", k)
            # 3. impedance
            imp_alive = computed and not is_down("impedance", k)
            if imp_alive:
                dd = imp.step(q_meas, (chi_r, dchi_r, ddchi_r) if ref_alive else None, F_prev,
                              estimate_stale=F_prev is None and k > 0)
                acc_status = imp.status
            # 4. DOb
            if k == 0:
                dob.reset(q_meas, ctrl.dynamics.gravity(q_meas))
            dob_alive = computed and not is_down("dob", k)
            if dob_alive:
                u, tau, tau_dis = dob.step(q_meas, dd if imp_alive else None)
                u_status = dob.status | ((acc_status & STATUS_PROPAGATED) if imp_alive else 0)
                status_ticks[u_status] = status_ticks.get(u_status, 0) + 1
            # 5. FTRLS
            est_alive = dob_alive and not is_down("estimator", k)
            if computed:
                F = est.step(q_meas, tau, tau_dis) if est_alive else None
            else:
                F = F_prev      # nothing new: the impedance stage uses the last estimate it received
            if rec:
                tr = plant.truth(copy=False)    # the plant's buffers: the fills below copy them
                self._rec("clock", convert.clock(m["clock"], ns), ns)
                self._rec("meas", convert.measurement(m["meas"], k, ns, q_meas), ns)
                if self.record_truth:
                    self._rec("truth", convert.ground_truth(m["truth"], k, ns, tr), ns)
                self._rec("wtrue", convert.wrench(m["wtrue"], ns, tr.F_e), ns)
                if ref_alive:
                    self._rec("ref", convert.reference(m["ref"], k, ns, chi_r, dchi_r, ddchi_r), ns)
                if imp_alive:
                    self._rec("acc", convert.joint_accel(m["acc"], k, ns, dd, imp.ddchi_des, 0.0, acc_status), ns)
                if dob_alive:
                    self._rec("u", convert.actuator(m["u"], k, ns, u, u_status), ns)
                    ddq_des[ZETA_IDX] = dd if imp_alive else dob.ddzeta_hold
                    ddq_des[SIGMA_IDX] = dob.ddsigma_des
                    self._rec("dob", convert.dob_output(m["dob"], k, ns, tau, tau_dis, ddq_des, dob.sigma_r, u_status), ns)
                if est_alive:
                    self._rec("west", convert.wrench(m["west"], ns, F), ns)
                    self._rec("env", convert.environment(m["env"], k, ns, F, est.stiffness, est.damping, est.wind,
                                                         est.forgetting_factor, est.residual_norm, est.skipped,
                                                         0 if est.accepted else 1), ns)
            # 6. plant (the command failsafe when the DOb is down)
            if rt is None:
                if dob_alive:
                    if failsafe.active:
                        failsafe.rearm()
                    u_plant = u
                else:
                    if not failsafe.active:
                        failsafe.trip(k, u_last)
                    u_plant = failsafe.command(k, plant.truth().q)
            else:   # realtime: the newest command that has arrived; the watchdog counts from its arrival
                if dob_alive:
                    in_flight.append((k + rt.draw_delay(rt_rng), k, np.array(u)))
                arrived = [c for c in in_flight if c[0] <= k]
                if arrived:
                    newest = max(arrived, key=lambda c: c[1])
                    in_flight = deque(c for c in in_flight if c[0] > k)
                    if newest[1] > applied_tick:        # an older one arriving late is refused, as the plant's guard does
                        applied_tick, last_arrival = newest[1], k
                        if failsafe.active:
                            failsafe.rearm()
                        u_last[:] = newest[2]
                if k - last_arrival > timeout_ticks or is_down("dob", k):
                    if not failsafe.active:
                        failsafe.trip(k, u_last)
                    u_plant = failsafe.command(k, plant.truth().q)
                else:
                    u_plant = u_last if k > 0 or not in_flight else in_flight[0][2]
            u_last[:] = u_plant
            if on_tick is not None:
                on_tick(k, {"q_meas": q_meas, "u": u_plant, "u_cmd": u if dob_alive else None,
                            "F_e_hat": F, "ddzeta_des": dd, "chi_r": chi_r,
                            "u_status": u_status if dob_alive else None, "failsafe": failsafe.mode})
            F_prev = F
            plant.step(u_plant)
            if progress is not None:
                now = time.perf_counter()
                if now - last_progress >= 1.0 or k == n - 1:
                    last_progress = now
                    progress(k + 1, n, now - t0)
            k += 1
        wall = time.perf_counter() - t0
        return EngineResult(ticks=n, wall_s=wall, sim_s=n * self.dt,
                            counts=(self.writer.counts() if rec else {}),
                            faults={"impedance": imp.faults, "dob": dob.faults, "estimator_skipped": est.skipped,
                                    "singular": imp.singular_count,
                                    "clip_counts": [int(c) for c in plant.clip_counts],
                                    "position_hold_ticks": dob.hold_ticks, "failsafe_trips": failsafe.trips,
                                    "failsafe_hold_ticks": failsafe.hold_ticks_applied,
                                    "failsafe_hover_ticks": failsafe.hover_ticks_applied,
                                    "u_status_ticks": status_ticks, "uncomputed_ticks": uncomputed,
                                    "catch_up_ticks": catch_up_ticks},
                            fused_ticks=fused_ticks)
