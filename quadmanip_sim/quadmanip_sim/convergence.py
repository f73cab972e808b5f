"""Step-size study behind ``DEFAULT_SUBSTEPS``: ``python -m quadmanip_sim.convergence``.

For each case the plant flies 2 s open loop from a perturbed hover with nonzero velocities under a
constant non-hover command (the 1 ms tick, ZOH), with 1, 2, 4 and 8 RK4 substeps per tick, against a
reference with 32 substeps. Printed: the largest |q - q_ref| over the flight [m or rad] and the
ratio of consecutive errors (16 for a fourth-order method), next to the sensor noise std 5e-3.

Cases: the parameter file (wind + linear contact eq:Tl), and a stiff unilateral surface
(k = 2000 N/m, d = 5 N s/m) that the end-effector hits and leaves (non-smooth: the order drops).
"""
from __future__ import annotations

import argparse

import numpy as np

from quadmanip_model.params import Params

from .plant import Plant

DQ0 = [0.5, -0.3, -0.2, 0.3, -0.1, 0.1, 1.5, -1.0]
DU = np.array([0.1, 0.1, 0.1, 0.1, 0.0, 0.0])


def flight(params: Params, substeps: int, seconds: float = 2.0) -> np.ndarray:
    """q at every tick (n, 8) of the open-loop test flight."""
    plant = Plant(params, {'noise': False, 'substeps': substeps, 'dq0': DQ0})
    u = plant.hover_input() + DU
    n = int(round(seconds / plant.dt))
    qs = np.empty((n + 1, 8))
    qs[0] = plant.truth().q
    for k in range(n):
        plant.step(u)
        qs[k + 1] = plant._q
    return qs


def cases() -> dict[str, Params]:
    base = Params.load()
    # the end-effector hangs at z = 0.815 m; with dz0 = -0.2 m/s it reaches a surface at 0.80 m
    surface = base.with_overrides({
        'wind.enabled': False, 'environment.kind': 'surface',
        'environment.surface.point': [0.0, 0.0, 0.80], 'environment.surface.normal': [0.0, 0.0, 1.0],
        'environment.surface.stiffness': 2000.0, 'environment.surface.damping': 5.0})
    return {'paper (wind + linear contact)': base, 'stiff surface (2000 N/m)': surface}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=2.0)
    args = ap.parse_args(argv)
    print('| case | substeps | max abs q error [m, rad] | ratio to next |')
    print('|---|---|---|---|')
    for name, p in cases().items():
        ref = flight(p, 32, args.seconds)
        errs = [(s, float(np.max(np.abs(flight(p, s, args.seconds) - ref)))) for s in (1, 2, 4, 8)]
        for i, (s, e) in enumerate(errs):
            ratio = f'{e / errs[i + 1][1]:.1f}' if i + 1 < len(errs) and errs[i + 1][1] > 0 else ''
            print(f'| {name} | {s} | {e:.2e} | {ratio} |')


if __name__ == '__main__':
    main()
