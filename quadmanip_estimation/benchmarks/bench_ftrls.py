"""Benchmark (not a test): microseconds per FTRLS update and per ContactEstimator tick (median).

    PYTHONPATH=quadmanip_model:quadmanip_estimation python quadmanip_estimation/benchmarks/bench_ftrls.py

Prints a Markdown table (for docs/performance.md, "## Estimation (per update, µs)").
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np

from quadmanip_estimation.ftrls import FTRLS


def _median_us(fn, n: int) -> tuple[float, float]:
    ts = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter()
        fn(k)
        ts[k] = time.perf_counter() - t0
    return float(np.median(ts) * 1e6), float(np.percentile(ts, 99) * 1e6)


def bench_ftrls(n_h: int, n: int = 20000, **kw) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    h = rng.standard_normal(n_h)
    Ys = rng.standard_normal((64, 8, n_h))
    taus = np.einsum('kij,j->ki', Ys, h)
    f = FTRLS(n_h, 0.8, 5.0, 1e-3, R0_inv=1e-2, floor=1e-6, **kw)
    for k in range(200):
        f.update(Ys[k % 64], taus[k % 64])
    return _median_us(lambda k: f.update(Ys[k % 64], taus[k % 64]), n)


def bench_estimator(n: int = 5000, **overrides) -> tuple[float, float] | None:
    try:
        from quadmanip_model.params import Params
        from quadmanip_estimation.estimator import ContactEstimator
    except ImportError:
        return None
    import importlib.util
    import pathlib
    import sys
    spec = importlib.util.spec_from_file_location(
        'qe_synthetic', pathlib.Path(__file__).parents[1] / 'test' / 'synthetic.py')
    syn = importlib.util.module_from_spec(spec)
    sys.modules['qe_synthetic'] = syn
    spec.loader.exec_module(syn)
    p = Params.load()
    est = ContactEstimator(p, warmup_time=0.0, **overrides)
    samples = [syn.trajectory(k * 1e-3) for k in range(n)]
    tau = np.array([0.0, 0.0, 12.0, 0.0, 0.0, 0.0, 0.01, 0.01])
    for k in range(200):
        est.step(samples[k][0], tau)
    return _median_us(lambda k: est.step(samples[k][0], tau), n)


def main() -> None:
    print(f'# {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, '
          f'python {platform.python_version()}, numpy {np.__version__}, load {os.getloadavg()[0]:.2f}')
    print('| what | n_h (estimated) | median µs | p99 µs |')
    print('|---|---|---|---|')
    for n_h in (16, 24, 40):
        med, p99 = bench_ftrls(n_h)
        print(f'| FTRLS.update (8 rows) | {n_h} | {med:.1f} | {p99:.1f} |')
    med, p99 = bench_ftrls(40, mode='factor')
    print(f'| FTRLS.update, mode factor | 40 | {med:.1f} | {p99:.1f} |')
    for label, ov, ne in (('ContactEstimator.step (default: SVF, inertial known)', {}, 16),
                          ('ContactEstimator.step, inertial_parameters=all', {'inertial_parameters': 'all'}, 40)):
        r = bench_estimator(**ov)
        if r is not None:
            print(f'| {label} | {ne} | {r[0]:.1f} | {r[1]:.1f} |')


if __name__ == '__main__':
    main()
