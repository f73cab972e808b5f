"""Shared fixtures of the quadmanip_sim tests (pure numpy, no ROS)."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import pytest

from quadmanip_model.params import Params
from quadmanip_sim.plant import Plant


@pytest.fixture(scope='session')
def params() -> Params:
    """The paper's parameter file."""
    return Params.load()


@pytest.fixture(scope='session')
def quiet_params(params: Params) -> Params:
    """No wind, no contact: only gravity, inertia and the actuators act."""
    return params.with_overrides({'wind.enabled': False, 'environment.kind': 'none'})


@pytest.fixture
def make_plant(quiet_params: Params) -> Callable[..., Plant]:
    """Factory: ``make_plant(scenario=None, params=None, seed=None)``; noise off unless a seed is given."""

    def make(scenario: dict[str, Any] | None = None, params: Params | None = None,
             seed: int | None = None) -> Plant:
        sc = dict(scenario or {})
        if seed is None:
            sc.setdefault('noise', False)
        rng = None if seed is None else np.random.default_rng(seed)
        return Plant(quiet_params if params is None else params, sc, rng)

    return make
