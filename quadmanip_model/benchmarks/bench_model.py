"""Per-call cost of the quadmanip_model hot paths (not a test).

Run:  PYTHONPATH=quadmanip_model python quadmanip_model/benchmarks/bench_model.py [--batches 200 --batch 100]

Each entry is the median over ``batches`` of the mean time of ``batch`` back-to-back calls, in
microseconds, at a fixed random state (the same Pinocchio Data reused, as in the 1 kHz loop).
"""
from __future__ import annotations

import argparse
import platform
import time
from typing import Callable

import numpy as np
import pinocchio as pin

from quadmanip_model.dynamics import Dynamics
from quadmanip_model.params import Params
from quadmanip_model.regressor import Regressor, ee_task_jacobian


def per_call_us(fn: Callable[[], object], batches: int, batch: int) -> float:
    for _ in range(batch):  # warm-up
        fn()
    samples = np.empty(batches)
    clock = time.perf_counter_ns
    for b in range(batches):
        t0 = clock()
        for _ in range(batch):
            fn()
        samples[b] = (clock() - t0) / batch
    return float(np.median(samples)) * 1e-3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--batches', type=int, default=200)
    ap.add_argument('--batch', type=int, default=100)
    args = ap.parse_args()

    params = Params.load()
    dyn = Dynamics(params.robot)
    reg = Regressor(params.robot)
    rng = np.random.default_rng(0)
    q = np.r_[rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 2)]
    dq, ddq, tau = rng.normal(size=(3, 8))
    chi, dchi = rng.normal(size=(2, 6))
    Y_out = np.empty((8, reg.n_h))
    cases: list[tuple[str, Callable[[], object]]] = [
        ('M(q)  crba', lambda: dyn.mass_matrix(q)),
        ('C(q,dq)  computeCoriolisMatrix', lambda: dyn.coriolis_matrix(q, dq)),
        ('G(q)  computeGeneralizedGravity', lambda: dyn.gravity(q)),
        ('C dq + G  nonLinearEffects', lambda: dyn.bias(q, dq)),
        ('forward  aba', lambda: dyn.forward(q, dq, tau)),
        ('inverse  rnea', lambda: dyn.inverse(q, dq, ddq)),
        ('energy (kinetic, potential)', lambda: dyn.energy(q, dq)),
        ('ee_placement', lambda: dyn.ee_placement(q)),
        ('J_chi  pinocchio frame Jacobian + ZYX map', lambda: ee_task_jacobian(dyn, q)),
        ('Y_i  computeJointTorqueRegressor (24 col)', lambda: reg.Y_i(q, dq, ddq)),
        ('Y (8x40) full regressor, out=', lambda: reg.Y(q, dq, ddq, chi, dchi, out=Y_out)),
        ('(ref) pin.aba raw binding', lambda: pin.aba(dyn.model, dyn.data, q, dq, tau)),
    ]
    try:
        from quadmanip_model.kinematics import Kinematics
        kin = Kinematics(params.robot)
        cases += [('kinematics.jacobians (J_zeta, J_sigma)', lambda: kin.jacobians(q)),
                  ('kinematics.task_jacobian', lambda: kin.task_jacobian(q))]
    except ImportError:
        pass
    print(f'# python {platform.python_version()}, pinocchio {pin.__version__}, numpy {np.__version__}, '
          f'{platform.processor() or platform.machine()}; median of {args.batches} x {args.batch} calls')
    print('| call | µs |')
    print('|---|---|')
    for name, fn in cases:
        print(f'| {name} | {per_call_us(fn, args.batches, args.batch):.1f} |')


if __name__ == '__main__':
    main()
