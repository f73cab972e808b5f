"""warm_kernels' stale-cache rule: the cached kernels go when any kernel source changes (tmp_path only)."""
from __future__ import annotations

from quadmanip_bringup import warm_kernels as wk


def _tree(tmp_path):
    a = tmp_path / 'pkg_a' / 'compiled.py'
    b = tmp_path / 'pkg_b' / 'compiled_stage.py'
    for p, text in ((a, 'def f(): pass\n'), (b, 'def g(): pass\n')):
        p.parent.mkdir()
        p.write_text(text)
        cache = p.parent / '__pycache__'
        cache.mkdir()
        for name in (f'{p.stem}.f-3.py311.nbi', f'{p.stem}.f-3.py311.0.nbc', f'{p.stem}.cpython-311.pyc',
                     'other.f-3.py311.nbi'):
            (cache / name).write_text('x')
    return [a, b], tmp_path / 'pkg_a' / '__pycache__' / wk.STAMP_NAME


def _numba_files(paths):
    return sorted(f.name for f in wk.cache_files(paths))


def test_first_warm_up_clears_and_a_recorded_stamp_keeps(tmp_path) -> None:
    paths, stamp = _tree(tmp_path)
    assert len(_numba_files(paths)) == 4            # .nbi and .nbc of both modules, not .pyc or other.*
    assert wk.clear_if_changed(paths, stamp) == (True, 4)      # no stamp yet: unknown, so cleared
    assert _numba_files(paths) == []
    assert (paths[0].parent / '__pycache__' / 'compiled.cpython-311.pyc').exists()
    assert (paths[0].parent / '__pycache__' / 'other.f-3.py311.nbi').exists()
    wk.write_stamp(paths, stamp)
    (paths[1].parent / '__pycache__' / 'compiled_stage.g-1.py311.nbi').write_text('x')
    assert wk.clear_if_changed(paths, stamp) == (False, 0)     # unchanged sources: the cache stays
    assert _numba_files(paths) == ['compiled_stage.g-1.py311.nbi']


def test_a_change_in_one_kernel_file_clears_every_kernel_cache(tmp_path) -> None:
    """The dependent module's cache goes too: numba would not notice the callee's change."""
    paths, stamp = _tree(tmp_path)
    wk.write_stamp(paths, stamp)
    paths[0].write_text('def f(): return 1\n')
    assert wk.clear_if_changed(paths, stamp) == (True, 4)
    assert _numba_files(paths) == []


def test_every_project_module_with_a_kernel_is_listed() -> None:
    """KERNEL_MODULES is every module of the packages that defines an @njit kernel."""
    paths = wk.kernel_sources()
    assert [p.name for p in paths] == [m.rsplit('.', 1)[1] + '.py' for m in wk.KERNEL_MODULES]
    root = paths[0].parents[2]                      # <root>/quadmanip_model/quadmanip_model/compiled.py
    found = {f.resolve() for f in root.glob('quadmanip_*/quadmanip_*/*.py') if '@njit' in f.read_text()}
    assert found == set(paths)
