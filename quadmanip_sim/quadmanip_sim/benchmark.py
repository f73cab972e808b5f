"""Per-tick cost of the plant core [µs]: ``python -m quadmanip_sim.benchmark [--ticks N] [--repeat R]``.

Cases, each from hover with noise on (one draw per tick):

* ``step`` -- ``step(u)`` only (4 right-hand-side evaluations per RK4 substep);
* ``step+measure+truth`` -- what the plant node does per tick: step, measurement, ground truth
  (one extra right-hand-side evaluation for ddq and the force terms);

for the parameter file as is (wind on, linear contact) and for gravity only (wind off, no contact).
Min and median over ``repeat`` runs (and the min in units of one bare ABA call measured in the same run) of ``ticks`` ticks; wall-clock ``time.perf_counter``.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from quadmanip_model.params import Params

from .plant import Plant


def per_tick_us(params: Params, ticks: int, repeat: int, full: bool, substeps: int = 1
                ) -> tuple[float, float]:
    """(min, median) µs per tick over ``repeat`` runs (min: the cost without interference from other
    processes; median: typical on a shared machine)."""
    plant = Plant(params, {'substeps': substeps}, np.random.default_rng(0))
    u = plant.hover_input()
    results = []
    for _ in range(repeat):
        plant.reset()
        t0 = time.perf_counter()
        if full:
            for _ in range(ticks):
                plant.measure()
                plant.truth()
                plant.step(u)
        else:
            for _ in range(ticks):
                plant.step(u)
        results.append((time.perf_counter() - t0) / ticks * 1e6)
    return min(results), statistics.median(results)


def forward_us(params: Params, calls: int, repeat: int) -> tuple[float, float]:
    """(min, median) µs of one bare ``Dynamics.forward`` (ABA) call: the yardstick measured in the
    same run, so that the ratios below survive a loaded machine."""
    plant = Plant(params, {'noise': False})
    q, dq, tau = plant.truth().q, np.zeros(8), np.zeros(8)
    fwd = plant.dynamics.forward
    results = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(calls):
            fwd(q, dq, tau)
        results.append((time.perf_counter() - t0) / calls * 1e6)
    return min(results), statistics.median(results)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--ticks', type=int, default=2000)
    ap.add_argument('--repeat', type=int, default=5)
    args = ap.parse_args(argv)
    base = Params.load()
    cases = {'paper (wind + linear contact)': base,
             'gravity only (no wind, no contact)': base.with_overrides({'wind.enabled': False,
                                                                       'environment.kind': 'none'})}
    fwd = forward_us(base, 10 * args.ticks, args.repeat)
    print('| case | step [µs] | step+measure+truth [µs] | step, 2 substeps [µs] |')
    print('|---|---|---|---|')
    for name, p in cases.items():
        cells = [per_tick_us(p, args.ticks, args.repeat, full, sub)
                 for full, sub in ((False, 1), (True, 1), (False, 2))]
        print(f'| {name} | ' + ' | '.join(f'{lo:.0f} (median {med:.0f}; {lo / fwd[0]:.0f} x ABA)'
                                          for lo, med in cells) + ' |')
    print(f'\nyardstick: one Dynamics.forward (ABA) = {fwd[0]:.1f} µs (median {fwd[1]:.1f})')


if __name__ == '__main__':
    main()
