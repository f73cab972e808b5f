"""Plant node: the simulated aircraft on the ROS graph (a thin adapter around `quadmanip_sim.plant.Plant`).

Publishes each tick k (stamped t_k = k dt): `sim/measurement` (noisy q_k), `sim/ground_truth`,
`sim/contact_wrench_true` (geometry_msgs/WrenchStamped, frame `world`) and, in lockstep only, `/clock`
(sim time: the graph runs on it there; in realtime every node runs on the system clock, and a `/clock`
would only mislead a `use_sim_time` node; the stamps carry t_k either way); subscribes
`control/actuator_cmd`.

Clocks (parameter `clock`):
- `lockstep`: the plant owns time. It publishes tick k, waits for the command answering tick k (same
  `tick` field), applies it (zero-order hold) and integrates to k+1. Deterministic. If no command
  arrives within `command_timeout` [s] of wall time, the command failsafe trips (below).
- `realtime`: a 1 kHz wall-clock loop; each tick applies the newest command received. Ticks with no
  new command are counted missing; after `realtime_command_timeout` [s] without any command the
  command failsafe trips.

Command failsafe (docs/integration.md, "Failsafe chain"; `quadmanip_sim.failsafe`), parameter
`command_failsafe`: `hold` (default) -- FAULT is logged, the last command is held for `command_hold`
[s, sim time], then the nominal hover input of the current configuration; in lockstep the plant no
longer waits for commands (it advances one tick per 1 ms wall timer call) until a command is accepted
again (re-armed: it then waits for the command of the current tick, with the same timeout). The
scenario runs to its end, and the plant then reports the fault (line ``PLANT_FAULT command failsafe
...`` before ``SCENARIO_COMPLETE``) and exits with code 3. `end` -- the lockstep run ends at the trip with exit code 3 (the earlier behaviour).

Every command goes through an `InputGuard` (finite, |u| <= 1e3, increasing tick, not beyond the
plant's current tick); a rejected one is counted (`rejected_commands`, by reason) and dropped.

Parameters: the `robot`, `environment`, `wind`, `sensors` sections of the parameter file, plus
`scenario_file`, `clock`, `duration`, `seed`, `command_timeout`, `realtime_command_timeout`,
`command_hold`, `command_failsafe`, `wait_for_subscribers`, `start_timeout`.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np
import yaml
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from quadmanip_model.supervision import Watchdog
from quadmanip_msgs.msg import ActuatorCommand, GroundTruth, Measurement
from quadmanip_ros import convert
from quadmanip_ros import diagnostics as diag
from quadmanip_ros import topics
from quadmanip_ros.parameters import DeclaredParams, choice, nonnegative, positive
from quadmanip_ros.readiness import READY_QOS, READY_TOPIC, RUN_COMPLETE, RUN_STATE_TOPIC
from std_msgs.msg import String
from quadmanip_ros.spin import Stopper, run_nodes
from quadmanip_ros.supervised import U_MAX, make_guard
from quadmanip_sim.failsafe import DEFAULT_COMMAND_HOLD, CommandFailsafe, nominal_hover_input
from quadmanip_sim.plant import Plant

EXIT_COMMAND_TIMEOUT = 3
EXIT_PLANT_FAULT = 4


class RealtimeStats:
    """Realtime-loop counters of the plant (no allocation per tick): the wall time each measurement
    was published and the arrival of the command answering it give the sensor-to-actuator latency
    (histogram, 1 µs bins up to 50 ms, exact max); `missed` counts the ticks stepped before their own
    command had arrived; the timer period and the plant's own compute per tick are histograms too.
    `step(now, missed)` also counts the ticks and the misses per `WINDOW_NS` of the loop's time, so
    that the bench can set them beside the machine's steal in the same windows (summary's `bins`:
    `origin_unix_s`, the wall clock at the loop's start, and `bin_s`; quadmanip_bringup.stealtime)."""

    BINS = 50_000
    RING = 4096
    WINDOW_NS = 100_000_000         # 100 ms

    def __init__(self, n_ticks: int, clock=time.perf_counter_ns, wall=time.time_ns, dt_ns: int = 1_000_000):
        self._clock = clock            # int ns, monotonic (injectable for tests)
        self._wall = wall              # int ns, the wall clock of the origin (the bench's machine samples)
        self.n_ticks = n_ticks
        # twice the nominal loop of n_ticks periods of dt_ns (a loop that lags wall time); a later tick
        # goes to the last window
        n_win = 2 * (n_ticks * dt_ns) // self.WINDOW_NS + 64
        self.win_checked = [0] * n_win
        self.win_missed = [0] * n_win
        self.missed = 0
        self.checked = 0
        self.commands = 0
        self._pub_ns = np.zeros(self.RING, dtype=np.int64)
        self._pub_tick = np.full(self.RING, -1, dtype=np.int64)
        self.h_latency = np.zeros(self.BINS + 1, dtype=np.int64)
        self.h_period = np.zeros(self.BINS + 1, dtype=np.int64)
        self.h_compute = np.zeros(self.BINS + 1, dtype=np.int64)
        self.max_latency_ns = self.max_period_ns = self.max_compute_ns = 0
        self.unmatched = 0
        self._last_ns = 0
        self._first_ns = clock()
        self._origin_wall_ns = wall()

    def restart(self) -> None:
        self._first_ns = self._clock()
        self._origin_wall_ns = self._wall()

    def step(self, now: int, missed: bool) -> None:
        """One step of the loop at ``now`` (the clock's ns): counted, and missed if ``missed``."""
        self.checked += 1
        w = min((now - self._first_ns) // self.WINDOW_NS, len(self.win_checked) - 1)
        self.win_checked[w] += 1
        if missed:
            self.missed += 1
            self.win_missed[w] += 1

    def published(self, k: int) -> None:
        i = k & (self.RING - 1)
        self._pub_tick[i] = k
        self._pub_ns[i] = self._clock()

    def command(self, k: int) -> None:
        now = self._clock()
        i = k & (self.RING - 1)
        if self._pub_tick[i] != k:
            self.unmatched += 1
            return
        d = now - int(self._pub_ns[i])
        self.commands += 1
        self.h_latency[min(d // 1000, self.BINS)] += 1
        if d > self.max_latency_ns:
            self.max_latency_ns = d

    def period(self, now: int) -> None:
        if self._last_ns:
            d = now - self._last_ns
            self.h_period[min(d // 1000, self.BINS)] += 1
            if d > self.max_period_ns:
                self.max_period_ns = d
        self._last_ns = now

    def compute(self, d: int) -> None:
        self.h_compute[min(d // 1000, self.BINS)] += 1
        if d > self.max_compute_ns:
            self.max_compute_ns = d

    @staticmethod
    def _quantiles(h: np.ndarray, max_ns: int) -> dict:
        n = int(h.sum())
        if n == 0:
            return {"n": 0}
        c = np.cumsum(h)
        q = {f"p{int(p * 1000) / 10:g}": float(np.searchsorted(c, p * n)) for p in (0.5, 0.9, 0.99, 0.999)}
        mids = np.arange(h.size) + 0.5
        return {"n": n, **q, "max": max_ns / 1000.0, "mean": float((h * mids).sum() / n)}

    def summary(self, ticks: int) -> dict:
        wall = (self._clock() - self._first_ns) / 1e9
        return {"ticks": ticks, "checked": self.checked, "missed": self.missed,
                "missed_fraction": self.missed / max(self.checked, 1),
                "commands_matched": self.commands, "commands_unmatched": self.unmatched,
                "loop_wall_s": wall, "latency_us": self._quantiles(self.h_latency, self.max_latency_ns),
                "period_us": self._quantiles(self.h_period, self.max_period_ns),
                "plant_compute_us": self._quantiles(self.h_compute, self.max_compute_ns),
                "bins": self.bins()}

    def bins(self) -> dict:
        """The ticks and misses per window of ``WINDOW_NS`` since the loop's start, up to the last
        window with a tick."""
        n = max((i + 1 for i, c in enumerate(self.win_checked) if c), default=0)
        return {"origin_unix_s": self._origin_wall_ns / 1e9, "bin_s": self.WINDOW_NS / 1e9,
                "checked": self.win_checked[:n], "missed": self.win_missed[:n]}


class PlantNode(Node):
    def __init__(self, stopper: Stopper, name: str = "plant", namespace: str = topics.NAMESPACE, **kw):
        super().__init__(name, namespace=namespace, **kw)
        self._stopper = stopper
        self.decl = DeclaredParams(self, ["robot", "environment", "wind", "sensors"], extra={
            "scenario_file": "", "clock": "lockstep", "duration": 30.0, "seed": 1,
            "command_timeout": 2.0, "wait_for_subscribers": 1, "start_timeout": 60.0,
            "wait_for_graph": False, "graph_recorder": False, "graph_settle": 0.5,
            "exit_on_complete": True, "realtime_command_timeout": 0.05, "command_hold": DEFAULT_COMMAND_HOLD,
            "command_failsafe": "hold"},
            runtime=("command_timeout", "realtime_command_timeout"),
            checks=[choice("clock", ("lockstep", "realtime")), positive("command_timeout"),
                    positive("realtime_command_timeout"), nonnegative("command_hold"),
                    choice("command_failsafe", ("hold", "end"))])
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
        # sim time is the graph's clock in lockstep only (module docstring)
        self.pub_clock = (self.create_publisher(Clock, topics.CLOCK.name, qos)
                          if self.clock_mode == "lockstep" else None)
        self.pub_meas = self.create_publisher(Measurement, topics.MEASUREMENT.name, qos)
        self.pub_truth = self.create_publisher(GroundTruth, topics.GROUND_TRUTH.name, qos)
        self.pub_wrench = self.create_publisher(WrenchStamped, topics.CONTACT_WRENCH_TRUE.name, qos)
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
        self._rt = RealtimeStats(self.n_ticks, dt_ns=self.dt_ns) if self.clock_mode == "realtime" else None
        self._start_wall = time.monotonic()
        self._wait_subs = int(v("wait_for_subscribers"))
        self._start_timeout = float(v("start_timeout"))
        self._ready_nodes: set = set()
        self.create_subscription(String, READY_TOPIC, lambda m: self._ready_nodes.add(m.data), READY_QOS)
        self.pub_run_state = self.create_publisher(String, RUN_STATE_TOPIC, READY_QOS)
        self._poll = self.create_timer(0.01, self._poll_timer)
        # input hygiene, command watchdog and failsafe (docs/integration.md, "Failsafe chain")
        self.guard = make_guard("command", {"u": U_MAX})
        self.failsafe_policy = v("command_failsafe")
        self.cmd_wd = Watchdog("command", self.command_timeout if self.clock_mode == "lockstep"
                               else float(v("realtime_command_timeout")))
        self.failsafe = CommandFailsafe(float(v("command_hold")), self.plant.dt,
                                        lambda q: nominal_hover_input(self.plant.input_map, self.plant.dynamics, q))
        self._u_last = np.zeros(6)
        self._latched = None
        self._period = diag.PeriodDeltas()
        self.diag = diag.DiagnosticsTask(self, self._diagnostics, stamp=lambda: self._m_clock.clock)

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
                and (self.pub_clock is None or self.pub_clock.get_subscription_count() >= rec)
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
                             ((topics.CLOCK,) if self.pub_clock is not None else ())
                             + (topics.GROUND_TRUTH, topics.CONTACT_WRENCH_TRUE)):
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
                    self._realtime_start()
            elif now - self._start_wall > self._start_timeout:
                self.get_logger().error("graph not ready within start_timeout: no controller subscribed")
                self._stopper.stop("start timeout", EXIT_COMMAND_TIMEOUT)
            return
        self._apply_pending()
        if self.clock_mode == "lockstep" and self._waiting_since is not None and not self.failsafe.active:
            if self.cmd_wd.expired(now, since=self._waiting_since):
                self.counters["command_timeouts"] += 1
                if self.failsafe_policy == "end":
                    self.get_logger().error(
                        f"FAULT: no actuator command for tick {self.plant.tick} within {self.command_timeout} s; "
                        "ending the lockstep run")
                    self._publish_diagnostics()
                    self._stopper.stop("command timeout", EXIT_COMMAND_TIMEOUT)
                    return
                self._trip_failsafe()
                self._latched = self.create_timer(0.001, self._latched_tick)

    def _on_command(self, msg: ActuatorCommand) -> None:
        u = msg.u
        if self.guard.check(msg.tick, self.plant.tick, u=u) is not None:
            self.counters["rejected_commands"] += 1
            self.get_logger().warning(f"command rejected ({self.guard.last_reason})", throttle_duration_sec=1.0)
            return
        now = time.monotonic()
        if self.clock_mode == "lockstep":
            if not self._started or self.plant.tick >= self.n_ticks:
                self.counters["late_commands"] += 1
                return
            self.cmd_wd.feed(now)
            if self.failsafe.active:        # a controller is back: wait for its commands again
                self._rearm_failsafe()
                self._waiting_since = now
            if msg.tick != self.plant.tick:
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
            self._latest_cmd_tick = msg.tick
            self._u[:] = u
            self.counters["commands"] += 1
            self._rt.command(msg.tick)
            self.cmd_wd.feed(now)
            if self.failsafe.active:
                self._rearm_failsafe()

    def _apply_pending(self) -> None:
        """Between ticks (a timer callback): the timeouts that may change at run time."""
        if self.decl.take_pending() is not None:
            self.command_timeout = float(self.decl.value("command_timeout"))
            self.cmd_wd.timeout = (self.command_timeout if self.clock_mode == "lockstep"
                                   else float(self.decl.value("realtime_command_timeout")))

    # ------------------------------------------------------------------ command failsafe
    def _trip_failsafe(self) -> None:
        fs = self.failsafe
        fs.trip(self.plant.tick, self._u_last)
        self.get_logger().error(
            f"FAULT: no actuator command for tick {self.plant.tick} within {self.cmd_wd.timeout} s; failsafe: "
            f"holding the last command for {fs.hold_ticks * self.plant.dt:g} s, then the nominal hover input")
        self._publish_diagnostics()

    def _rearm_failsafe(self) -> None:
        self.failsafe.rearm()
        if self._latched is not None:
            self._latched.cancel()
            self.destroy_timer(self._latched)
            self._latched = None
        self.get_logger().warning(f"actuator commands are back at tick {self.plant.tick}; failsafe re-armed")

    def _latched_tick(self) -> None:
        """Lockstep with the failsafe active: one tick per 1 ms wall timer call, without waiting (about
        real time: the nodes still alive keep up). Any accepted command, handled between calls, re-arms."""
        if not self.failsafe.active or self.plant.tick >= self.n_ticks:
            return
        self._advance(self.failsafe.command(self.plant.tick, self.plant.truth().q))
        if self.plant.tick >= self.n_ticks:
            if self._latched is not None:
                self._latched.cancel()
            self._finish()
            return
        self._publish_tick()
        self._waiting_since = time.monotonic()

    # ------------------------------------------------------------------ realtime (1 ms wall timer)
    def _realtime_start(self) -> None:
        """Tick 0 is published at once (the controllers' tick joins start at 0), then a 1 ms wall timer
        steps the plant: the command answering tick k is due before the step k -> k+1."""
        self._rt.restart()
        self._poll.cancel()
        self._publish_tick(self._rt)
        self._poll = self.create_timer(0.001, self._realtime_tick)

    def _realtime_tick(self) -> None:
        # One step per timer period; a period the executor overran is skipped by rcl (the timer keeps
        # its phase), so sim time lags wall time then, and the late commands show as missed ticks.
        rt = self._rt
        t0 = time.perf_counter_ns()
        k = self.plant.tick
        late = self._latest_cmd_tick < k    # the command answering measurement k is not here yet
        rt.step(t0, late)
        if late and self._latest_cmd_tick < k - 1:
            self.counters["missing_commands"] += 1
        rt.period(t0)
        try:
            self._advance(self._u)
        except (FloatingPointError, ValueError):
            self._poll.cancel()
            print("REALTIME_STATS " + json.dumps(rt.summary(self.plant.tick)), flush=True)
            raise
        if self.plant.tick >= self.n_ticks:
            self._poll.cancel()
            print("REALTIME_STATS " + json.dumps(rt.summary(self.plant.tick)), flush=True)
            self._finish()
            return
        self._publish_tick(self._rt)
        rt.compute(time.perf_counter_ns() - t0)

    def _advance(self, u) -> None:
        if self.clock_mode == "realtime":             # the command watchdog of the realtime loop
            now = time.monotonic()
            self.cmd_wd.start(now)
            if self.cmd_wd.expired(now):
                if not self.failsafe.active:
                    self.counters["command_timeouts"] += 1
                    self._trip_failsafe()
                u = self.failsafe.command(self.plant.tick, self.plant.truth().q)
        self._u_last[:] = u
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
        fs = self.failsafe
        fault = None
        if fs.trips:
            fault = (f"command failsafe tripped {fs.trips} time(s): {fs.hold_ticks_applied} ticks held, "
                     f"{fs.hover_ticks_applied} ticks at the hover input; active at the end: {fs.active}")
            self.get_logger().error(f"FAULT: {fault}")
        self._publish_diagnostics()
        self.pub_run_state.publish(String(data=RUN_COMPLETE))   # the nodes stop waiting for tick n
        if fault:
            print(f"PLANT_FAULT {fault}", flush=True)
        print("SCENARIO_COMPLETE", flush=True)
        # A runner that records keeps the plant alive (exit_on_complete false) until the recorder has
        # taken everything: a reliable writer that is destroyed drops what it has not yet delivered.
        if self.decl.value("exit_on_complete"):
            if fault:
                self._stopper.stop("scenario complete with a command failsafe", EXIT_COMMAND_TIMEOUT)
            else:
                self._stopper.stop("scenario complete", 0)

    def _publish_tick(self, rt: "RealtimeStats | None" = None) -> None:
        """Publish tick k: the measurement first (it starts the control chain; the controllers read no
        clock, their ticks and stamps come in the messages), then /clock, ground truth and the true
        contact wrench, which only the recorder and the analysts read. ``rt``: note the measurement's
        wall time for the sensor-to-actuator latency (realtime)."""
        p = self.plant
        k = p.tick
        ns = k * self.dt_ns
        m = convert.measurement(self._m_meas, k, ns, p.measure())
        if rt is not None:
            rt.published(k)
        self.pub_meas.publish(m)
        convert.clock(self._m_clock, ns)    # also the diagnostics' stamp
        if self.pub_clock is not None:
            self.pub_clock.publish(self._m_clock)
        # the plant's buffers, no copies: convert.ground_truth copies them into the message's own arrays
        tr = p.truth(copy=False)
        self.pub_truth.publish(convert.ground_truth(self._m_truth, k, ns, tr))
        self.pub_wrench.publish(convert.wrench(self._m_wrench, ns, tr.F_e))

    def _publish_diagnostics(self) -> None:
        self.diag.publish_now()

    def _diagnostics(self):
        self._apply_pending()
        p = self._period
        p.begin(time.monotonic())
        c = dict(self.counters)
        c["clock"] = self.clock_mode
        c["tick"] = self.plant.tick
        c["rate_hz"] = p.rate("ticks", c["ticks"])
        clips = [int(x) for x in self.plant.clip_counts]
        c["clip_counts"] = clips
        c["saturation.total"] = sum(clips)
        c.update(self.guard.counters())
        c.update(self.cmd_wd.counters())
        c.update(self.failsafe.counters())
        errors, warnings = [], []
        if self.failsafe.active:
            errors.append(f"command stale: failsafe {self.failsafe.mode}")
        elif self.failsafe.trips:
            errors.append("command failsafe tripped earlier in the run")
        if p.delta("late", c["late_commands"]) or p.delta("missing", c["missing_commands"]):
            warnings.append("late/missing commands in the last period")
        if p.delta("saturation", c["saturation.total"]):
            warnings.append("actuator saturation in the last period")
        if p.delta("rejected", self.guard.rejected_total):
            warnings.append("commands rejected in the last period")
        level, msg = diag.level_of(errors, warnings)
        return level, msg, c


def main(args=None) -> int:
    return run_nodes([lambda stopper: PlantNode(stopper)], args=args if args is not None else sys.argv)


if __name__ == "__main__":
    sys.exit(main())
