"""Compile every numba kernel into numba's on-disk cache (``./quadmanip`` runs this after a build).

Building the paper's engine constructs each core that owns a kernel (the plant's RK4 tick,
``Kinematics.evaluate``, ``Regressor.Y``, ``FTRLS.update``), and each compiles or loads its kernel at
construction. Done once here, the first node or test that builds a core loads the cache in ~0.2 s
instead of compiling for seconds.
"""
from __future__ import annotations

import sys
import time


def warm() -> bool:
    """Build the paper engine (compiling the kernels); False when the compiled path is off."""
    from quadmanip_model import compiled

    from .engine import Engine
    from .scenario import load

    Engine(load('paper'))
    return compiled.enabled()


def main() -> int:
    t0 = time.perf_counter()
    on = warm()
    print(f'numba kernels {"ready" if on else "off (numba missing or QUADMANIP_COMPILED=0)"} '
          f'in {time.perf_counter() - t0:.1f} s', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
