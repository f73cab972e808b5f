"""The adapter side of input hygiene and watchdogs, shared by the nodes (docs/integration.md,
"Failsafe chain"; docs/interfaces.md, "Input hygiene").

Every subscribed input of a node goes through an `InputGuard` (`check`); an accepted message goes to
a `LatchedJoin` (lockstep: tick k is released when its inputs are there, or without an input whose
watchdog tripped) or to `LatestInputs` (realtime: the newest message and its age). A wall-clock poll
timer lets the join trip an input that never comes (a dead node sends nothing to wake the node up).
The decisions are the cores' (`quadmanip_model.supervision`, the controller stages); this module
only wires them to rclpy and formats their counters for diagnostics.
"""
from __future__ import annotations

import time
from typing import Callable, Mapping, Sequence

from quadmanip_model.supervision import (MAX_TICK_STEP, REASONS, RESYNC_AFTER, InputGuard, LatchedJoin,
                                         LatestInputs)
from quadmanip_ros.diagnostics import PeriodDeltas, level_of

# Documented absolute bounds of the inputs (docs/interfaces.md, "Input hygiene"): far beyond anything
# physical, so that only garbage is refused (NaN/Inf are refused by the finiteness check).
Q_MAX = 1.0e3          # measurement q [m, rad]
CHI_MAX = 1.0e3        # reference chi [m, rad]
DCHI_MAX = 1.0e2       # reference rate [m/s, rad/s]
DDCHI_MAX = 1.0e4      # reference acceleration [m/s^2, rad/s^2]
WRENCH_MAX = 1.0e4     # contact-wrench estimate [N, N m]
ACCEL_MAX = 1.0e5      # ddzeta_des [m/s^2, rad/s^2]
TAU_MAX = 1.0e4        # DOb generalized forces tau, tau_dis_hat [N, N m]
U_MAX = 1.0e3          # actuator command u [N, N m]

LOCKSTEP_TIMEOUT = 1.0   # [s wall] default of `lockstep_timeout`
REALTIME_TIMEOUT = 0.05  # [s] default of the realtime input timeouts


def make_guard(name: str, limits: Mapping[str, float], boxes: Mapping | None = None) -> InputGuard:
    """The guard of one input of a node: bounds, strictly increasing ticks, forward jumps of at most
    ``MAX_TICK_STEP`` ticks, resynchronisation after ``RESYNC_AFTER`` consistent messages."""
    return InputGuard(name, dict(limits), dict(boxes or {}), max_tick_step=MAX_TICK_STEP, resync_after=RESYNC_AFTER)


class SupervisedInputs:
    """Guards + (lockstep) latched join or (realtime) latest inputs + the poll timer of one node.

    ``check(name, tick, **arrays) -> bool``: the guard's verdict (a rejection is counted and logged,
    throttled). Lockstep: ``put(name, tick, msg)`` then iterate ``ready()``; the poll timer calls
    ``on_poll(now)`` (which drains the join) every ``poll_period`` wall seconds. Realtime:
    ``latest.put/get/at``.
    """

    def __init__(self, node, clock_mode: str, guards: Mapping[str, InputGuard], lockstep_timeout: float,
                 realtime_timeouts: Mapping[str, float], offsets: Mapping[str, int] | None = None,
                 keep_by_tick: Sequence[str] = (), on_poll: Callable[[float], None] | None = None):
        self.node = node
        self.lockstep = clock_mode == "lockstep"
        self.guards = dict(guards)
        names = list(self.guards)
        self.poll_period = min(0.05, lockstep_timeout / 4.0) if self.lockstep else min(
            0.05, min(realtime_timeouts.values()) / 2.0)
        if self.lockstep:
            self.join = LatchedJoin(names, {n: lockstep_timeout for n in names}, offsets,
                                    stall=max(0.25, 5.0 * self.poll_period))
            self.latest = None
        else:
            self.join = None
            self.latest = LatestInputs(names, realtime_timeouts, keep_by_tick)
        self._on_poll = on_poll
        self._period = PeriodDeltas()
        self._log = node.get_logger()
        self.timer = node.create_timer(self.poll_period, self._poll)
        if self.lockstep:
            from std_msgs.msg import String

            from quadmanip_ros.readiness import READY_QOS, RUN_COMPLETE, RUN_STATE_TOPIC

            def on_state(msg: String) -> None:
                if msg.data == RUN_COMPLETE:
                    self.join.finish()
            self._run_state = node.create_subscription(String, RUN_STATE_TOPIC, on_state, READY_QOS)

    @staticmethod
    def now() -> float:
        return time.monotonic()

    def check(self, name: str, tick, max_tick=None, **arrays) -> bool:
        g = self.guards[name]
        reason = g.check(tick, max_tick, **arrays)
        if reason is None:
            return True
        self._log.warning(f"{name}: message rejected ({g.last_reason}); {g.rejected_total} so far",
                          throttle_duration_sec=1.0)
        return False

    def accept(self, name: str, msg, **arrays) -> float | None:
        """Guard ``msg`` (its ``tick`` and ``arrays``), then put it into the join (lockstep) or the
        latest inputs (realtime). Returns the wall time it was taken at, or None if it was rejected."""
        if not self.check(name, msg.tick, **arrays):
            return None
        now = time.monotonic()
        (self.join if self.lockstep else self.latest).put(name, msg.tick, msg, now)
        return now

    def health(self, stale: Mapping[str, tuple[bool, str]], rejected_in_period: float) -> tuple[list, list]:
        """(errors, warnings) for the node's diagnostics: ``stale[input] = (is_error, message)`` for each
        tripped input, plus a warning when inputs were rejected in the last period."""
        errors: list[str] = []
        warnings: list[str] = []
        for name, (is_error, text) in stale.items():
            if self.tripped(name):
                (errors if is_error else warnings).append(text)
        if rejected_in_period:
            warnings.append(f"{int(rejected_in_period)} input(s) rejected in the last period")
        return errors, warnings

    def report(self, clock_mode: str, stats: "LoopStats", counters: Mapping, stale: Mapping[str, tuple[bool, str]],
               extra: Mapping | None = None) -> tuple[int, str, dict]:
        """The node's 1 Hz diagnostics (``DiagnosticsTask`` provider): (level, message, values) with the
        clock, the loop counters, the node's ``counters``, every guard's and watchdog's counters,
        ``extra`` and the tick rate over the last period; the level from ``health(stale, ...)``."""
        p = self._period
        p.begin(time.monotonic())
        vals = {"clock": clock_mode, **stats.counters(), **counters, **self.counters(), **(extra or {})}
        vals["rate_hz"] = p.rate("ticks", stats.ticks)
        errors, warnings = self.health(stale, p.delta("rejected", self.rejected_total()))
        return (*level_of(errors, warnings), vals)

    def set_timeouts(self, lockstep_timeout: float, realtime_timeouts: Mapping[str, float]) -> None:
        if self.lockstep:
            for n in self.join.names:
                self.join.set_timeout(n, lockstep_timeout)
        else:
            for n, t in realtime_timeouts.items():
                self.latest.set_timeout(n, t)

    def tripped(self, name: str) -> bool:
        return (self.join or self.latest).tripped(name)

    def _poll(self) -> None:
        now = time.monotonic()
        if not self.lockstep:           # realtime: refresh every watchdog, so diagnostics see a dead input
            for n in self.latest.names:
                self.latest.stale(n, now)
        if self._on_poll is not None:
            self._on_poll(now)

    def rejected_total(self) -> int:
        return sum(g.rejected_total for g in self.guards.values())

    def counters(self) -> dict:
        out: dict = {}
        for g in self.guards.values():
            out.update(g.counters())
        out.update((self.join or self.latest).counters())
        return out


class LoopStats:
    """Computed ticks and overruns (a cycle longer than dt of wall time), from the node's own
    perf_counter readings around its compute."""

    def __init__(self, dt: float):
        self.dt = float(dt)
        self.ticks = 0
        self.overruns = 0
        self.max_cycle = 0.0

    def record(self, t0: float) -> None:
        el = time.perf_counter() - t0
        self.ticks += 1
        if el > self.dt:
            self.overruns += 1
        if el > self.max_cycle:
            self.max_cycle = el

    def counters(self) -> dict:
        return {"ticks": self.ticks, "overruns": self.overruns, "max_cycle_ms": 1e3 * self.max_cycle}


__all__ = ["ACCEL_MAX", "CHI_MAX", "DCHI_MAX", "DDCHI_MAX", "LOCKSTEP_TIMEOUT", "LoopStats", "Q_MAX", "REASONS",
           "REALTIME_TIMEOUT", "SupervisedInputs", "TAU_MAX", "U_MAX", "WRENCH_MAX", "make_guard"]
