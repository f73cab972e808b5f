"""Bits the control nodes share (ROS-side only): reading the scenario file."""
from __future__ import annotations

import yaml


def load_scenario_file(path: str) -> dict:
    if not path:
        return {}
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(f"scenario file {path!r}: top level must be a mapping")
    return data
