"""End-effector reference trajectories ("Simulation Results": circular helix for the position,
quintic polynomials for the orientation) and a validator for external references.

:class:`HelixQuinticReference` -- ``sample(t) -> (chi_r, dchi_r, ddchi_r)`` (6,) each, analytic:

* position: a circular helix that starts at the start pose p0 at rest,
  p(t) = p0 + [R (cos phi - 1), R sin phi, h phi / (2 pi)] (counter-clockwise seen from above, centre
  p0 - [R, 0, 0]), with the phase phi(t) = omega tau(t), omega = 2 pi / period. The time warp
  tau(t) ramps the angular speed up and down with the quintic smoothstep S(u) = 10u^3 - 15u^4 + 6u^5
  over ``ramp_time`` (speed, acceleration and jerk are continuous; the reference starts and ends
  at rest), so that the total angle is 2 pi turns;
* orientation [psi_e, theta_e, phi_e] = start orientation + offsets through waypoints (t_i, offset_i),
  each segment a rest-to-rest quintic polynomial (zero rate and acceleration at every waypoint).

The numbers are a scenario's ``reference:`` section (plain dict); :data:`DEFAULT_REFERENCE` documents
the defaults chosen for this 1.2 kg vehicle (docs/deviations.md): radius 0.15 m, climb 0.1 m per turn,
10 s per turn, two turns, 3 s ramps, starting 1 s after t = 0 -> peak speed 0.094 m/s and centripetal
acceleration 0.059 m/s^2 (tilt ~6 mrad), end at t = 24 s; orientation offsets up to 0.3 rad in yaw and
0.15-0.2 rad in pitch/roll (joints within +-0.4 rad), 4 s segments.

:class:`ReferenceValidator` -- gate for an external reference: finite, inside a workspace box, bounded
rates, accelerations and jumps; a rejected sample is counted and the last good pose is held (zero
rate and acceleration).
"""
from __future__ import annotations

import copy
import math
from typing import Any, Mapping, Optional, Sequence, Tuple

import numpy as np

from quadmanip_model import compiled
from quadmanip_model.compiled import all_finite

from . import compiled_reference

if compiled.enabled():
    # the engine and reference_node build the reference at the first tick (its start pose is the first
    # measurement): load the kernel at import, so the construction's warm-up call costs ~µs, not ms
    compiled_reference.warm()

__all__ = ['DEFAULT_REFERENCE', 'HelixQuinticReference', 'ReferenceValidator', 'smoothstep5',
           'reference_from_scenario']

DEFAULT_REFERENCE: dict = {
    'kind': 'helix_quintic',
    'start_time': 1.0,          # [s] the start pose is held before
    'helix': {
        'radius': 0.15,         # R [m]
        'pitch': 0.10,          # h [m] climb per turn
        'period': 10.0,         # [s] per turn at cruise speed
        'turns': 2.0,           # total angle / (2 pi)
        'ramp_time': 3.0,       # [s] quintic speed ramp at start and end
    },
    'orientation': {
        # [t (s, absolute), d_psi, d_theta, d_phi (rad, offsets from the start orientation)]
        'waypoints': [
            [2.0, 0.0, 0.0, 0.0],
            [6.0, 0.3, 0.15, -0.15],
            [10.0, 0.3, -0.15, 0.15],
            [14.0, 0.0, 0.0, 0.2],
            [18.0, -0.3, 0.15, 0.0],
            [22.0, 0.0, 0.0, 0.0],
        ],
    },
}


def smoothstep5(u: float) -> Tuple[float, float, float]:
    """S(u) = 10u^3 - 15u^4 + 6u^5 on [0, 1] (clamped outside) and its first two derivatives."""
    if u <= 0.0:
        return 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.0
    u2 = u * u
    u3 = u2 * u
    return (u3 * (10.0 - 15.0 * u + 6.0 * u2), 30.0 * u2 * (1.0 - u) ** 2, 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u))


def _smoothstep5_integral(u: float) -> float:
    """int_0^u S = u^6 - 3 u^5 + 2.5 u^4 (u in [0, 1])."""
    u4 = u ** 4
    return u4 * (u * u - 3.0 * u + 2.5)


def _merge(base: Mapping, override: Optional[Mapping]) -> dict:
    out = copy.deepcopy(dict(base))
    for k, v in (override or {}).items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _positive(cfg: Mapping, key: str, path: str, allow_zero: bool = False) -> float:
    try:
        v = float(cfg[key])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f'reference.{path}.{key} = {cfg.get(key)!r}: must be a number') from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f'reference.{path}.{key} = {v!r}: must be finite and {">=" if allow_zero else ">"} 0')
    return v


class HelixQuinticReference:
    """The paper's end-effector reference (module docstring).

    Args:
        chi0: start pose chi_e (6,) [m, rad] (e.g. the hover end-effector pose).
        config: the ``reference:`` section (missing keys from :data:`DEFAULT_REFERENCE`).
    """

    def __init__(self, chi0: Sequence[float], config: Optional[Mapping[str, Any]] = None) -> None:
        cfg = _merge(DEFAULT_REFERENCE, config)
        self.config = cfg
        self.chi0 = np.array(chi0, dtype=float).ravel()
        if self.chi0.shape != (6,) or not np.all(np.isfinite(self.chi0)):
            raise ValueError(f'reference start pose chi0 = {chi0!r}: must be 6 finite numbers')
        h = cfg['helix']
        self.t0 = _positive(cfg, 'start_time', 'reference', allow_zero=True) if 'start_time' in cfg else 0.0
        self.R = _positive(h, 'radius', 'helix', allow_zero=True)
        self.pitch = float(h.get('pitch', 0.0))
        self.period = _positive(h, 'period', 'helix')
        self.turns = _positive(h, 'turns', 'helix', allow_zero=True)
        self.Tr = _positive(h, 'ramp_time', 'helix', allow_zero=True)
        self.omega = 2.0 * math.pi / self.period
        total = 2.0 * math.pi * self.turns / self.omega        # equivalent cruise time
        if total < self.Tr:
            raise ValueError(f'reference.helix: turns = {self.turns} at period {self.period} s are '
                             f'shorter than one ramp_time = {self.Tr} s')
        self.Tc = total - self.Tr                               # cruise duration
        self.t_end_helix = self.t0 + 2.0 * self.Tr + self.Tc
        wps = np.array(cfg['orientation']['waypoints'], dtype=float)
        if wps.ndim != 2 or wps.shape[1] != 4 or len(wps) < 1 or not np.all(np.isfinite(wps)):
            raise ValueError('reference.orientation.waypoints: must be a list of [t, d_psi, d_theta, d_phi]')
        if np.any(np.diff(wps[:, 0]) <= 0):
            raise ValueError('reference.orientation.waypoints: times must increase strictly')
        self.wp_t = wps[:, 0].copy()
        self.wp_x = wps[:, 1:4].copy()
        self.t_end = max(self.t_end_helix, float(self.wp_t[-1]))
        # the scalars of sample() as one float64 vector for the compiled kernel (fixed from here on)
        self._kparams = compiled_reference.pack(self.t0, self.Tr, self.Tc, self.omega, self.R,
                                                self.pitch / (2.0 * math.pi))
        self._compiled = compiled.enabled()
        if self._compiled:      # compile or load from numba's cache now, not at the first tick
            compiled_reference.sample(*compiled.warm_copies((self.t0, self._kparams, self.wp_t, self.wp_x,
                                                             self.chi0)))

    # ------------------------------------------------------------------------------------------
    def _phase(self, t: float) -> Tuple[float, float, float]:
        """(phi, dphi, ddphi) of the helix [rad, rad/s, rad/s^2]."""
        Tr, Tc, w = self.Tr, self.Tc, self.omega
        s = t - self.t0
        if s <= 0.0:
            return 0.0, 0.0, 0.0
        if Tr > 0 and s < Tr:
            u = s / Tr
            v, dv, _ = smoothstep5(u)
            return w * Tr * _smoothstep5_integral(u), w * v, w * dv / Tr
        if s < Tr + Tc:
            return w * (0.5 * Tr + (s - Tr)), w, 0.0
        if Tr > 0 and s < 2.0 * Tr + Tc:
            u = (s - Tr - Tc) / Tr
            v, dv, _ = smoothstep5(u)
            return w * (0.5 * Tr + Tc + Tr * (u - _smoothstep5_integral(u))), w * (1.0 - v), -w * dv / Tr
        return w * (Tr + Tc), 0.0, 0.0

    def _orientation(self, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        ts, xs = self.wp_t, self.wp_x
        if t <= ts[0]:
            return xs[0].copy(), np.zeros(3), np.zeros(3)
        if t >= ts[-1]:
            return xs[-1].copy(), np.zeros(3), np.zeros(3)
        i = int(np.searchsorted(ts, t, side='right')) - 1
        T = ts[i + 1] - ts[i]
        d = xs[i + 1] - xs[i]
        S, dS, ddS = smoothstep5((t - ts[i]) / T)
        return xs[i] + d * S, d * (dS / T), d * (ddS / (T * T))

    def sample(self, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(chi_e,r, dchi_e,r, ddchi_e,r) at time t [s] (fresh (6,) arrays; SI units): one compiled
        call (``compiled_reference.sample``: the rows of a new (3, 6) array) when the kernels are
        enabled, else ``_sample_python``; a NaN time takes the Python path too (as before)."""
        t = float(t)
        if self._compiled and t == t:
            out = compiled_reference.sample(t, self._kparams, self.wp_t, self.wp_x, self.chi0)
            return out[0], out[1], out[2]
        return self._sample_python(t)

    def _sample_python(self, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``sample`` in Python (the kernel's reference and the ``QUADMANIP_COMPILED=0`` path)."""
        phi, dphi, ddphi = self._phase(float(t))
        R, k = self.R, self.pitch / (2.0 * math.pi)
        c, s = math.cos(phi), math.sin(phi)
        chi = np.empty(6)
        dchi = np.empty(6)
        ddchi = np.empty(6)
        chi[0:3] = self.chi0[0:3] + (R * (c - 1.0), R * s, k * phi)
        dchi[0:3] = (-R * s * dphi, R * c * dphi, k * dphi)
        ddchi[0:3] = (-R * (c * dphi * dphi + s * ddphi), R * (-s * dphi * dphi + c * ddphi), k * ddphi)
        o, do, ddo = self._orientation(float(t))
        chi[3:6] = self.chi0[3:6] + o
        dchi[3:6] = do
        ddchi[3:6] = ddo
        return chi, dchi, ddchi

    def peak_values(self) -> dict:
        """Peak speed [m/s] and centripetal acceleration [m/s^2] of the helix at cruise."""
        w = self.omega
        return {'speed': math.hypot(self.R * w, self.pitch / self.period), 'accel': self.R * w * w,
                't_end': self.t_end}


def reference_from_scenario(chi0: Sequence[float], scenario: Optional[Mapping[str, Any]]) -> HelixQuinticReference:
    """Build the reference from a scenario dict's ``reference:`` section (or the defaults)."""
    section = None if scenario is None else scenario.get('reference')
    if section is not None and section.get('kind', 'helix_quintic') != 'helix_quintic':
        raise ValueError(f"reference.kind = {section.get('kind')!r}: only 'helix_quintic' is implemented")
    return HelixQuinticReference(chi0, section)


class ReferenceValidator:
    """Gate for an external end-effector reference (chi, dchi, ddchi).

    A sample is accepted when it is finite, the position lies in [workspace_min, workspace_max],
    |dchi| <= max_rate, |ddchi| <= max_accel (elementwise) and it does not jump from the last good
    sample by more than max_rate * elapsed + jump_tolerance (position and angles; angles wrapped).
    Otherwise it is rejected: ``rejected`` counts it, ``last_reason`` says why, and the output is
    the last good pose held (zero rate and acceleration).

    Args:
        workspace_min, workspace_max: (3,) [m].
        max_rate: (6,) [m/s, rad/s]; max_accel: (6,) [m/s^2, rad/s^2].
        dt: period between samples [s]; jump_tolerance: (6,) or scalar [m, rad].
        initial: optional first good sample chi (6,) (else the first accepted sample).
    """

    def __init__(self, workspace_min: Sequence[float], workspace_max: Sequence[float],
                 max_rate: Sequence[float], max_accel: Sequence[float], dt: float = 1e-3,
                 jump_tolerance=0.01, initial: Optional[Sequence[float]] = None) -> None:
        self.lo = np.asarray(workspace_min, dtype=float).reshape(3)
        self.hi = np.asarray(workspace_max, dtype=float).reshape(3)
        self.max_rate = np.asarray(max_rate, dtype=float).reshape(6)
        self.max_accel = np.asarray(max_accel, dtype=float).reshape(6)
        self.dt = float(dt)
        self.tol = np.array(np.broadcast_to(np.asarray(jump_tolerance, dtype=float), (6,)))
        if np.any(self.hi <= self.lo):
            raise ValueError(f'ReferenceValidator: workspace_max {self.hi} must exceed workspace_min {self.lo}')
        self.chi = np.zeros(6)
        self.dchi = np.zeros(6)
        self.ddchi = np.zeros(6)
        self.have_good = initial is not None
        if initial is not None:
            self.chi[:] = initial
        self.accepted = 0
        self.rejected = 0
        self.last_reason = ''
        self._since_good = 1

    def _reason(self, chi: np.ndarray, dchi: np.ndarray, ddchi: np.ndarray) -> str:
        if chi.shape != (6,) or dchi.shape != (6,) or ddchi.shape != (6,):
            return 'shape'
        if not (all_finite(chi) and all_finite(dchi) and all_finite(ddchi)):
            return 'not finite'
        if np.any(chi[0:3] < self.lo) or np.any(chi[0:3] > self.hi):
            return 'outside workspace'
        if np.any(np.abs(dchi) > self.max_rate):
            return 'rate too high'
        if np.any(np.abs(ddchi) > self.max_accel):
            return 'acceleration too high'
        if self.have_good:
            d = chi - self.chi
            d[3:6] = np.pi - np.mod(np.pi - d[3:6], 2.0 * np.pi)
            if np.any(np.abs(d) > self.max_rate * self.dt * self._since_good + self.tol):
                return 'jump'
        return ''

    def step(self, chi, dchi, ddchi) -> Tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """(chi, dchi, ddchi, accepted): the sample if accepted, else the last good pose held."""
        chi = np.asarray(chi, dtype=float).ravel()
        dchi = np.asarray(dchi, dtype=float).ravel()
        ddchi = np.asarray(ddchi, dtype=float).ravel()
        reason = self._reason(chi, dchi, ddchi)
        if reason == '':
            self.chi[:] = chi
            self.dchi[:] = dchi
            self.ddchi[:] = ddchi
            self.have_good = True
            self.accepted += 1
            self._since_good = 1
            return self.chi, self.dchi, self.ddchi, True
        self.rejected += 1
        self.last_reason = reason
        self._since_good += 1
        self.dchi[:] = 0.0
        self.ddchi[:] = 0.0
        return self.chi, self.dchi, self.ddchi, False
