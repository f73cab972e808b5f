"""RK4 integrator: exactness on polynomials, order 4 on the plant's own dynamics (eq:dyn_gen)."""
from __future__ import annotations

import numpy as np

from quadmanip_sim.integrator import RK4
from quadmanip_sim.plant import NQ, Plant


def test_rk4_exact_for_constant_acceleration() -> None:
    # x = [p, v], dv/dt = -g: RK4 integrates a cubic exactly.
    g = 9.81

    def f(x: np.ndarray, out: np.ndarray) -> None:
        out[0] = x[1]
        out[1] = -g

    x = np.array([1.0, 0.5])
    rk = RK4(2)
    for _ in range(1000):
        rk.step(f, x, 1e-3)
    assert abs(x[0] - (1.0 + 0.5 - 0.5 * g)) < 1e-12
    assert abs(x[1] - (0.5 - g)) < 1e-12
    assert rk.evaluations == 4000


def test_rk4_substeps_equal_smaller_steps() -> None:
    def f(x: np.ndarray, out: np.ndarray) -> None:
        out[0] = x[1]
        out[1] = -np.sin(x[0])

    a = np.array([1.0, 0.0])
    b = a.copy()
    rk = RK4(2)
    rk.step(f, a, 0.01, substeps=4)
    for _ in range(4):
        rk.step(f, b, 0.0025)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)


def _flight(plant: Plant, h: float, T: float, x0: np.ndarray) -> np.ndarray:
    """Integrate the plant's right-hand side (held u) from x0 for T seconds with step h."""
    x = x0.copy()
    rk = RK4(2 * NQ)
    n = int(round(T / h))
    for _ in range(n):
        rk.step(plant._forces, x, h)
    return x


def test_rk4_fourth_order_on_plant_dynamics(params) -> None:
    """Halving the step divides the 2 s error by ~16 (global order 4), with wind, linear contact,
    nonzero velocities and a constant non-hover command."""
    plant = Plant(params, {'noise': False})      # wind on, linear contact (the parameter file)
    u = plant.hover_input() + np.array([0.1, 0.1, 0.1, 0.1, 0.0, 0.0])   # climbing, arm torque-free
    plant.actuators.apply(u)                      # the held input seen by the right-hand side
    plant._forces.set_input()
    x0 = np.zeros(2 * NQ)
    x0[:NQ] = plant.q0_default + np.array([0, 0, 0, 0.1, 0.05, -0.05, 0.3, -0.2])
    x0[NQ:] = np.array([0.5, -0.3, 0.2, 0.3, -0.1, 0.1, 1.5, -1.0])
    T = 2.0
    x1, x2, x4 = (_flight(plant, h, T, x0) for h in (0.005, 0.0025, 0.00125))
    e1 = np.linalg.norm(x1 - x2)
    e2 = np.linalg.norm(x2 - x4)
    ratio = e1 / e2
    assert np.all(np.isfinite(x4)) and abs(x4[4]) < 1.3       # pitch away from the ZYX singularity
    assert np.linalg.norm(x4[NQ:]) > 1.0                      # a real motion (the arm swings, it tilts)
    assert e2 > 1e-9                                          # well above round-off
    assert 12.0 < ratio < 20.0, (e1, e2, ratio)
    assert abs(np.log2(ratio) - 4.0) < 0.35


def test_default_substeps_converged(params) -> None:
    """At the 1 ms tick, one RK4 step per tick differs from two by far less than the sensor noise."""
    runs = []
    for sub in (1, 2):
        plant = Plant(params, {'noise': False, 'substeps': sub,
                               'dq0': [0.5, -0.3, 0.2, 0.3, -0.1, 0.1, 1.5, -1.0]})
        u = plant.hover_input() + np.array([0.1, 0.1, 0.1, 0.1, 0.0, 0.0])
        for _ in range(2000):
            plant.step(u)
        runs.append(plant.truth().q)
    assert np.max(np.abs(runs[0] - runs[1])) < 1e-9
