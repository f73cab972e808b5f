"""Fixtures of the quadmanip_control tests (pure numpy, no ROS).

Like ``quadmanip_model/test/conftest.py``: under pytest's importlib mode the source directory
``<root>/quadmanip_control`` is first registered as a namespace package ``quadmanip_control``,
hiding the real package; swap the stub for the real one (found on sys.path).
"""
from __future__ import annotations

import importlib
import sys

import numpy as np
import pytest

_stub = sys.modules.get('quadmanip_control')
if _stub is not None and getattr(_stub, '__file__', None) is None:
    del sys.modules['quadmanip_control']
    _real = importlib.import_module('quadmanip_control')
    if getattr(_real, '__file__', None) is None:
        sys.modules['quadmanip_control'] = _stub
    elif 'quadmanip_control.test' in sys.modules:
        _real.test = sys.modules['quadmanip_control.test']  # type: ignore[attr-defined]

from quadmanip_model.params import Params  # noqa: E402


@pytest.fixture(scope='session')
def params() -> Params:
    """The project's parameter file (the chosen control gains)."""
    return Params.load()


@pytest.fixture(scope='session')
def hover_q() -> np.ndarray:
    q = np.zeros(8)
    q[2] = 1.0
    return q
