"""Declarative ROS parameters from the one parameter file (ros2_controllers style).

A node names the sections of the parameter tree it uses (e.g. ``robot``, ``control``). Every leaf under
them is declared once, at start-up, with a descriptor holding its type, its allowed range/length (from
the schema of `quadmanip_model.params`) and whether it may change at run time. Values come from the
``--params-file`` given to the node (the same file the in-process engine loads); the node's own
defaults are the package's paper file, so a node started bare still runs the paper's setup.

Run-time changes: only keys listed as `runtime` are writable. A change is validated as a whole
(the full tree must still build a `Params`), refused with a message naming the key, the value and the
allowed range, and otherwise *staged*: the node applies it between cycles by calling
:meth:`DeclaredParams.take_pending` at a tick boundary. Nothing reads ROS parameters inside the loop.

Node-specific keys (``extra``, e.g. watchdog timeouts) may carry ``checks``: functions of the whole
candidate {key: value} returning an error message (key, value, allowed range) or None. They run at
start-up (a violation raises `ParameterError`: the node refuses to start) and on every run-time
change (refused with that message). `positive`, `nonnegative`, `choice` and `box` build them.
"""
from __future__ import annotations

import math
import threading
from typing import Callable, Iterable, Mapping, Sequence

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter

from quadmanip_model.params import ParameterError, Params, default_params_path, flatten, load_param_tree, schema, unflatten


def _ros_value(value):
    if isinstance(value, bool):
        return value, ParameterType.PARAMETER_BOOL
    if isinstance(value, (int, float)):
        return float(value), ParameterType.PARAMETER_DOUBLE
    if isinstance(value, str):
        return value, ParameterType.PARAMETER_STRING
    if isinstance(value, (list, tuple)):
        if all(isinstance(x, str) for x in value) and value:
            return list(value), ParameterType.PARAMETER_STRING_ARRAY
        if all(isinstance(x, bool) for x in value) and value:
            return list(value), ParameterType.PARAMETER_BOOL_ARRAY
        return [float(x) for x in value], ParameterType.PARAMETER_DOUBLE_ARRAY
    raise TypeError(f"unsupported parameter value {value!r}")


Check = Callable[[Mapping], "str | None"]


def _number(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v)


def positive(key: str, unit: str = "s") -> Check:
    """``key`` must be a finite number > 0 (e.g. a timeout)."""
    def check(flat: Mapping) -> str | None:
        v = flat.get(key)
        x = _number(v)
        if x is None or not math.isfinite(x) or not x > 0.0:
            return f"parameter {key!r} = {v!r}: must be finite and > 0 [{unit}] (allowed range (0, inf))"
        return None
    return check


def nonnegative(key: str, unit: str = "s") -> Check:
    def check(flat: Mapping) -> str | None:
        v = flat.get(key)
        x = _number(v)
        if x is None or not math.isfinite(x) or not x >= 0.0:
            return f"parameter {key!r} = {v!r}: must be finite and >= 0 [{unit}] (allowed range [0, inf))"
        return None
    return check


def choice(key: str, options: Sequence[str]) -> Check:
    def check(flat: Mapping) -> str | None:
        v = flat.get(key)
        if v not in options:
            return f"parameter {key!r} = {v!r}: must be one of {list(options)}"
        return None
    return check


def box(lo_key: str, hi_key: str, n: int = 3, unit: str = "m") -> Check:
    """Two vectors of ``n`` finite numbers with lo < hi elementwise (e.g. a workspace box)."""
    def check(flat: Mapping) -> str | None:
        lo, hi = flat.get(lo_key), flat.get(hi_key)
        for key, v in ((lo_key, lo), (hi_key, hi)):
            vals = list(v) if isinstance(v, (list, tuple)) or hasattr(v, "tolist") else None
            if vals is None or len(vals) != n or any(_number(x) is None or not math.isfinite(float(x)) for x in vals):
                return f"parameter {key!r} = {v!r}: must be {n} finite numbers [{unit}]"
        if not all(float(a) < float(b) for a, b in zip(lo, hi)):
            return (f"parameters {lo_key!r} = {list(lo)!r}, {hi_key!r} = {list(hi)!r}: "
                    f"need {lo_key} < {hi_key} on every axis [{unit}]")
        return None
    return check


class DeclaredParams:
    """The declared parameters of one node and the `Params` they build."""

    def __init__(self, node: Node, sections: Sequence[str], runtime: Iterable[str] = (), defaults_file=None,
                 extra: dict | None = None, checks: Sequence[Check] = (), descriptions: Mapping[str, str] | None = None):
        self._node = node
        self._checks = list(checks)
        self._lock = threading.Lock()
        self._pending: Params | None = None
        self._runtime = set(runtime)
        tree = load_param_tree(defaults_file or default_params_path())
        flat = flatten(tree)
        rows = {r.key: r for r in schema()}
        self._keys: list[str] = []
        for key, value in flat.items():
            if not any(key == s or key.startswith(s + ".") for s in sections):
                continue
            ros_value, ros_type = _ros_value(value)
            row = rows.get(key)
            desc = ParameterDescriptor(
                name=key, type=ros_type,
                description=(row.allowed if row else "scenario/extension key"),
                read_only=key not in self._runtime,
                dynamic_typing=False,
            )
            if row is not None and row.kind == "float" and (row.lo is not None or row.hi is not None):
                desc.floating_point_range = [FloatingPointRange(
                    from_value=row.lo if row.lo is not None else -1e300,
                    to_value=row.hi if row.hi is not None else 1e300, step=0.0)]
            try:
                node.declare_parameter(key, ros_value, desc)
            except Exception as exc:  # wrong type or out of range in the user's params file / -p
                allowed = row.allowed if row else "see the parameter file"
                raise ParameterError(f"parameter {key!r} {allowed}; refused: {exc}") from None
            self._keys.append(key)
        # Keys the file does not have but the node was told about (e.g. node-specific settings).
        for key, value in (extra or {}).items():
            if key in self._keys:   # the parameter file has it already (e.g. a scenario override)
                continue
            if isinstance(value, int) and not isinstance(value, bool):
                ros_value, ros_type = value, ParameterType.PARAMETER_INTEGER
            else:
                ros_value, ros_type = _ros_value(value)
            try:
                node.declare_parameter(key, ros_value, ParameterDescriptor(
                    name=key, type=ros_type, read_only=key not in self._runtime,
                    description=(descriptions or {}).get(key, "")))
            except Exception as exc:  # wrong type in the user's params file / -p
                raise ParameterError(f"parameter {key!r} (default {value!r}); refused: {exc}") from None
            self._keys.append(key)
        self._flat = {k: node.get_parameter(k).value for k in self._keys}
        error = self._check(self._flat)
        if error:
            raise ParameterError(error)
        self.params = self._build(self._flat)
        node.add_on_set_parameters_callback(self._on_set)

    def value(self, key: str):
        """Value of a declared key, as read at start-up or after an accepted run-time change."""
        return self._flat[key]

    def _build(self, flat: dict) -> Params:
        base = flatten(load_param_tree(default_params_path()))
        base.update({k: (list(v) if isinstance(v, (list, tuple)) or hasattr(v, "tolist") else v) for k, v in flat.items()})
        return Params.from_tree(unflatten(base))

    def _on_set(self, parameters: list[Parameter]) -> SetParametersResult:
        candidate = dict(self._flat)
        for p in parameters:
            if p.name not in self._flat:
                continue
            if p.name not in self._runtime:
                return SetParametersResult(successful=False, reason=f"parameter {p.name!r} is read-only at run time")
            candidate[p.name] = list(p.value) if isinstance(p.value, (list, tuple)) or hasattr(p.value, "tolist") else p.value
        error = self._check(candidate)
        if error:
            return SetParametersResult(successful=False, reason=error)
        try:
            new = self._build(candidate)
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        with self._lock:
            self._flat = candidate
            self._pending = new
        return SetParametersResult(successful=True)

    def _check(self, flat: Mapping) -> str | None:
        for check in self._checks:
            error = check(flat)
            if error:
                return error
        return None

    def take_pending(self) -> Params | None:
        """The validated new `Params` if a run-time change is waiting, else None (call between cycles)."""
        if self._pending is None:       # the common case, each tick: no lock (one attribute read)
            return None
        with self._lock:
            p, self._pending = self._pending, None
        return p
