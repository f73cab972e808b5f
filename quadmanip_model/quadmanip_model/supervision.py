"""Input hygiene and watchdogs shared by every block (no rclpy, no clock: times are handed in).

`InputGuard` is the NaN / magnitude / ordering policy of one input stream (after ros2_controllers'
"reject and keep the last good value" and PX4's offboard "proof of life"): a message is accepted only
if every array is finite, within its absolute bound, and its tick is newer than the last accepted one;
each refusal is counted by reason so that diagnostics (and the fuzz tests) can check the totals.

`Watchdog` is a latched timeout on the age of the last good input: ``expired(now)`` turns true once
``now - last_feed > timeout`` and stays true (``tripped``) until the input is fed again; every trip is
counted. Time may be sim seconds (tick * dt, lockstep) or wall seconds (realtime); the caller chooses.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

REASONS = ("nonfinite", "magnitude", "out_of_order")


@dataclass
class InputGuard:
    """Checks one input stream. ``limits`` maps an array name to its absolute bound (inf: finiteness only).

    ``check(tick, name=array, ...) -> None | reason``: None when accepted. Ticks must increase strictly
    (a repeated or older tick is ``out_of_order``); a message without a tick passes ``tick=None``.
    """

    name: str
    limits: Mapping[str, float] = field(default_factory=dict)
    received: int = 0
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: {r: 0 for r in REASONS})
    last_tick: int | None = None
    last_reason: str = ""

    def check(self, tick: int | None, **arrays) -> str | None:
        self.received += 1
        reason = None
        for key, value in arrays.items():
            a = np.asarray(value, dtype=float)
            if not np.all(np.isfinite(a)):
                reason = "nonfinite"
                break
            bound = self.limits.get(key, math.inf)
            if a.size and float(np.max(np.abs(a))) > bound:
                reason = "magnitude"
                break
        if reason is None and tick is not None and self.last_tick is not None and tick <= self.last_tick:
            reason = "out_of_order"
        if reason is not None:
            self.rejected[reason] += 1
            self.last_reason = f"{reason} (tick {tick})"
            return reason
        if tick is not None:
            self.last_tick = int(tick)
        self.accepted += 1
        return None

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def counters(self) -> dict[str, int]:
        """Flat counters for diagnostics: ``<name>.received``, ``<name>.rejected.<reason>``, ..."""
        out = {f"{self.name}.received": self.received, f"{self.name}.accepted": self.accepted}
        out.update({f"{self.name}.rejected.{r}": n for r, n in self.rejected.items()})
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

    def expired(self, now: float) -> bool:
        if self.timeout <= 0 or self.last_feed is None:
            return False
        if not self.tripped and now - self.last_feed > self.timeout:
            self.tripped = True
            self.trips += 1
        return self.tripped

    def age(self, now: float) -> float:
        return math.inf if self.last_feed is None else float(now) - self.last_feed

    def counters(self) -> dict[str, int | bool]:
        return {f"{self.name}.stale": self.tripped, f"{self.name}.trips": self.trips}
