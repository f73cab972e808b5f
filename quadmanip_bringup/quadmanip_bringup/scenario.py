"""Scenarios: YAML files that say what one run does (no rclpy).

A scenario names a duration, a seed, overrides of the one parameter file, and the data of the
components: `plant` (initial state, integrator, noise switch, scheduled events -- see
`quadmanip_sim.plant` and `quadmanip_sim.events`) and `reference` (the end-effector trajectory -- see
`quadmanip_control.reference`). Keys are documented in docs/scenarios.md.

`--set KEY=VALUE` (repeatable) overrides any key: a KEY whose first part is a section of the
parameter file (robot, environment, wind, sensors, control, estimation) overrides that parameter;
any other KEY is a dotted path into the scenario itself (e.g. `duration`, `plant.noise`,
`reference.helix.radius`). VALUE is parsed as YAML (`3`, `false`, `[1, 2]`).
"""
from __future__ import annotations

import copy
import pathlib
from dataclasses import dataclass, field
from typing import Any, Iterable

import yaml

from quadmanip_model.params import ParameterError, Params, default_params_path, flatten, load_param_tree, unflatten

SCENARIO_DIR = pathlib.Path(__file__).resolve().parent.parent / "scenarios"
PARAM_SECTIONS = ("robot", "environment", "wind", "sensors", "control", "estimation")
TOP_KEYS = ("name", "description", "duration", "seed", "params", "plant", "reference", "estimator", "runner")


class ScenarioError(ValueError):
    """A scenario file or override is malformed; the message names the key and the value."""


def scenario_dir() -> pathlib.Path:
    if SCENARIO_DIR.is_dir():
        return SCENARIO_DIR
    try:  # installed (non-symlink) layout
        from ament_index_python.packages import get_package_share_directory
        return pathlib.Path(get_package_share_directory("quadmanip_bringup")) / "scenarios"
    except Exception:
        return SCENARIO_DIR


def available() -> list[str]:
    return sorted(p.stem for p in scenario_dir().glob("*.yaml"))


def resolve(name_or_path: str) -> pathlib.Path:
    p = pathlib.Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise ScenarioError(f"scenario file {str(p)!r} does not exist")
        return p
    cand = scenario_dir() / f"{name_or_path}.yaml"
    if not cand.is_file():
        raise ScenarioError(f"unknown scenario {name_or_path!r}; available: {', '.join(available())}")
    return cand


def _set_dotted(tree: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    node = tree
    for i, part in enumerate(parts[:-1]):
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = {}
        if not isinstance(nxt, dict):
            raise ScenarioError(f"--set {key}: {'.'.join(parts[:i + 1])} is not a section")
        node = nxt
    node[parts[-1]] = value


def parse_set(items: Iterable[str]) -> list[tuple[str, Any]]:
    out = []
    for item in items:
        if "=" not in item:
            raise ScenarioError(f"--set {item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key:
            raise ScenarioError(f"--set {item!r}: empty key")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ScenarioError(f"--set {key}: value {raw!r} is not valid YAML ({exc})") from None
        out.append((key, value))
    return out


@dataclass
class Scenario:
    name: str
    source: str
    data: dict                       # the scenario tree (after overrides), params section excluded
    params_tree: dict                # the full parameter tree (file + scenario params + overrides)
    params: Params = field(repr=False, default=None)

    @property
    def duration(self) -> float:
        return float(self.data["duration"])

    @property
    def seed(self) -> int:
        return int(self.data["seed"])

    @property
    def ticks(self) -> int:
        return int(round(self.duration * float(self.params.sensors.rate)))

    def section(self, name: str) -> dict:
        return copy.deepcopy(self.data.get(name) or {})

    def write(self, directory: pathlib.Path) -> tuple[pathlib.Path, pathlib.Path]:
        """Write `params.yaml` (ros__parameters form, the nodes' --params-file) and `scenario.yaml`
        (the resolved scenario) into `directory`; returns both paths."""
        directory.mkdir(parents=True, exist_ok=True)
        params_path = directory / "params.yaml"
        params_path.write_text(dump_params_file(self.params_tree))
        scen_path = directory / "scenario.yaml"
        scen_path.write_text(yaml.safe_dump(dict(self.data, name=self.name, source=self.source), sort_keys=False))
        return params_path, scen_path


def _floatify(value):
    """ROS parameter files are typed: numbers of the parameter tree are doubles."""
    if isinstance(value, bool) or isinstance(value, str):
        return value
    if isinstance(value, int):
        return float(value)
    if isinstance(value, list):
        return [_floatify(v) for v in value]
    if isinstance(value, dict):
        return {k: _floatify(v) for k, v in value.items()}
    return value


def dump_params_file(tree: dict) -> str:
    return yaml.safe_dump({"/**": {"ros__parameters": _floatify(tree)}}, sort_keys=False, default_flow_style=None)


def load(name_or_path: str = "paper", overrides: Iterable[str] = (), params_file: str | None = None) -> Scenario:
    path = resolve(name_or_path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ScenarioError(f"scenario {str(path)!r} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario {str(path)!r}: top level must be a mapping")
    unknown = set(data) - set(TOP_KEYS)
    if unknown:
        raise ScenarioError(f"scenario {str(path)!r}: unknown top-level keys {sorted(unknown)}; allowed {list(TOP_KEYS)}")
    flat = flatten(load_param_tree(params_file or default_params_path()))
    scen_params = data.pop("params", None) or {}
    if not isinstance(scen_params, dict):
        raise ScenarioError("scenario key 'params' must be a mapping of parameter overrides")
    flat.update(flatten(scen_params))
    for key, value in parse_set(overrides):
        if key.split(".")[0] in PARAM_SECTIONS:
            if key not in flat and not key.startswith("environment.surface."):
                raise ScenarioError(f"--set {key}: no such parameter in the parameter file")
            flat[key] = value
        else:
            if key.split(".")[0] not in TOP_KEYS:
                raise ScenarioError(f"--set {key}: unknown key; scenario keys are {list(TOP_KEYS)} "
                                    f"and parameter sections {list(PARAM_SECTIONS)}")
            _set_dotted(data, key, value)
    data.setdefault("duration", 30.0)
    data.setdefault("seed", 1)
    for key, kind in (("duration", (int, float)), ("seed", int)):
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, kind) or v < 0 or (key == "duration" and v <= 0):
            raise ScenarioError(f"scenario {key} = {v!r}: must be a {'positive number [s]' if key == 'duration' else 'non-negative integer'}")
    tree = unflatten(flat)
    try:
        params = Params.from_tree(tree)
    except ParameterError as exc:
        raise ScenarioError(str(exc)) from None
    name = str(data.pop("name", path.stem))
    return Scenario(name=name, source=str(path), data=data, params_tree=tree, params=params)
