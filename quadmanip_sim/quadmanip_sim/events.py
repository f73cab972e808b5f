"""Scheduled events of a scenario: data, not code.

A scenario lists events as plain dicts (YAML), each with a ``time`` [s] and a ``kind``::

    events:
      - {time: 15.0, kind: uncertainty, inertia_scale: 1.1, actuator_scale: 0.9}   # the paper's step
      - {time: 10.0, kind: environment, stiffness: [...6], damping: [...6]}         # eq:Tl S_c, D_c
      - {time: 12.0, kind: environment, model: surface,
         surface: {point: [0, 0, 0.5], normal: [0, 0, 1], stiffness: 200.0, damping: 2.0}}
      - {time: 20.0, kind: wind, enabled: false}

Kinds and fields (all fields but ``time``/``kind`` optional; absent ones keep their current value):

* ``uncertainty`` -- the "Simulation Environment" step "10 % error on M(q) and N":
  ``inertia_scale`` s_M > 0 multiplies every rigid-body mass and inertia, hence M(q), C(q, dq) and G(q)
  together (see docs/deviations.md); ``inertia_mode: mass_matrix`` instead scales M(q) alone (the
  literal reading, kept for comparison; C and G nominal); ``actuator_scale`` s_N >= 0 (one value or 6) multiplies the
  applied input, i.e. B -> B diag(s_N). Both are absolute (relative to the parameter file), never
  compounded.
* ``environment`` -- contact model changes: ``model`` ('linear' | 'surface' | 'none'), ``stiffness`` (6),
  ``damping`` (6) (eq:Tl diagonals), ``surface`` (a partial ``environment.surface`` dict).
* ``wind`` -- ``enabled`` (bool): switch eq:Fwxy on or off.

Time is quantised to the plant's tick grid: an event at ``time`` takes effect at the first tick
``k`` with ``k dt >= time`` (to within 1e-9 dt), i.e. it governs the interval [t_k, t_k+1) and the
ground truth reported at t_k. With ``time = 15.0`` and dt = 1 ms that is tick 15000 exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

KINDS: tuple[str, ...] = ('uncertainty', 'environment', 'wind')
_FIELDS: dict[str, tuple[str, ...]] = {
    'uncertainty': ('inertia_scale', 'inertia_mode', 'actuator_scale'),
    'environment': ('model', 'stiffness', 'damping', 'surface'),
    'wind': ('enabled',),
}
_SURFACE_FIELDS: tuple[str, ...] = ('point', 'normal', 'stiffness', 'damping')
_CONTACT_MODELS: tuple[str, ...] = ('linear', 'surface', 'none')
INERTIA_MODES: tuple[str, ...] = ('all', 'mass_matrix')


class ScenarioError(ValueError):
    """A malformed scenario; the message names the key (e.g. ``scenario.events[1].time``), the value
    and what is allowed."""


def _fail(key: str, value: Any, allowed: str) -> ScenarioError:
    return ScenarioError(f'{key} = {value!r}: {allowed}')


def _vector(key: str, value: Any, n: int, lo: float = -math.inf) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise _fail(key, value, f'must be a list of {n} numbers') from None
    if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < lo):
        raise _fail(key, value, f'must be {n} finite numbers' + (f' >= {lo}' if lo > -math.inf else ''))
    return v


def _number(key: str, value: Any, lo: float, lo_open: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or (value <= lo if lo_open else value < lo):
        raise _fail(key, value, f'must be a finite number {">" if lo_open else ">="} {lo}')
    return float(value)


@dataclass(frozen=True)
class Event:
    """One scheduled change.

    Attributes:
        time: scheduled time [s] (>= 0).
        tick: the tick at which it takes effect (first k with k dt >= time).
        kind: one of ``KINDS``.
        index: position in the scenario list (ties on ``tick`` are applied in list order).
        data: the validated fields (numpy arrays for vectors).
    """

    time: float
    tick: int
    kind: str
    index: int
    data: Mapping[str, Any] = field(default_factory=dict)


def time_to_tick(time: float, dt: float) -> int:
    """First tick k with k dt >= time (to within 1e-9 dt, so 15.0 s at 1 ms is tick 15000)."""
    return int(math.ceil(time / dt - 1e-9))


def parse_event(raw: Mapping[str, Any], index: int, dt: float) -> Event:
    """Validate one event dict (see the module docstring); ScenarioError names the bad key."""
    key = f'scenario.events[{index}]'
    if not isinstance(raw, Mapping):
        raise _fail(key, raw, 'must be a mapping with time and kind')
    kind = raw.get('kind')
    if kind not in KINDS:
        raise _fail(f'{key}.kind', kind, f'must be one of {KINDS}')
    if 'time' not in raw:
        raise _fail(f'{key}.time', None, 'required')
    time = _number(f'{key}.time', raw['time'], 0.0, False)
    unknown = set(raw) - {'time', 'kind'} - set(_FIELDS[kind])
    if unknown:
        raise _fail(f'{key}.{sorted(unknown)[0]}', raw[sorted(unknown)[0]],
                    f'unknown field for kind {kind!r}; allowed {_FIELDS[kind]}')
    data: dict[str, Any] = {}
    if kind == 'uncertainty':
        if 'inertia_scale' in raw:
            data['inertia_scale'] = _number(f'{key}.inertia_scale', raw['inertia_scale'], 0.0, True)
        if 'inertia_mode' in raw:
            if raw['inertia_mode'] not in INERTIA_MODES:
                raise _fail(f'{key}.inertia_mode', raw['inertia_mode'], f'must be one of {INERTIA_MODES}')
            data['inertia_mode'] = raw['inertia_mode']
        if 'actuator_scale' in raw:
            a = raw['actuator_scale']
            if isinstance(a, (int, float)) and not isinstance(a, bool):
                data['actuator_scale'] = np.full(6, _number(f'{key}.actuator_scale', a, 0.0, False))
            else:
                data['actuator_scale'] = _vector(f'{key}.actuator_scale', a, 6, 0.0)
    elif kind == 'environment':
        if 'model' in raw:
            if raw['model'] not in _CONTACT_MODELS:
                raise _fail(f'{key}.model', raw['model'], f'must be one of {_CONTACT_MODELS}')
            data['model'] = raw['model']
        for name in ('stiffness', 'damping'):
            if name in raw:
                data[name] = _vector(f'{key}.{name}', raw[name], 6, 0.0)
        if 'surface' in raw:
            s = raw['surface']
            if not isinstance(s, Mapping) or set(s) - set(_SURFACE_FIELDS):
                raise _fail(f'{key}.surface', s, f'must be a mapping with keys from {_SURFACE_FIELDS}')
            sd: dict[str, Any] = {}
            for name in ('point', 'normal'):
                if name in s:
                    sd[name] = _vector(f'{key}.surface.{name}', s[name], 3)
            if 'normal' in sd and np.linalg.norm(sd['normal']) < 1e-9:
                raise _fail(f'{key}.surface.normal', s['normal'], 'must be a non-zero vector')
            for name in ('stiffness', 'damping'):
                if name in s:
                    sd[name] = _number(f'{key}.surface.{name}', s[name], 0.0, False)
            data['surface'] = sd
    else:  # wind
        if 'enabled' in raw:
            if not isinstance(raw['enabled'], bool):
                raise _fail(f'{key}.enabled', raw['enabled'], 'must be true or false')
            data['enabled'] = raw['enabled']
    return Event(time=time, tick=time_to_tick(time, dt), kind=kind, index=index, data=data)


class EventSchedule:
    """The events of a scenario, sorted by tick (stable: list order on ties), consumed in order.

    Args:
        events: list of event dicts (module docstring).
        dt: plant tick [s].
    """

    def __init__(self, events: Sequence[Mapping[str, Any]] | None, dt: float) -> None:
        if events is None:
            events = []
        if isinstance(events, (str, bytes, Mapping)) or not isinstance(events, Sequence):
            raise _fail('scenario.events', events, 'must be a list of event mappings')
        parsed = [parse_event(e, i, dt) for i, e in enumerate(events)]
        self.events: tuple[Event, ...] = tuple(sorted(parsed, key=lambda e: (e.tick, e.index)))
        self._next: int = 0
        self.next_tick: int = self.events[0].tick if self.events else -1
        """Tick of the next pending event (-1 when none is left): a cheap per-tick check."""

    def rewind(self) -> None:
        """Back to the first event (plant reset)."""
        self._next = 0
        self.next_tick = self.events[0].tick if self.events else -1

    def pop_due(self, tick: int) -> list[Event]:
        """Events with ``event.tick <= tick`` not yet returned, in order."""
        due: list[Event] = []
        while self._next < len(self.events) and self.events[self._next].tick <= tick:
            due.append(self.events[self._next])
            self._next += 1
        self.next_tick = self.events[self._next].tick if self._next < len(self.events) else -1
        return due
