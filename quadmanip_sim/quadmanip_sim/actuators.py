"""Actuator model: saturation (counted, never silent) and scheduled losses (the paper's "10 % error on N").

u = [F1, F2, F3, F4, tau_m1, tau_m2] (rotor thrusts [N], servo torques [N m]), as in eq:dyn_gen.

The applied input is ``u_applied = scale * clip(u_command, lower, upper)``: the command is first clipped
to the physical range (rotor thrust in [thrust_min, thrust_max], servo torque in +-torque_max), then
multiplied per actuator by ``scale`` (1 nominal; 0.9 after the uncertainty step). ``B u_applied`` is
therefore ``(B diag(scale)) clip(u)``: with a scalar loss this is exactly ``B -> 0.9 B``.
"""
from __future__ import annotations

import numpy as np

from quadmanip_model.compiled import all_finite

NU: int = 6
"""Number of actuators."""


class Actuators:
    """Saturation with per-actuator clip counters, and a per-actuator effectiveness scale.

    Args:
        lower: (6,) lowest command that passes unchanged [N, N m].
        upper: (6,) highest command that passes unchanged [N, N m].

    Attributes:
        clip_low: (6,) int64, number of ticks each actuator was clipped at ``lower``.
        clip_high: (6,) int64, number of ticks each actuator was clipped at ``upper``.
        scale: (6,) effectiveness (losses), 1.0 nominal.
        u_command: (6,) last command as received; u_clipped: after saturation; u_applied: after losses.
    """

    def __init__(self, lower: np.ndarray, upper: np.ndarray) -> None:
        lo = np.asarray(lower, dtype=float).reshape(-1)
        hi = np.asarray(upper, dtype=float).reshape(-1)
        if lo.shape != (NU,) or hi.shape != (NU,):
            raise ValueError(f'actuator limits must have {NU} entries, got {lo.shape} and {hi.shape}')
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError(f'actuator limits must be finite with lower <= upper, got {lo} and {hi}')
        self.lower: np.ndarray = lo
        self.upper: np.ndarray = hi
        self.scale: np.ndarray = np.ones(NU)
        self.clip_low: np.ndarray = np.zeros(NU, dtype=np.int64)
        self.clip_high: np.ndarray = np.zeros(NU, dtype=np.int64)
        self.u_command: np.ndarray = np.zeros(NU)
        self.u_clipped: np.ndarray = np.zeros(NU)
        self.u_applied: np.ndarray = np.zeros(NU)
        self._mask = np.zeros(NU, dtype=bool)

    @property
    def clip_count(self) -> np.ndarray:
        """(6,) total clip count per actuator (low + high)."""
        return self.clip_low + self.clip_high

    def reset(self) -> None:
        """Zero the counters and the held input; nominal scale."""
        self.scale[:] = 1.0
        self.clip_low[:] = 0
        self.clip_high[:] = 0
        self.u_command[:] = 0.0
        self.u_clipped[:] = 0.0
        self.u_applied[:] = 0.0

    def set_scale(self, scale: float | np.ndarray) -> None:
        """Set the effectiveness (absolute, relative to the nominal actuators, not compounding)."""
        s = np.broadcast_to(np.asarray(scale, dtype=float), (NU,))
        if not (np.all(np.isfinite(s)) and np.all(s >= 0.0)):
            raise ValueError(f'actuator_scale = {scale!r}: must be finite and >= 0 (one value or {NU})')
        self.scale[:] = s

    def apply(self, u: np.ndarray) -> np.ndarray:
        """Latch command ``u`` (6,), clip it, count the clips, apply the losses; return ``u_applied``.

        Raises ValueError on a wrong shape or a non-finite entry (a NaN command is a bug upstream,
        never silently replaced).
        """
        u = self.checked(u)
        self.u_command[:] = u
        np.less(u, self.lower, out=self._mask)
        self.clip_low += self._mask
        np.greater(u, self.upper, out=self._mask)
        self.clip_high += self._mask
        np.clip(u, self.lower, self.upper, out=self.u_clipped)
        np.multiply(self.u_clipped, self.scale, out=self.u_applied)
        return self.u_applied

    @staticmethod
    def checked(u: np.ndarray) -> np.ndarray:
        """u as a C-contiguous float64 (6,) array; ValueError on a wrong shape or a non-finite entry."""
        u = np.ascontiguousarray(u, dtype=float)
        if u.shape != (NU,):
            raise ValueError(f'actuator command must have shape ({NU},), got {u.shape}')
        if not all_finite(u):
            raise ValueError(f'actuator command is not finite: {u}')
        return u

    def reapply_scale(self) -> None:
        """Recompute ``u_applied`` from the held (clipped) command after a change of ``scale``."""
        np.multiply(self.u_clipped, self.scale, out=self.u_applied)
