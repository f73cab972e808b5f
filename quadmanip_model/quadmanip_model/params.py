"""The one parameter file, loaded and validated (no rclpy).

The file is in ROS 2 ``ros__parameters`` form (``config/paper.params.yaml``); nodes load it with
``--ros-args --params-file`` and the in-process engine loads it through :meth:`Params.load`.

Layout of the dataclasses: they mirror the YAML tree one to one (nested, not flat), so the dotted
key of a field is its attribute path, e.g. ``Params.robot.base.mass`` <-> ``robot.base.mass``:

- :class:`Params` -> ``robot`` (:class:`RobotParams` -> ``base`` :class:`BaseParams`, ``rotors``
  :class:`RotorParams`, ``arm`` :class:`ArmParams`), ``environment`` (:class:`EnvironmentParams`,
  optional ``surface`` :class:`SurfaceParams`), ``wind`` (:class:`WindParams`), ``sensors``
  (:class:`SensorParams`), ``control`` (:class:`ControlParams` -> ``dob``, ``attitude``,
  ``impedance``), ``estimation`` (:class:`EstimationParams`).

Vectors are read-only float64 numpy arrays. Every bad value raises :class:`ParameterError` naming
the dotted key, the value and what is allowed. Keys the schema does not know are kept verbatim in
``Params.extras`` (dotted keys) so that other packages can add sections without breaking the
loader; ``Params.from_tree(tree, strict=True)`` rejects them instead.

Units: SI throughout (kg, m, s, N, rad).
"""
from __future__ import annotations

import math
import pathlib
import re
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping, Optional, Sequence

import numpy as np
import yaml

__all__ = [
    'ParameterError', 'default_params_path', 'load_param_tree', 'flatten', 'unflatten',
    'BaseParams', 'RotorParams', 'ArmParams', 'RobotParams', 'SurfaceParams',
    'EnvironmentParams', 'WindParams', 'SensorParams', 'DobParams', 'AttitudeParams',
    'ImpedanceParams', 'ControlParams', 'EstimationParams', 'Params', 'LeafSchema', 'schema',
]

PACKAGE_NAME = 'quadmanip_model'
PARAMS_FILE_NAME = 'paper.params.yaml'


class ParameterError(ValueError):
    """A parameter is missing, has the wrong type/shape, or a value outside what is allowed."""


def _fail(key: str, value: Any, allowed: str) -> ParameterError:
    return ParameterError(f'parameter {key!r} = {value!r}: {allowed}')


# --------------------------------------------------------------------------------------------
# Files and trees
# --------------------------------------------------------------------------------------------

def default_params_path() -> pathlib.Path:
    """Path of the package's ``config/paper.params.yaml``.

    Tried in order: the source tree (``../config`` next to this module's directory; also what a
    ``colcon build --symlink-install`` resolves to), the install share directory through
    ``ament_index_python`` (if importable and the package is indexed), and finally any
    ``share/quadmanip_model/config`` found by walking up from this file (a colcon install prefix
    whose ament index is not sourced).
    """
    here = pathlib.Path(__file__).resolve().parent
    candidates = [here.parent / 'config' / PARAMS_FILE_NAME]
    try:
        from ament_index_python.packages import get_package_share_directory
        try:
            share = pathlib.Path(get_package_share_directory(PACKAGE_NAME))
            candidates.append(share / 'config' / PARAMS_FILE_NAME)
        except Exception:  # PackageNotFoundError, or an index that is not set up
            pass
    except ImportError:
        pass
    for parent in here.parents:
        candidates.append(parent / 'share' / PACKAGE_NAME / 'config' / PARAMS_FILE_NAME)
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(
        f'{PARAMS_FILE_NAME} not found; tried: ' + ', '.join(str(p) for p in candidates[:3]) + ', ...')


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1e-3`` (no dot) as a float, as YAML 1.2 and the ROS 2 parser do."""


_Loader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'''^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                    |[-+]?\.(?:inf|Inf|INF)
                    |\.(?:nan|NaN|NAN))$''', re.X),
    list('-+0123456789.'))


def load_param_tree(path: 'str | pathlib.Path') -> dict:
    """Read a ``ros__parameters`` YAML file and return the nested parameter dict.

    Uses the ``/**`` entry if present, else the first node entry holding ``ros__parameters``.
    """
    path = pathlib.Path(path)
    try:
        with path.open('r', encoding='utf-8') as f:
            doc = yaml.load(f, Loader=_Loader)  # noqa: S506 (a SafeLoader subclass)
    except OSError as exc:
        raise ParameterError(f'cannot read parameter file {str(path)!r}: {exc}') from exc
    except yaml.YAMLError as exc:
        raise ParameterError(f'parameter file {str(path)!r} is not valid YAML: {exc}') from exc
    if not isinstance(doc, dict):
        raise ParameterError(f'parameter file {str(path)!r}: top level must be a mapping '
                             f'"<node or /**>: ros__parameters: ...", got {type(doc).__name__}')
    entries = [('/**', doc['/**'])] if '/**' in doc else list(doc.items())
    for name, entry in entries:
        if isinstance(entry, dict) and isinstance(entry.get('ros__parameters'), dict):
            return entry['ros__parameters']
    raise ParameterError(f'parameter file {str(path)!r}: no "<node or /**>: ros__parameters:" '
                         f'mapping found (top-level keys: {list(doc)})')


def flatten(tree: Mapping[str, Any], prefix: str = '') -> dict:
    """Nested dict -> ``{'robot.base.mass': 1.0, ...}`` (leaves: scalars, strings, lists, arrays)."""
    flat: dict = {}
    for key, value in tree.items():
        dotted = f'{prefix}.{key}' if prefix else str(key)
        if isinstance(value, Mapping):
            flat.update(flatten(value, dotted))
        else:
            flat[dotted] = value
    return flat


def unflatten(flat: Mapping[str, Any]) -> dict:
    """Inverse of :func:`flatten`; a key that is both a leaf and a section raises ParameterError."""
    tree: dict = {}
    for dotted, value in flat.items():
        parts = dotted.split('.')
        node = tree
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                key = '.'.join(parts[:i + 1])
                raise _fail(key, child, 'is a value and cannot also be a section')
            node = child
        if isinstance(node.get(parts[-1]), dict):
            raise _fail(dotted, value, 'is a section and cannot also be a value')
        node[parts[-1]] = value
    return tree


# --------------------------------------------------------------------------------------------
# Field specs and coercion
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Spec:
    """Schema of one leaf: kind 'float' | 'vector' | 'bool' | 'str'."""

    name: str
    kind: str = 'float'
    length: Optional[Sequence[int]] = None  # allowed vector lengths
    lo: Optional[float] = None
    lo_open: bool = False                    # True: value > lo, False: value >= lo
    hi: Optional[float] = None
    hi_open: bool = False
    choices: Optional[Sequence[str]] = None
    default: Any = None
    required: bool = True

    def allowed(self) -> str:
        parts = []
        if self.kind == 'vector':
            lengths = ' or '.join(str(n) for n in self.length)
            parts.append(f'a list of {lengths} finite numbers')
        elif self.kind == 'float':
            parts.append('a finite number')
        elif self.kind == 'bool':
            parts.append('true or false')
        elif self.kind == 'str':
            parts.append('one of ' + ', '.join(repr(c) for c in self.choices))
        if self.lo is not None:
            parts.append(('> ' if self.lo_open else '>= ') + f'{self.lo:g}')
        if self.hi is not None:
            parts.append(('< ' if self.hi_open else '<= ') + f'{self.hi:g}')
        return 'must be ' + ', '.join(parts)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _check_bounds(spec: _Spec, key: str, raw: Any, values: np.ndarray) -> None:
    if not np.all(np.isfinite(values)):
        raise _fail(key, raw, spec.allowed() + ' (NaN/Inf not allowed)')
    if spec.lo is not None:
        bad = values <= spec.lo if spec.lo_open else values < spec.lo
        if np.any(bad):
            raise _fail(key, raw, spec.allowed())
    if spec.hi is not None:
        bad = values >= spec.hi if spec.hi_open else values > spec.hi
        if np.any(bad):
            raise _fail(key, raw, spec.allowed())


def _coerce(spec: _Spec, key: str, raw: Any) -> Any:
    if spec.kind == 'float':
        if not _is_number(raw):
            raise _fail(key, raw, spec.allowed() + f' (got {type(raw).__name__})')
        value = float(raw)
        _check_bounds(spec, key, raw, np.array([value]))
        return value
    if spec.kind == 'vector':
        if isinstance(raw, np.ndarray):
            items = list(raw.ravel()) if raw.ndim == 1 else None
        elif isinstance(raw, (list, tuple)):
            items = list(raw)
        else:
            items = None
        if items is None:
            raise _fail(key, raw, spec.allowed() + f' (got {type(raw).__name__})')
        if len(items) not in spec.length:
            raise _fail(key, raw, spec.allowed() + f' (got length {len(items)})')
        if not all(_is_number(x) for x in items):
            raise _fail(key, raw, spec.allowed() + ' (non-numeric element)')
        arr = np.array(items, dtype=np.float64)
        _check_bounds(spec, key, raw, arr)
        arr.setflags(write=False)
        return arr
    if spec.kind == 'bool':
        if not isinstance(raw, (bool, np.bool_)):
            raise _fail(key, raw, spec.allowed() + f' (got {type(raw).__name__})')
        return bool(raw)
    if spec.kind == 'str':
        if not isinstance(raw, str) or raw not in spec.choices:
            raise _fail(key, raw, spec.allowed())
        return raw
    raise AssertionError(spec.kind)


def _to_plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


class _Section:
    """Mixin for frozen section dataclasses with a schema ``_SPECS`` at dotted prefix ``_PREFIX``.

    Subsections are dataclass fields whose type is another ``_Section`` (listed in ``_SUBS``).
    """

    _PREFIX: ClassVar[str] = ''
    _SPECS: ClassVar[tuple] = ()
    _SUBS: ClassVar[dict] = {}            # name -> (section class, optional?)

    def __post_init__(self) -> None:
        for spec in self._SPECS:
            key = f'{self._PREFIX}.{spec.name}' if self._PREFIX else spec.name
            object.__setattr__(self, spec.name, _coerce(spec, key, getattr(self, spec.name)))
        for name, (cls, optional) in self._SUBS.items():
            sub = getattr(self, name)
            if sub is None and optional:
                continue
            if not isinstance(sub, cls):
                key = f'{self._PREFIX}.{name}' if self._PREFIX else name
                raise _fail(key, sub, f'must be a section ({cls.__name__})')
        self._validate()

    def _validate(self) -> None:
        """Cross-field checks (override)."""

    @classmethod
    def _from_tree(cls, tree: Any, extras: dict, strict: bool):
        if not isinstance(tree, Mapping):
            raise _fail(cls._PREFIX, tree, 'must be a section (mapping)')
        kwargs = {}
        known = set()
        for spec in cls._SPECS:
            known.add(spec.name)
            key = f'{cls._PREFIX}.{spec.name}' if cls._PREFIX else spec.name
            if spec.name in tree:
                kwargs[spec.name] = tree[spec.name]
            elif not spec.required:
                kwargs[spec.name] = spec.default
            else:
                raise ParameterError(f'parameter {key!r} is missing: required, '
                                     + spec.allowed())
        for name, (sub_cls, optional) in cls._SUBS.items():
            known.add(name)
            if name in tree:
                kwargs[name] = sub_cls._from_tree(tree[name], extras, strict)
            elif optional:
                kwargs[name] = None
            else:
                key = f'{cls._PREFIX}.{name}' if cls._PREFIX else name
                raise ParameterError(f'parameter section {key!r} is missing: required')
        for name, value in tree.items():
            if name in known:
                continue
            key = f'{cls._PREFIX}.{name}' if cls._PREFIX else str(name)
            if strict:
                raise _fail(key, value, 'unknown key (allowed: ' + ', '.join(sorted(known)) + ')')
            if isinstance(value, Mapping):
                extras.update(flatten(value, key))
            else:
                extras[key] = value
        return cls(**kwargs)

    def to_tree(self) -> dict:
        out: dict = {}
        for spec in self._SPECS:
            out[spec.name] = _to_plain(getattr(self, spec.name))
        for name in self._SUBS:
            sub = getattr(self, name)
            if sub is not None:
                out[name] = sub.to_tree()
        return out


_POS = dict(lo=0.0, lo_open=True)     # > 0
_NONNEG = dict(lo=0.0)               # >= 0


def _vec(name: str, n: int, **kw) -> _Spec:
    return _Spec(name, 'vector', length=(n,), **kw)


# --------------------------------------------------------------------------------------------
# Robot
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class BaseParams(_Section):
    """Quadrotor body (``robot.base``): mass [kg], principal inertia about its CoM, body axes.

    ``inertia`` is [Ix, Iy, Iz] (diagonal) or [Ixx, Iyy, Izz, Ixy, Ixz, Iyz] [kg m^2]; it must be
    positive definite and satisfy the triangle inequality of a real rigid body.
    """

    mass: float
    inertia: np.ndarray

    _PREFIX: ClassVar[str] = 'robot.base'
    _SPECS: ClassVar[tuple] = (_Spec('mass', **_POS), _Spec('inertia', 'vector', length=(3, 6)))

    def _validate(self) -> None:
        _check_inertia('robot.base.inertia', self.inertia)

    @property
    def inertia_matrix(self) -> np.ndarray:
        """(3,3) inertia about the base CoM in body axes [kg m^2]."""
        return _inertia_matrix(self.inertia)


def _inertia_matrix(v: np.ndarray) -> np.ndarray:
    if v.shape[0] == 3:
        return np.diag(v)
    ixx, iyy, izz, ixy, ixz, iyz = v
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def _check_inertia(key: str, v: np.ndarray) -> None:
    eig = np.linalg.eigvalsh(_inertia_matrix(v))
    if eig[0] <= 0.0:
        raise _fail(key, v.tolist(), f'must be positive definite (eigenvalues {eig.tolist()})')
    tol = 1e-12 * eig[-1]
    if eig[0] + eig[1] < eig[2] - tol:
        raise _fail(key, v.tolist(), 'principal moments must satisfy the triangle inequality '
                    f'I1 + I2 >= I3 of a rigid body (eigenvalues {eig.tolist()})')


@dataclass(frozen=True, eq=False)
class RotorParams(_Section):
    """Rotors (``robot.rotors``), eq:thrust F_j = KF_j Omega_j^2, eq:dragmoment M_j = KM_j Omega_j^2.

    arm_length d [m]; inertia Ir [kg m^2]; k_thrust KF_j [N s^2/rad^2]; k_drag KM_j
    [N m s^2/rad^2]; position_x/y rotor positions in the body frame [m] (plane z_b = 0); spin +-1
    (spin direction about +z_b); thrust_min/max [N].
    """

    arm_length: float
    inertia: float
    k_thrust: np.ndarray
    k_drag: np.ndarray
    position_x: np.ndarray
    position_y: np.ndarray
    spin: np.ndarray
    thrust_max: float
    thrust_min: float

    _PREFIX: ClassVar[str] = 'robot.rotors'
    _SPECS: ClassVar[tuple] = (
        _Spec('arm_length', **_POS), _Spec('inertia', **_NONNEG),
        _vec('k_thrust', 4, **_POS), _vec('k_drag', 4, **_NONNEG),
        _vec('position_x', 4), _vec('position_y', 4), _vec('spin', 4, lo=-1.0, hi=1.0),
        _Spec('thrust_max', **_POS), _Spec('thrust_min', **_NONNEG),
    )

    def _validate(self) -> None:
        if not np.all(np.abs(self.spin) == 1.0):
            raise _fail('robot.rotors.spin', self.spin.tolist(), 'each element must be +1 or -1')
        if self.thrust_min >= self.thrust_max:
            raise _fail('robot.rotors.thrust_min', self.thrust_min,
                        f'must be < robot.rotors.thrust_max = {self.thrust_max}')

    @property
    def gamma(self) -> np.ndarray:
        """gamma_j = KM_j / KF_j [m] (eq:N)."""
        return self.k_drag / self.k_thrust

    @property
    def positions(self) -> np.ndarray:
        """(4,3) rotor positions in the body frame [m] (z_b = 0)."""
        return np.column_stack([self.position_x, self.position_y, np.zeros(4)])


@dataclass(frozen=True, eq=False)
class ArmParams(_Section):
    """Manipulator (``robot.arm``): link_lengths [L0, L1, L2] [m], link_masses [m0, m1, m2] [kg],
    link_radius [m] (thin-rod inertia model), torque_max of joints 1, 2 [N m]."""

    link_lengths: np.ndarray
    link_masses: np.ndarray
    link_radius: float
    torque_max: np.ndarray

    _PREFIX: ClassVar[str] = 'robot.arm'
    _SPECS: ClassVar[tuple] = (
        _vec('link_lengths', 3, **_POS), _vec('link_masses', 3, **_NONNEG),
        _Spec('link_radius', **_NONNEG), _vec('torque_max', 2, **_POS),
    )


@dataclass(frozen=True, eq=False)
class RobotParams(_Section):
    """``robot``: gravity [m/s^2] (along world -z) and the base, rotors and arm sections."""

    gravity: float
    base: BaseParams
    rotors: RotorParams
    arm: ArmParams

    _PREFIX: ClassVar[str] = 'robot'
    _SPECS: ClassVar[tuple] = (_Spec('gravity', **_NONNEG),)
    _SUBS: ClassVar[dict] = {'base': (BaseParams, False), 'rotors': (RotorParams, False),
                             'arm': (ArmParams, False)}

    # derived quantities -------------------------------------------------------------------
    @property
    def L0(self) -> float:  # noqa: N802 (paper symbol)
        """Base CoM -> joint 1 [m]."""
        return float(self.arm.link_lengths[0])

    @property
    def L1(self) -> float:  # noqa: N802
        """Joint 1 -> joint 2 [m]."""
        return float(self.arm.link_lengths[1])

    @property
    def L2(self) -> float:  # noqa: N802
        """Joint 2 -> end-effector frame [m]."""
        return float(self.arm.link_lengths[2])

    @property
    def total_mass(self) -> float:
        """m + m0 + m1 + m2 [kg]."""
        return float(self.base.mass + np.sum(self.arm.link_masses))

    @property
    def gamma(self) -> np.ndarray:
        """gamma_j = KM_j / KF_j [m] (eq:N)."""
        return self.rotors.gamma

    @property
    def weight(self) -> float:
        """Total weight [N]."""
        return self.total_mass * self.gravity

    @property
    def hover_thrust_total(self) -> float:
        """Sum of rotor thrusts that balances gravity at level hover [N]."""
        return self.weight


# --------------------------------------------------------------------------------------------
# Environment, wind, sensors
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class SurfaceParams(_Section):
    """``environment.surface`` (optional; required when ``environment.kind == 'surface'``):
    a plane through ``point`` [m] (world) with outward ``normal`` (world, normalised on load),
    normal stiffness [N/m] and damping [N s/m]."""

    point: np.ndarray
    normal: np.ndarray
    stiffness: float
    damping: float

    _PREFIX: ClassVar[str] = 'environment.surface'
    _SPECS: ClassVar[tuple] = (_vec('point', 3), _vec('normal', 3),
                               _Spec('stiffness', **_NONNEG), _Spec('damping', **_NONNEG))

    def _validate(self) -> None:
        norm = float(np.linalg.norm(self.normal))
        if norm < 1e-9:
            raise _fail('environment.surface.normal', self.normal.tolist(), 'must be a non-zero vector')
        unit = self.normal / norm
        unit.setflags(write=False)
        object.__setattr__(self, 'normal', unit)


@dataclass(frozen=True, eq=False)
class EnvironmentParams(_Section):
    """``environment``: contact model kind and eq:Tl diagonals S_c [N/m x3, N m/rad x3],
    D_c [N s/m x3, N m s/rad x3]."""

    kind: str
    stiffness: np.ndarray
    damping: np.ndarray
    surface: Optional[SurfaceParams] = None

    _PREFIX: ClassVar[str] = 'environment'
    _SPECS: ClassVar[tuple] = (_Spec('kind', 'str', choices=('linear', 'surface', 'none')),
                               _vec('stiffness', 6, **_NONNEG), _vec('damping', 6, **_NONNEG))
    _SUBS: ClassVar[dict] = {'surface': (SurfaceParams, True)}

    def _validate(self) -> None:
        if self.kind == 'surface' and self.surface is None:
            raise _fail('environment.surface', None,
                        "section {point, normal, stiffness, damping} required when kind is 'surface'")


@dataclass(frozen=True, eq=False)
class WindParams(_Section):
    """``wind`` (eq:Vwz, eq:Fw, eq:Fwxy): effective areas A_e1, A_e2 [m^2], reference altitude
    z0 [m], reference speed V_wz0 [m/s], direction psi_w [rad]."""

    enabled: bool
    effective_area_1: float
    effective_area_2: float
    reference_altitude: float
    reference_speed: float
    direction: float

    _PREFIX: ClassVar[str] = 'wind'
    _SPECS: ClassVar[tuple] = (
        _Spec('enabled', 'bool'), _Spec('effective_area_1', **_NONNEG),
        _Spec('effective_area_2', **_NONNEG), _Spec('reference_altitude', **_POS),
        _Spec('reference_speed', **_NONNEG), _Spec('direction'),
    )

    @property
    def coefficients(self) -> np.ndarray:
        """[f_wx1, f_wx2, f_wy1, f_wy2] [N/m^2] of eq:Fwxy (zero when disabled)."""
        if not self.enabled:
            return np.zeros(4)
        k = 0.61 * (self.reference_speed / self.reference_altitude) ** 2
        c, s = math.cos(self.direction), math.sin(self.direction)
        a1, a2 = self.effective_area_1, self.effective_area_2
        return np.array([k * a1 * c, k * a2 * c, k * a1 * s, k * a2 * s])


@dataclass(frozen=True, eq=False)
class SensorParams(_Section):
    """``sensors``: measurement noise mean/std [m or rad] and rate [Hz]."""

    noise_mean: float
    noise_std: float
    rate: float

    _PREFIX: ClassVar[str] = 'sensors'
    _SPECS: ClassVar[tuple] = (_Spec('noise_mean'), _Spec('noise_std', **_NONNEG),
                               _Spec('rate', **_POS))

    @property
    def dt(self) -> float:
        """Sample period [s]."""
        return 1.0 / self.rate


# --------------------------------------------------------------------------------------------
# Control, estimation
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class DobParams(_Section):
    """``control.dob``: nominal inertias M_n (zeta 6, sigma 2) [kg or kg m^2], velocity filter
    bandwidth g_v [rad/s], DOb bandwidths g (zeta 6, sigma 2) [rad/s]."""

    zeta_nominal_inertia: np.ndarray
    sigma_nominal_inertia: np.ndarray
    velocity_filter_bandwidth: float
    zeta_bandwidth: np.ndarray
    sigma_bandwidth: np.ndarray

    _PREFIX: ClassVar[str] = 'control.dob'
    _SPECS: ClassVar[tuple] = (
        _vec('zeta_nominal_inertia', 6, **_POS), _vec('sigma_nominal_inertia', 2, **_POS),
        _Spec('velocity_filter_bandwidth', **_POS),
        _vec('zeta_bandwidth', 6, **_POS), _vec('sigma_bandwidth', 2, **_POS),
    )


@dataclass(frozen=True, eq=False)
class AttitudeParams(_Section):
    """``control.attitude`` (eq:K_sig): kp [1/s^2], kd [1/s] for [theta, phi]."""

    kp: np.ndarray
    kd: np.ndarray

    _PREFIX: ClassVar[str] = 'control.attitude'
    _SPECS: ClassVar[tuple] = (_vec('kp', 2, **_NONNEG), _vec('kd', 2, **_NONNEG))


@dataclass(frozen=True, eq=False)
class ImpedanceParams(_Section):
    """``control.impedance`` (eq:xe_des): S_c,d, D_c,d diagonals and the damped-inverse threshold."""

    stiffness: np.ndarray
    damping: np.ndarray
    jacobian_damping_threshold: float

    _PREFIX: ClassVar[str] = 'control.impedance'
    _SPECS: ClassVar[tuple] = (_vec('stiffness', 6, **_NONNEG), _vec('damping', 6, **_NONNEG),
                               _Spec('jacobian_damping_threshold', **_NONNEG))


@dataclass(frozen=True, eq=False)
class ControlParams(_Section):
    """``control``: loop rate [Hz] and the dob, attitude, impedance sections."""

    rate: float
    dob: DobParams
    attitude: AttitudeParams
    impedance: ImpedanceParams

    _PREFIX: ClassVar[str] = 'control'
    _SPECS: ClassVar[tuple] = (_Spec('rate', **_POS),)
    _SUBS: ClassVar[dict] = {'dob': (DobParams, False), 'attitude': (AttitudeParams, False),
                             'impedance': (ImpedanceParams, False)}

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return 1.0 / self.rate


@dataclass(frozen=True, eq=False)
class EstimationParams(_Section):
    """``estimation`` (FTRLS, eq:SPRLS_hd .. eq:SPRLS_thl): eta_h^min in (0, 1], gamma_g >= 0 (Table CP),
    and the estimator's own settings, all [chosen] (docs/deviations.md, "Estimation"):

    - ``forgetting_mode``: 'rate' (eq:SPRLS_R literally, eta in 1/s) | 'factor' (eta per ``forgetting_period``);
    - ``information_floor`` eps: forgetting pulls R^-1 towards eps I; ``initial_information``: R^-1(t0) = this I;
    - ``inertial_parameters``: rigid-body block h_i 'none' (nominal, known) | 'gravity' | 'all';
    - ``estimate_wind``; ``target``: 'applied' (tau = B u) | 'dob' (tau_dis_hat + M_n ddq);
    - ``regression_filter``: 'svf' (W = g^n/(s+g)^n on both sides) | 'naive' (raw q, first-order g_v);
      ``svf_bandwidth`` g [rad/s], ``svf_order`` n (3..6), ``output_bandwidth`` [rad/s] of the F_e_hat
      filter, ``naive_velocity_bandwidth`` [rad/s], ``warmup_time`` [s] without updates;
    - ``input_effectiveness``: estimate c in tau_applied = (1 - c) B u (one more parameter);
    - ``block_forgetting_scale`` [contact, wind, input_effectiveness] >= 0: multipliers of the forgetting
      rate per parameter block ([1, 1, 1], default: the paper's single rate; docs/deviations.md "End to end").
    """

    min_forgetting_factor: float
    forgetting_gain: float
    forgetting_mode: str = 'rate'
    forgetting_period: float = 1.0e-3
    information_floor: float = 1.0e-6
    initial_information: float = 1.0e-2
    inertial_parameters: str = 'none'
    estimate_wind: bool = True
    target: str = 'applied'
    regression_filter: str = 'svf'
    svf_bandwidth: float = 5.0
    svf_order: float = 3.0
    output_bandwidth: float = 10.0
    naive_velocity_bandwidth: float = 100.0
    warmup_time: float = 2.0
    input_effectiveness: bool = True
    block_forgetting_scale: Any = (1.0, 1.0, 1.0)

    _PREFIX: ClassVar[str] = 'estimation'
    _SPECS: ClassVar[tuple] = (
        _Spec('min_forgetting_factor', lo=0.0, lo_open=True, hi=1.0),
        _Spec('forgetting_gain', **_NONNEG),
        _Spec('forgetting_mode', 'str', choices=('rate', 'factor'), default='rate', required=False),
        _Spec('forgetting_period', default=1.0e-3, required=False, **_POS),
        _Spec('information_floor', default=1.0e-6, required=False, **_NONNEG),
        _Spec('initial_information', default=1.0e-2, required=False, **_POS),
        _Spec('inertial_parameters', 'str', choices=('none', 'gravity', 'all'), default='none', required=False),
        _Spec('estimate_wind', 'bool', default=True, required=False),
        _Spec('target', 'str', choices=('applied', 'dob'), default='applied', required=False),
        _Spec('regression_filter', 'str', choices=('svf', 'naive'), default='svf', required=False),
        _Spec('svf_bandwidth', default=5.0, required=False, **_POS),
        _Spec('svf_order', default=3.0, required=False, lo=3.0, hi=6.0),
        _Spec('output_bandwidth', default=10.0, required=False, **_POS),
        _Spec('naive_velocity_bandwidth', default=100.0, required=False, **_POS),
        _Spec('warmup_time', default=2.0, required=False, **_NONNEG),
        _Spec('input_effectiveness', 'bool', default=True, required=False),
        _Spec('block_forgetting_scale', 'vector', length=(3,), lo=0.0, default=(1.0, 1.0, 1.0), required=False),
    )

    def _validate(self) -> None:
        if self.svf_order != int(self.svf_order):
            raise _fail('estimation.svf_order', self.svf_order, 'must be an integer from 3 to 6')


# --------------------------------------------------------------------------------------------
# All of it
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Params(_Section):
    """All parameters of the suite (see the module docstring for the layout)."""

    robot: RobotParams
    environment: EnvironmentParams
    wind: WindParams
    sensors: SensorParams
    control: ControlParams
    estimation: EstimationParams
    extras: Mapping[str, Any] = field(default_factory=dict)

    _PREFIX: ClassVar[str] = ''
    _SUBS: ClassVar[dict] = {
        'robot': (RobotParams, False), 'environment': (EnvironmentParams, False),
        'wind': (WindParams, False), 'sensors': (SensorParams, False),
        'control': (ControlParams, False), 'estimation': (EstimationParams, False),
    }

    @classmethod
    def from_tree(cls, tree: Mapping[str, Any], strict: bool = False) -> 'Params':
        """Build and validate from the nested dict under ``ros__parameters``.

        Unknown keys go to ``extras`` (dotted) unless ``strict``, which raises ParameterError.
        """
        extras: dict = {}
        p = cls._from_tree(tree, extras, strict)
        object.__setattr__(p, 'extras', dict(extras))
        return p

    @classmethod
    def load(cls, path: 'str | pathlib.Path | None' = None, strict: bool = False) -> 'Params':
        """Load ``path`` (default :func:`default_params_path`)."""
        return cls.from_tree(load_param_tree(default_params_path() if path is None else path),
                             strict=strict)

    def to_tree(self) -> dict:
        """Nested plain-Python dict (lists for vectors), extras included; round-trips from_tree."""
        tree = super().to_tree()
        flat = flatten(tree)
        flat.update(self.extras)
        return unflatten(flat)

    def with_overrides(self, overrides: Mapping[str, Any]) -> 'Params':
        """Copy with dotted keys replaced, e.g. ``{'robot.base.mass': 1.2}``; re-validated.

        A key that is neither in the schema nor in ``extras`` raises ParameterError.
        """
        flat = flatten(self.to_tree())
        optional_sections = ('environment.surface.',)
        for key, value in overrides.items():
            if key not in flat and not key.startswith(optional_sections):
                raise _fail(key, value, 'unknown key (not in the parameter tree)')
            flat[key] = value
        return Params.from_tree(unflatten(flat))


# --------------------------------------------------------------------------------------------
# Schema, for adapters (ROS parameter descriptors)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LeafSchema:
    """One leaf of the parameter tree: dotted key, kind ('float' | 'vector' | 'bool' | 'str'),
    allowed vector lengths, bounds, and a human-readable 'allowed' sentence."""

    key: str
    kind: str
    lengths: Optional[Sequence[int]]
    lo: Optional[float]
    hi: Optional[float]
    allowed: str
    required: bool


def schema(section: type = None) -> list:
    """Every leaf of the schema (depth first), as :class:`LeafSchema` rows."""
    cls = Params if section is None else section
    rows = []
    for spec in cls._SPECS:
        key = f'{cls._PREFIX}.{spec.name}' if cls._PREFIX else spec.name
        rows.append(LeafSchema(key, spec.kind, spec.length, spec.lo, spec.hi, spec.allowed(), spec.required))
    for _name, (sub_cls, _optional) in cls._SUBS.items():
        rows.extend(schema(sub_cls))
    return rows
