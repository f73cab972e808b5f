"""Position sensor of the paper's "Simulation Environment": q measured at 1 kHz with additive noise.

y_k = q(t_k) + n_k, n_k ~ Normal(mean, std^2) i.i.d. per component and tick (mean 1e-3, std 5e-3 in
m or rad, `sensors:` of the parameter file). Velocities and accelerations are not measured.
The noise comes only from the ``numpy.random.Generator`` handed in; one (8,) draw per tick, whether or
not the measurement is read, so the random stream does not depend on how often ``measure`` is called.
"""
from __future__ import annotations

import numpy as np


class PositionSensor:
    """Additive Gaussian noise on the generalized coordinates.

    Args:
        mean: noise mean [m or rad] (scalar or (n,)).
        std: noise standard deviation [m or rad] (scalar or (n,)), >= 0.
        rng: seeded ``numpy.random.Generator``; may be None only if the noise is off (std == 0).
        n: number of measured coordinates (8).
    """

    def __init__(self, mean: float | np.ndarray, std: float | np.ndarray,
                 rng: np.random.Generator | None, n: int = 8) -> None:
        self.n: int = int(n)
        self.mean: np.ndarray = np.array(np.broadcast_to(np.asarray(mean, dtype=float), (n,)))
        self.std: np.ndarray = np.array(np.broadcast_to(np.asarray(std, dtype=float), (n,)))
        if not (np.all(np.isfinite(self.mean)) and np.all(np.isfinite(self.std)) and np.all(self.std >= 0)):
            raise ValueError(f'sensor noise mean {mean!r} / std {std!r}: must be finite, std >= 0')
        self.random: bool = bool(np.any(self.std > 0.0))
        if self.random and not isinstance(rng, np.random.Generator):
            raise ValueError('sensor noise is on (std > 0): a numpy.random.Generator must be handed in')
        self.rng: np.random.Generator | None = rng
        self._z = np.zeros(n)
        self.noise: np.ndarray = self.mean.copy()
        """(n,) noise sample of the current tick [m or rad]."""

    def draw(self) -> None:
        """Draw the noise of a new tick (called once per tick by the plant)."""
        if self.random:
            self.rng.standard_normal(out=self._z)  # type: ignore[union-attr]
            np.multiply(self._z, self.std, out=self.noise)
            self.noise += self.mean

    def measure(self, q: np.ndarray) -> np.ndarray:
        """y = q + noise (fresh (n,) array)."""
        return q + self.noise
