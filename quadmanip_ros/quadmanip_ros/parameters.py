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
"""
from __future__ import annotations

import threading
from typing import Iterable, Sequence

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


class DeclaredParams:
    """The declared parameters of one node and the `Params` they build."""

    def __init__(self, node: Node, sections: Sequence[str], runtime: Iterable[str] = (), defaults_file=None,
                 extra: dict | None = None):
        self._node = node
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
            if isinstance(value, int) and not isinstance(value, bool):
                ros_value, ros_type = value, ParameterType.PARAMETER_INTEGER
            else:
                ros_value, ros_type = _ros_value(value)
            node.declare_parameter(key, ros_value, ParameterDescriptor(
                name=key, type=ros_type, read_only=key not in self._runtime))
            self._keys.append(key)
        self._flat = {k: node.get_parameter(k).value for k in self._keys}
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
        try:
            new = self._build(candidate)
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        with self._lock:
            self._flat = candidate
            self._pending = new
        return SetParametersResult(successful=True)

    def take_pending(self) -> Params | None:
        """The validated new `Params` if a run-time change is waiting, else None (call between cycles)."""
        with self._lock:
            p, self._pending = self._pending, None
        return p
