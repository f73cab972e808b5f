"""Contact and wind models: eq:Tl, eq:Vwz, eq:Fw, eq:Fwxy (numpy only).

Sign conventions (docs/design.md): M ddq + C dq + G + tau_w + tau_l = B u.
- F_e (6,) is the wrench the end-effector exerts on the environment, in the chi_e layout
  [force along world x, y, z (N); moments conjugate to (psi_e, theta_e, phi_e) (N m)], so that
  tau_l = J_chi^T F_e and F_e . dchi_e = tau_l . dq.
- tau_w = -(generalized wind force on the base); the wind pushes the base CoM with
  F_w = [F_wx, F_wy, 0] (world).
"""
from __future__ import annotations

import math
from typing import Optional, Union

import numpy as np

from .params import EnvironmentParams, ParameterError, WindParams

__all__ = ['LinearContact', 'SurfaceContact', 'NoContact', 'make_contact', 'Wind',
           'contact_generalized']


def _nonneg_vector(key: str, value, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ParameterError(f'parameter {key!r} = {value!r}: must be a finite scalar or a list '
                             f'of {n} finite numbers >= 0')
    return arr.copy()


def _nonneg_scalar(key: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float('nan')
    if not math.isfinite(v) or v < 0:
        raise ParameterError(f'parameter {key!r} = {value!r}: must be a finite number >= 0')
    return v


def contact_generalized(J_chi: np.ndarray, F_e: np.ndarray) -> np.ndarray:
    """tau_l = J_chi^T F_e (8,) (eq:Tl)."""
    return J_chi.T @ F_e


class LinearContact:
    """eq:Tl everywhere: F_e = S_c chi_e + D_c dchi_e with diagonal S_c [N/m x3, N m/rad x3] and
    D_c [N s/m x3, N m s/rad x3]."""

    def __init__(self, stiffness, damping) -> None:
        self.set_parameters(stiffness, damping)
        self._F = np.empty(6)

    @classmethod
    def from_params(cls, env: EnvironmentParams) -> 'LinearContact':
        return cls(env.stiffness, env.damping)

    def set_parameters(self, stiffness, damping) -> None:
        """Change S_c, D_c diagonals (a scheduled change of the environment)."""
        self.stiffness = _nonneg_vector('environment.stiffness', stiffness, 6)
        self.damping = _nonneg_vector('environment.damping', damping, 6)

    def wrench(self, chi_e: np.ndarray, dchi_e: np.ndarray, out: Optional[np.ndarray] = None
               ) -> np.ndarray:
        """F_e (6,) = S_c chi_e + D_c dchi_e."""
        F = self._F if out is None else out
        np.multiply(self.stiffness, chi_e, out=F)
        F += self.damping * dchi_e
        return F.copy() if out is None else F


class NoContact:
    """No environment: F_e = 0."""

    def set_parameters(self, stiffness=None, damping=None) -> None:
        """Nothing to change."""

    def wrench(self, chi_e: np.ndarray, dchi_e: np.ndarray, out: Optional[np.ndarray] = None
               ) -> np.ndarray:
        if out is None:
            return np.zeros(6)
        out[:] = 0.0
        return out


class SurfaceContact:
    """Unilateral, frictionless plane through ``point`` (world, m) with outward unit ``normal``.

    Penetration depth delta = (point - p_e) . n [m] (> 0 inside), rate ddelta = -dp_e . n.
    While delta > 0 the surface pushes the end-effector out with F = k delta + d ddelta along n,
    clipped at F >= 0 (it never pulls). In the F_e layout (wrench of the end-effector ON the
    environment, chi_e coordinates): F_e = [-F n; 0, 0, 0] -- a pure force at p_e, no moments --
    so tau_l = J_chi^T F_e = J_p^T (-F n), J_p = dp_e/dq = J_chi[0:3], as for LinearContact.
    """

    def __init__(self, point, normal, stiffness: float, damping: float) -> None:
        p = np.asarray(point, dtype=np.float64)
        n = np.asarray(normal, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ParameterError(f'parameter environment.surface.point = {point!r}: must be a list '
                                 'of 3 finite numbers [m]')
        norm = float(np.linalg.norm(n)) if n.shape == (3,) else 0.0
        if not (math.isfinite(norm) and norm > 1e-9):
            raise ParameterError(f'parameter environment.surface.normal = {normal!r}: must be a '
                                 'finite non-zero 3-vector')
        self.point = p.copy()
        self.normal = n / norm
        self.set_parameters(stiffness, damping)

    @classmethod
    def from_params(cls, env: EnvironmentParams) -> 'SurfaceContact':
        s = env.surface
        if s is None:
            raise ParameterError("parameter section 'environment.surface' is missing: required "
                                 "for a surface contact")
        return cls(s.point, s.normal, s.stiffness, s.damping)

    def set_parameters(self, stiffness: float, damping: float) -> None:
        """Change the normal stiffness [N/m] and damping [N s/m] (e.g. at a scheduled time)."""
        self.stiffness = _nonneg_scalar('environment.surface.stiffness', stiffness)
        self.damping = _nonneg_scalar('environment.surface.damping', damping)

    def penetration(self, p_e: np.ndarray) -> float:
        """delta [m] (> 0 while inside the surface)."""
        n, p0 = self.normal, self.point
        return (p0[0] - p_e[0]) * n[0] + (p0[1] - p_e[1]) * n[1] + (p0[2] - p_e[2]) * n[2]

    def normal_force(self, chi_e: np.ndarray, dchi_e: np.ndarray) -> float:
        """F >= 0 [N]: push of the surface on the end-effector along the normal."""
        delta = self.penetration(chi_e)
        if delta <= 0.0:
            return 0.0
        n = self.normal
        rate = -(dchi_e[0] * n[0] + dchi_e[1] * n[1] + dchi_e[2] * n[2])
        return max(0.0, self.stiffness * delta + self.damping * rate)

    def wrench(self, chi_e: np.ndarray, dchi_e: np.ndarray, out: Optional[np.ndarray] = None
               ) -> np.ndarray:
        """F_e (6,) = [-F n; 0, 0, 0] (see the class docstring)."""
        F = np.zeros(6) if out is None else out
        f = self.normal_force(chi_e, dchi_e)
        F[0:3] = -f * self.normal
        F[3:6] = 0.0
        return F


def make_contact(env: EnvironmentParams) -> Union[LinearContact, SurfaceContact, NoContact]:
    """The contact model named by ``environment.kind``."""
    if env.kind == 'linear':
        return LinearContact.from_params(env)
    if env.kind == 'surface':
        return SurfaceContact.from_params(env)
    return NoContact()


class Wind:
    """Wind on the base (eq:Vwz, eq:Fw, eq:Fwxy); zero when ``wind.enabled`` is false."""

    def __init__(self, wind: WindParams) -> None:
        self.params = wind
        self._coeff = np.asarray(wind.coefficients, dtype=np.float64).copy()

    def coefficients(self) -> np.ndarray:
        """[f_wx1, f_wx2, f_wy1, f_wy2] [N/m^2] of eq:Fwxy."""
        return self._coeff.copy()

    def speed(self, z: float) -> float:
        """V_wz = V_wz0 z / z0 [m/s] (eq:Vwz)."""
        p = self.params
        return p.reference_speed * z / p.reference_altitude

    def pressure_force(self, z: float, area: float) -> float:
        """F_w = 0.61 A_e V_wz^2 [N] (eq:Fw)."""
        return 0.61 * area * self.speed(z) ** 2

    def force_basis(self, q: np.ndarray) -> np.ndarray:
        """(3,4) Y with F_w = Y [f_wx1, f_wx2, f_wy1, f_wy2] (eq:Fwxy)."""
        z2 = q[2] * q[2]
        Y = np.zeros((3, 4))
        Y[0, 0] = z2 * math.sin(q[4])
        Y[0, 1] = z2 * math.cos(q[4])
        Y[1, 2] = z2 * math.sin(q[5])
        Y[1, 3] = z2 * math.cos(q[5])
        return Y

    def force(self, q: np.ndarray) -> np.ndarray:
        """F_w = [F_wx, F_wy, 0] [N] on the base CoM, world frame (eq:Fwxy)."""
        f = self._coeff
        z2 = q[2] * q[2]
        st, ct = math.sin(q[4]), math.cos(q[4])
        sp, cp = math.sin(q[5]), math.cos(q[5])
        return np.array([z2 * (f[0] * st + f[1] * ct), z2 * (f[2] * sp + f[3] * cp), 0.0])

    def generalized(self, q: np.ndarray) -> np.ndarray:
        """tau_w (8,) = -[F_w; 0] (the term on the left of eq:dyn_gen)."""
        out = np.zeros(8)
        out[0:3] = -self.force(q)
        return out
