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


@pytest.fixture
def controller_pair(monkeypatch):
    """``make(q0, stage, **overrides)`` -> (Controller on its Python paths, Controller on the
    compiled kernels), the same overrides, both reset at q0; ``stage`` ('dob' or 'impedance') is
    checked to be on the path each should be (the compiled-stage tests)."""
    def make(q0: np.ndarray, stage: str, **overrides):
        from quadmanip_control.controller import Controller
        out = []
        for flag in ('0', '1'):
            monkeypatch.setenv('QUADMANIP_COMPILED', flag)
            c = Controller(Params.load(), **overrides)
            c.reset(q0)
            out.append(c)
        py, cc = out
        assert getattr(py, stage)._kernel_args is None and getattr(cc, stage)._kernel_args is not None
        return py, cc
    return make
