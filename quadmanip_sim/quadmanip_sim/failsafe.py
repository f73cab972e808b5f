"""What the simulated actuators do when the actuator command is stale (no rclpy, no clock).

Policy (docs/integration.md, "Failsafe chain"): once the plant's command watchdog has tripped at tick
k0, the last command received is held for ``hold_time`` seconds of sim time (ticks k0 .. k0 + n - 1,
n = round(hold_time / dt)); from then on the *nominal hover input of the current configuration* is
applied: the command u that balances gravity at rest, for the nominal model (the actuators know
nothing of the scenario's model errors), at the plant's configuration at that moment with the base
levelled (theta = phi = 0): least squares B(q_h) u = G(q_h). It is computed once, when the hover
phase begins. A command for the current tick re-arms it (``rearm``); the counters stay.
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

MODES = ("ok", "hold", "hover")
DEFAULT_COMMAND_HOLD = 0.02   # [s] default of the plant node's `command_hold` (docs/deviations.md, "Failsafe")


def nominal_hover_input(input_map: Any, dynamics: Any, q: np.ndarray) -> np.ndarray:
    """u (6,) holding the nominal model at rest at q with the base levelled (q[4] = q[5] = 0)."""
    qh = np.array(q, dtype=float)
    qh[4:6] = 0.0
    u, *_ = np.linalg.lstsq(input_map.B(qh), dynamics.gravity(qh), rcond=None)
    return u


class CommandFailsafe:
    """Hold the last command for ``hold_time`` [s], then the hover input ``hover(q) -> u``."""

    def __init__(self, hold_time: float, dt: float, hover: Callable[[np.ndarray], np.ndarray]):
        if not (math.isfinite(hold_time) and hold_time >= 0.0):
            raise ValueError(f"command_hold = {hold_time!r}: must be finite and >= 0 [s]")
        self.dt = float(dt)
        self.hold_ticks = int(round(hold_time / self.dt))
        self._hover = hover
        self.active = False
        self.mode = "ok"
        self.trips = 0
        self.trip_tick: int | None = None
        self.u_hold = np.zeros(6)
        self.u_hover: np.ndarray | None = None
        self.hold_ticks_applied = 0
        self.hover_ticks_applied = 0

    def set_hold_time(self, hold_time: float) -> None:
        self.hold_ticks = int(round(float(hold_time) / self.dt))

    def trip(self, tick: int, u_last: np.ndarray) -> None:
        if self.active:
            return
        self.active = True
        self.mode = "hold"
        self.trips += 1
        self.trip_tick = int(tick)
        self.u_hold[:] = u_last
        self.u_hover = None

    def rearm(self) -> None:
        self.active = False
        self.mode = "ok"

    def command(self, tick: int, q: np.ndarray) -> np.ndarray:
        """The command to apply at ``tick`` while active (``q``: the plant's configuration)."""
        if int(tick) - self.trip_tick < self.hold_ticks:
            self.hold_ticks_applied += 1
            return self.u_hold
        if self.u_hover is None:
            self.u_hover = np.asarray(self._hover(q), dtype=float)
            self.mode = "hover"
        self.hover_ticks_applied += 1
        return self.u_hover

    def counters(self) -> dict:
        return {"failsafe.active": self.active, "failsafe.mode": self.mode, "failsafe.trips": self.trips,
                "failsafe.hold_ticks": self.hold_ticks_applied, "failsafe.hover_ticks": self.hover_ticks_applied}
