"""Compile every numba kernel into numba's on-disk cache (``./quadmanip`` runs this after a build).

Building the paper's engine constructs each core that owns a kernel (the plant's RK4 tick and truth,
the three controller and estimator stages, ``Kinematics.evaluate``, ``Regressor.Y``, ``FTRLS.update``),
and each compiles or loads its kernel at construction; three ticks of it compile the engine's fused
block (``compiled_engine.run_block``). Done once here, the first node or test that
builds a core loads the cache in ~0.2 s instead of compiling for seconds.

Stale caches: numba invalidates a cached kernel only when its *own* source file changes, not when a
kernel it calls in another file does, and it freezes the module globals it reads (e.g. the
``KinematicState`` offsets of ``quadmanip_model.compiled``) into the cached code (numba's "Notes on
Caching"). Our kernels call across files (``compiled_impedance.tick`` -> ``compiled.kinematics_evaluate``
-> ...), so an edit of one kernel file could leave another file's cached kernel running the old code,
silently. Before warming, every cached kernel of ``KERNEL_MODULES`` is therefore deleted whenever the
fingerprint (SHA-256) of those source files differs from the one recorded after the last warm-up.
Only numba's default cache location (``__pycache__`` beside each module) is handled; with
``NUMBA_CACHE_DIR`` set the caches are left alone and a line says so.
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import time
from pathlib import Path
from typing import Iterable, Sequence

#: every module that defines numba kernels (a change in any of them can change the others' code)
KERNEL_MODULES = ('quadmanip_model.compiled', 'quadmanip_sim.compiled_rhs', 'quadmanip_control.compiled_qdd',
                  'quadmanip_control.compiled_dob', 'quadmanip_control.compiled_impedance',
                  'quadmanip_control.compiled_reference', 'quadmanip_estimation.compiled_ftrls',
                  'quadmanip_estimation.compiled_estimator', 'quadmanip_bringup.compiled_engine')
STAMP_NAME = 'quadmanip_kernel_sources.sha256'


def kernel_sources(modules: Sequence[str] = KERNEL_MODULES) -> list[Path]:
    """The source files of ``modules``, found without importing them (importing compiles nothing,
    but keep this step free of numba altogether)."""
    out = []
    for name in modules:
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.origin:
            raise RuntimeError(f'kernel module {name!r} not found')
        out.append(Path(spec.origin).resolve())
    return out


def fingerprint(paths: Iterable[Path]) -> str:
    """SHA-256 over the names and contents of ``paths`` (in the given order)."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(b'\0')
        h.update(p.read_bytes())
        h.update(b'\0')
    return h.hexdigest()


def cache_files(paths: Iterable[Path]) -> list[Path]:
    """numba's cache files (index ``.nbi``, object code ``.nbc``) of the modules at ``paths``, in
    their default location ``__pycache__/<module>.<function>-<line>.py<ver>.nb[ic]``."""
    out = []
    for p in paths:
        d = p.parent / '__pycache__'
        if d.is_dir():
            out += sorted(f for f in d.iterdir() if f.name.startswith(p.stem + '.') and f.suffix in ('.nbi', '.nbc'))
    return out


def clear_if_changed(paths: Sequence[Path], stamp: Path) -> tuple[bool, int]:
    """Delete the cache files of ``paths`` when their fingerprint differs from the one in ``stamp``
    (or there is none). Returns (changed, files deleted). The stamp is written by ``write_stamp``
    once the kernels are compiled again."""
    current = fingerprint(paths)
    recorded = stamp.read_text().strip() if stamp.is_file() else None
    if recorded == current:
        return False, 0
    files = cache_files(paths)
    for f in files:
        f.unlink(missing_ok=True)
    return True, len(files)


def write_stamp(paths: Sequence[Path], stamp: Path) -> None:
    stamp.parent.mkdir(parents=True, exist_ok=True)
    stamp.write_text(fingerprint(paths) + '\n')


def warm() -> bool:
    """Build the paper engine (compiling the kernels; the reference's kernel compiles when
    ``quadmanip_control.reference`` is imported) and fly it 3 ticks (tick 0 per tick, then the fused
    block of ``compiled_engine``, which compiles there); False when the compiled path is off."""
    from quadmanip_model import compiled

    from .engine import Engine
    from .scenario import load

    Engine(load('paper')).run(ticks=3)
    return compiled.enabled()


def main() -> int:
    t0 = time.perf_counter()
    paths = kernel_sources()
    stamp = paths[0].parent / '__pycache__' / STAMP_NAME
    default_location = not os.environ.get('NUMBA_CACHE_DIR')
    if default_location:
        changed, n = clear_if_changed(paths, stamp)
        if changed and n:
            print(f'kernel sources changed: {n} cached kernel files removed', file=sys.stderr)
    else:
        print('NUMBA_CACHE_DIR is set: stale kernel caches are not cleared', file=sys.stderr)
    on = warm()
    if on and default_location:
        write_stamp(paths, stamp)
    print(f'numba kernels {"ready" if on else "off (numba missing or QUADMANIP_COMPILED=0)"} '
          f'in {time.perf_counter() - t0:.1f} s', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
