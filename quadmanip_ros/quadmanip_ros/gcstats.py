"""Python's cyclic garbage collector in a node process's loop (``QUADMANIP_GC``; docs/performance.md,
"Session 18").

A node process holds ~135,000 objects the collector tracks when its loop starts (numpy, scipy,
Pinocchio, numba, rclpy, the cores). A collection runs in the thread whose allocation crossed a
threshold, so in the loop it is a stall in the middle of a tick, and a full one traverses all of
those objects: 59-77 ms here. The loops free what they make by reference counting: in `aircraft`
and `processes` they trigger no collection, or one in a run (5-20 s, lockstep and realtime). In
`single` in lockstep, the messages in flight cross the youngest generation's threshold (between
snapshots, the object counts moved only in messages and their headers): ~15 collections per sim
second, and a full one every 10-30 s of sim time.

Policies, applied once by :func:`quadmanip_ros.spin.run_nodes` right before the loop (and before
SCHED_FIFO; the collection takes ~60-80 ms):

- ``freeze`` (default): ``gc.collect()``, then ``gc.freeze()``. What start-up left alive moves to the
  permanent generation, and a full collection in the loop then traverses only what the loop made
  (0.3 ms instead of 59 ms). Objects made later are collected as usual, so a cycle made in the loop
  is still freed.
- ``default``: Python's own behaviour.

:class:`GcStats` counts the loop's collections either way. ``run_nodes`` prints them at the end
(``GC {...}``), so a loop that starts keeping containers per tick shows up there.

This module imports no rclpy.
"""
from __future__ import annotations

import gc
import os
import time
from dataclasses import dataclass, field

ENV_GC = "QUADMANIP_GC"
POLICIES = ("freeze", "default")
DEFAULT_POLICY = "freeze"


class GcPolicyError(ValueError):
    """A ``QUADMANIP_GC`` value that is not a known policy."""


def policy_from_env(env=None) -> str:
    """The policy ``QUADMANIP_GC`` names (empty or unset: :data:`DEFAULT_POLICY`)."""
    value = (os.environ if env is None else env).get(ENV_GC, "") or DEFAULT_POLICY
    if value not in POLICIES:
        raise GcPolicyError(f"{ENV_GC}={value!r}: must be one of {', '.join(POLICIES)}")
    return value


def apply(policy: str) -> dict:
    """Apply ``policy`` in this process, once, before its loop: ``freeze`` collects, then moves
    everything alive to the permanent generation (``gc.freeze``), which no later collection
    traverses; ``default`` changes nothing. Returns the policy, the objects frozen and the ms taken."""
    if policy not in POLICIES:
        raise GcPolicyError(f"GC policy {policy!r}: must be one of {', '.join(POLICIES)}")
    t0 = time.perf_counter()
    if policy == "freeze":
        gc.collect()
        gc.freeze()
    return {"policy": policy, "frozen": gc.get_freeze_count(), "ms": round((time.perf_counter() - t0) * 1e3, 2)}


@dataclass
class _Generation:
    collections: int = 0
    collected: int = 0          # unreachable objects freed (cycles)
    total_s: float = 0.0
    max_s: float = 0.0
    over_1ms: int = 0


@dataclass
class GcStats:
    """The collections of this process from :meth:`start` to :meth:`stop`, per generation: count,
    objects freed, total and longest pause (ms), and how many took more than 1 ms. A callback of the
    collector: its cost is two clock reads a collection, nothing between collections."""

    generations: list[_Generation] = field(default_factory=lambda: [_Generation() for _ in range(3)])
    _t0: float = 0.0
    _gen: int = 0
    _on: bool = False

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gen = info["generation"]
            self._t0 = time.perf_counter()
            return
        dt = time.perf_counter() - self._t0
        g = self.generations[self._gen]
        g.collections += 1
        g.collected += info.get("collected", 0)
        g.total_s += dt
        g.max_s = max(g.max_s, dt)
        g.over_1ms += dt > 1e-3

    def start(self) -> "GcStats":
        if not self._on:
            gc.callbacks.append(self._callback)
            self._on = True
        return self

    def stop(self) -> None:
        if self._on:
            gc.callbacks.remove(self._callback)
            self._on = False

    def describe(self) -> dict:
        """{generation: {collections, collected, total_ms, max_ms, over_1ms}}, generations "0".."2"."""
        return {str(i): {"collections": g.collections, "collected": g.collected,
                         "total_ms": round(g.total_s * 1e3, 3), "max_ms": round(g.max_s * 1e3, 3),
                         "over_1ms": g.over_1ms}
                for i, g in enumerate(self.generations)}
