"""Input hygiene and watchdogs shared by every block (no rclpy, no clock: times are handed in).

`InputGuard` is the NaN / magnitude / workspace / ordering policy of one input stream (after
ros2_controllers' "reject and keep the last good value" and PX4's offboard "proof of life"): a message
is accepted only if every array is finite, within its absolute bound (and, where a box is given,
inside it), and its tick is newer than the last accepted one but not absurdly far ahead; each refusal
is counted by reason so that diagnostics (and the fuzz tests) can check the totals.

`Watchdog` is a latched timeout on the age of the last good input: ``expired(now)`` turns true once
``now - last_feed > timeout`` and stays true (``tripped``) until the input is fed again; every trip is
counted. Time may be sim seconds (tick * dt) or wall seconds; the caller chooses.

`LatchedJoin` is the lockstep tick join with one latched watchdog per input (docs/integration.md,
"Failsafe chain"): tick k is released when all its inputs are present; an input the join has waited
for longer than its timeout (wall time, counted from the moment the tick was otherwise waiting) is
tripped, and from then on ticks are released *without* it at once (``None`` in its place), so a
dead producer costs one timeout, not one per tick. Any accepted message of that input re-arms it.

`LatestInputs` is the realtime counterpart: the newest accepted message of each input and the age
of it (watchdog on wall time).

Status bits (``STATUS_*``) are the flags of the loop messages (docs/interfaces.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from .compiled import GUARD_REASONS, guard_code

REASONS = ("nonfinite", "magnitude", "workspace", "out_of_order", "tick_jump")

# Status bits of JointAccelCommand / ActuatorCommand / DObOutput (docs/interfaces.md)
STATUS_HOLD = 1                 # holding the last safe output (bad input, or the measurement is stale)
STATUS_FAILSAFE_HOLD = 2        # DOb position hold: the joint-acceleration command is stale
STATUS_DAMPED = 4               # damped Jacobian inverse active
STATUS_ESTIMATE_STALE = 8       # contact-wrench estimate stale: zero wrench used (degraded)
STATUS_MEASUREMENT_STALE = 16   # measurement stale (watchdog): the last command is held
STATUS_REFERENCE_STALE = 32     # reference stale or rejected: the last good pose is held (degraded)
#: bits of the joint-acceleration command that the DOb carries into its ActuatorCommand / DObOutput
STATUS_PROPAGATED = STATUS_DAMPED | STATUS_ESTIMATE_STALE | STATUS_MEASUREMENT_STALE | STATUS_REFERENCE_STALE

#: default bound on a forward tick jump (100 s at 1 kHz) and the resynchronisation length
MAX_TICK_STEP = 100_000
RESYNC_AFTER = 200


@dataclass
class InputGuard:
    """Checks one input stream.

    ``limits`` maps an array name to its absolute bound (inf: finiteness only); ``boxes`` maps an
    array name to ``(lo, hi)`` applied to its first ``len(lo)`` elements (reason ``workspace``).

    ``check(tick, name=array, ...) -> None | reason``: None when accepted. Ticks must increase strictly
    (a repeated or older tick is ``out_of_order``) and may not jump ahead by more than
    ``max_tick_step`` or beyond ``max_tick`` when the caller knows the newest possible tick
    (``tick_jump``); a message without a tick passes ``tick=None``. A stream that restarted (e.g. a
    new publisher counting from 0) is accepted again after ``resync_after`` consecutive messages
    whose ticks are consistent among themselves (counted in ``resyncs``); 0 disables that.
    """

    name: str
    limits: Mapping[str, float] = field(default_factory=dict)
    boxes: Mapping[str, tuple] = field(default_factory=dict)
    max_tick_step: int | None = None
    resync_after: int = 0
    received: int = 0
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    last_tick: int | None = None
    last_reason: str = ""
    resyncs: int = 0
    _cand_tick: int | None = None
    _cand_count: int = 0

    def __post_init__(self) -> None:
        # the reasons this guard can give (diagnostics always list all of REASONS, see counters())
        for r in ("nonfinite", "magnitude", "out_of_order"):
            self.rejected.setdefault(r, 0)
        if self.boxes:
            self.rejected.setdefault("workspace", 0)
        if self.max_tick_step is not None:
            self.rejected.setdefault("tick_jump", 0)
        self._boxes = {k: (np.asarray(lo, dtype=float).ravel(), np.asarray(hi, dtype=float).ravel())
                       for k, (lo, hi) in dict(self.boxes).items()}
        for k, (lo, hi) in self._boxes.items():
            if lo.shape != hi.shape or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
                raise ValueError(f"InputGuard {self.name}: box {k!r} needs finite lo < hi of one length, got {lo}, {hi}")

    def set_box(self, key: str, lo, hi) -> None:
        lo, hi = np.asarray(lo, dtype=float).ravel(), np.asarray(hi, dtype=float).ravel()
        if lo.shape != hi.shape or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(f"InputGuard {self.name}: box {key!r} needs finite lo < hi of one length, got {lo}, {hi}")
        self._boxes[key] = (lo, hi)
        self.rejected.setdefault("workspace", 0)

    def _array_reason(self, arrays: dict) -> str | None:
        limits, boxes = self.limits, self._boxes
        for key, value in arrays.items():
            box = boxes.get(key)
            # one compiled call when it can (a 1-D float64 array, the kernels enabled): the same
            # verdict as the checks below, in their order (quadmanip_model.compiled.guard_code)
            code = guard_code(value, limits.get(key, math.inf), box)
            if code is not None:
                if code:
                    return GUARD_REASONS[code]
                continue
            a = value if type(value) is np.ndarray and value.dtype == np.float64 else np.asarray(value, dtype=float)
            bound = limits.get(key, math.inf)
            if box is None and a.size:
                # fast path (one reduction): a NaN peak fails `<=`, an infinite one fails `< inf`;
                # anything that fails goes through the exact checks below for its reason
                peak = float(np.abs(a).max())
                if peak <= bound and peak < math.inf:
                    continue
            if not np.isfinite(a).all():
                return "nonfinite"
            if a.size and float(np.abs(a).max()) > bound:
                return "magnitude"
            if box is not None:
                lo, hi = box
                part = a.ravel()[:lo.size]
                if np.any(part < lo) or np.any(part > hi):
                    return "workspace"
        return None

    def check(self, tick: int | None, max_tick: int | None = None, **arrays) -> str | None:
        self.received += 1
        reason = self._array_reason(arrays)
        if reason is None and tick is not None:
            tick = int(tick)
            last = self.last_tick
            if last is not None and tick <= last:
                reason = "out_of_order"
            elif (max_tick is not None and tick > max_tick) or (
                    last is not None and self.max_tick_step is not None and tick - last > self.max_tick_step):
                reason = "tick_jump"
            if reason is not None and self._resync(tick):
                reason = None
                self.resyncs += 1
        if reason is not None:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            self.last_reason = f"{reason} (tick {tick})"
            return reason
        if tick is not None:
            self.last_tick = tick
        self._cand_tick, self._cand_count = None, 0
        self.accepted += 1
        return None

    def _resync(self, tick: int) -> bool:
        """Count a tick-rejected but otherwise valid message towards a resynchronisation."""
        if self.resync_after <= 0:
            return False
        c = self._cand_tick
        step = self.max_tick_step if self.max_tick_step is not None else math.inf
        if c is not None and 0 < tick - c <= step:
            self._cand_count += 1
        else:
            self._cand_count = 1
        self._cand_tick = tick
        return self._cand_count >= self.resync_after

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def counters(self) -> dict[str, int]:
        """Flat counters for diagnostics: ``<name>.received``, ``<name>.rejected.<reason>``, ..."""
        out = {f"{self.name}.received": self.received, f"{self.name}.accepted": self.accepted}
        out.update({f"{self.name}.rejected.{r}": self.rejected.get(r, 0) for r in REASONS})
        if self.resyncs:
            out[f"{self.name}.resyncs"] = self.resyncs
        return out


@dataclass
class Watchdog:
    """Latched timeout [s] on the age of the last good input. ``timeout <= 0`` disables it."""

    name: str
    timeout: float
    last_feed: float | None = None
    tripped: bool = False
    trips: int = 0

    def __post_init__(self) -> None:
        if not math.isfinite(self.timeout):
            raise ValueError(f"watchdog {self.name}: timeout {self.timeout!r} must be finite (<= 0 disables)")

    def feed(self, now: float) -> None:
        self.last_feed = float(now)
        self.tripped = False

    def start(self, now: float) -> None:
        """Arm without an input yet (the timeout counts from ``now``)."""
        if self.last_feed is None:
            self.last_feed = float(now)

    def expired(self, now: float, since: float | None = None) -> bool:
        """True once the input is older than the timeout. ``since``: count from there at the earliest
        (the moment a consumer started to wait for it), so that idle time before does not count."""
        if self.timeout <= 0:
            return False
        ref = self.last_feed
        if since is not None:
            ref = since if ref is None else max(ref, since)
        if ref is None:
            return False
        if not self.tripped and now - ref > self.timeout:
            self.tripped = True
            self.trips += 1
        return self.tripped

    def age(self, now: float) -> float:
        return math.inf if self.last_feed is None else float(now) - self.last_feed

    def counters(self) -> dict[str, int | bool]:
        return {f"{self.name}.stale": self.tripped, f"{self.name}.trips": self.trips}


class LatchedJoin:
    """Lockstep join by tick with one latched watchdog per input.

    ``offsets[name]``: which tick of that input tick k needs (0 the same, -1 the previous; a needed
    tick < 0 is ``None``, as in `quadmanip_ros.tickbuffer.TickJoin`). ``timeouts[name]`` [s]: how long
    tick k may wait for that input once the tick is otherwise waiting (at least one of its inputs
    present). With no trip the releases are exactly those of ``TickJoin`` (same ticks, same order,
    same messages), so a healthy lockstep run stays bit-identical.

    ``ready(now)`` yields ``(k, got, stale)``: ``got[name]`` the message or None, ``stale`` the
    frozenset of inputs released as absent (tripped). A tick is never released with no input at all.
    ``stall`` [s]: if ``ready`` was not called for that long (the process itself was not scheduled),
    nothing is tripped in that call, so that messages already queued are seen first.
    """

    def __init__(self, names: Sequence[str], timeouts: Mapping[str, float], offsets: Mapping[str, int] | None = None,
                 max_pending: int = 4000, stall: float = 0.25):
        self.names = tuple(names)
        self.offsets = {n: int((offsets or {}).get(n, 0)) for n in self.names}
        self._slots: dict[str, dict[int, Any]] = {n: {} for n in self.names}
        self.watchdogs = {n: Watchdog(n, float(timeouts[n])) for n in self.names}
        self.next_tick = 0
        self.max_pending = max_pending
        self.stall = float(stall)
        self.dropped_stale = 0
        self.released_without = {n: 0 for n in self.names}
        self._blocked_tick: int | None = None
        self._blocked_since = 0.0
        self._last_eval: float | None = None
        self.finished = False

    def set_timeout(self, name: str, timeout: float) -> None:
        self.watchdogs[name].timeout = float(timeout)

    def finish(self) -> None:
        """The producer of the run's clock has ended it: from now on a tick is released only complete
        (no input will come for the ticks beyond the end; releasing them by timeout would publish
        outputs for ticks that never happen)."""
        self.finished = True

    def put(self, name: str, tick: int, msg: Any, now: float) -> None:
        """An accepted message (already through its InputGuard). It re-arms a tripped input."""
        self.watchdogs[name].feed(now)
        if tick < self.next_tick + self.offsets[name]:
            self.dropped_stale += 1     # a tick already released: too late to matter
            return
        slot = self._slots[name]
        slot[tick] = msg
        if len(slot) > self.max_pending:
            slot.pop(min(slot))

    def ready(self, now: float) -> Iterator[tuple[int, dict, frozenset]]:
        stalled = self._last_eval is not None and now - self._last_eval > self.stall
        self._last_eval = now
        while True:
            k = self.next_tick
            got: dict[str, Any] = {}
            stale: list[str] = []
            missing: list[str] = []
            present = 0
            for n in self.names:
                need = k + self.offsets[n]
                if need < 0:
                    got[n] = None
                    continue
                slot = self._slots[n]
                if need in slot:
                    got[n] = slot[need]
                    present += 1
                elif self.watchdogs[n].tripped:
                    got[n] = None
                    stale.append(n)
                else:
                    missing.append(n)
            if present == 0:
                return
            if missing:
                if self.finished:
                    return
                if self._blocked_tick != k:
                    self._blocked_tick, self._blocked_since = k, now
                if stalled:
                    return
                for n in missing:
                    if not self.watchdogs[n].expired(now, since=self._blocked_since):
                        return
                for n in missing:
                    got[n] = None
                    stale.append(n)
            for n in self.names:
                self._slots[n].pop(k + self.offsets[n], None)
            for n in stale:
                self.released_without[n] += 1
            self.next_tick = k + 1
            yield k, got, frozenset(stale)

    def tripped(self, name: str) -> bool:
        return self.watchdogs[name].tripped

    def counters(self) -> dict[str, Any]:
        out: dict[str, Any] = {"late_inputs": self.dropped_stale}
        for n, wd in self.watchdogs.items():
            out.update(wd.counters())
            out[f"{n}.released_without"] = self.released_without[n]
        return out


class LatestInputs:
    """Realtime: the newest accepted message of each input, with a watchdog on its age.

    ``get(name, now)`` is the message, or None when there is none yet or it is older than the
    timeout (then the watchdog is tripped and counted). ``keep_by_tick`` names inputs of which the
    last few messages are kept by tick (``at(name, tick)``), to pair a command with its measurement.
    """

    def __init__(self, names: Sequence[str], timeouts: Mapping[str, float], keep_by_tick: Sequence[str] = (),
                 keep: int = 8):
        self.names = tuple(names)
        self.msgs: dict[str, Any] = {n: None for n in self.names}
        self.watchdogs = {n: Watchdog(n, float(timeouts[n])) for n in self.names}
        self._by_tick: dict[str, dict[int, Any]] = {n: {} for n in keep_by_tick}
        self._keep = keep

    def set_timeout(self, name: str, timeout: float) -> None:
        self.watchdogs[name].timeout = float(timeout)

    def start(self, now: float) -> None:
        for wd in self.watchdogs.values():
            wd.start(now)

    def put(self, name: str, tick: int, msg: Any, now: float) -> None:
        self.msgs[name] = msg
        self.watchdogs[name].feed(now)
        ring = self._by_tick.get(name)
        if ring is not None:
            ring[int(tick)] = msg
            if len(ring) > self._keep:
                ring.pop(min(ring))

    def stale(self, name: str, now: float) -> bool:
        return self.watchdogs[name].expired(now)

    def get(self, name: str, now: float):
        if self.watchdogs[name].expired(now):
            return None
        return self.msgs[name]

    def at(self, name: str, tick: int, now: float):
        """The message of ``name`` for ``tick`` if kept, else the newest one that is not stale."""
        m = self._by_tick[name].get(int(tick))
        return m if m is not None else self.get(name, now)

    def tripped(self, name: str) -> bool:
        return self.watchdogs[name].tripped

    def counters(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for wd in self.watchdogs.values():
            out.update(wd.counters())
        return out
