"""Lockstep input alignment: keep the newest message of each input per tick, release a tick when every
input of it has arrived. Deterministic whatever order the transport delivers them in. No rclpy."""
from __future__ import annotations

from typing import Any, Sequence


class TickJoin:
    """Join inputs by tick. `offsets[name]` = which tick of that input tick k needs (0: the same tick,
    -1: the previous one, e.g. the estimate from tick k-1). Inputs whose needed tick is < 0 are `None`."""

    def __init__(self, names: Sequence[str], offsets: dict[str, int] | None = None, max_pending: int = 4000):
        self.names = tuple(names)
        self.offsets = {n: (offsets or {}).get(n, 0) for n in self.names}
        self._slots: dict[str, dict[int, Any]] = {n: {} for n in self.names}
        self.next_tick = 0
        self.max_pending = max_pending
        self.dropped_stale = 0

    def put(self, name: str, tick: int, msg: Any) -> None:
        if tick < self.next_tick + self.offsets[name]:
            self.dropped_stale += 1  # a tick that has already been released: too late to matter
            return
        slot = self._slots[name]
        slot[tick] = msg
        if len(slot) > self.max_pending:
            slot.pop(min(slot))

    def ready(self):
        """Yield (tick, {name: msg}) for every consecutive tick whose inputs are all present."""
        while True:
            k = self.next_tick
            got = {}
            for n in self.names:
                need = k + self.offsets[n]
                if need < 0:
                    got[n] = None
                    continue
                slot = self._slots[n]
                if need not in slot:
                    return
                got[n] = slot[need]
            for n in self.names:
                self._slots[n].pop(k + self.offsets[n], None)
            self.next_tick = k + 1
            yield k, got
