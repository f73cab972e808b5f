"""Repair the CMake exports of the ROS 2 Jazzy PyPI wheels so that rosidl packages build in this venv.

The wheels were built on a manylinux image: their exported ``*.cmake`` files hard-code that machine's
Python include directory and numpy include directory (``/opt/python/cpXY-cpXY/...``). CMake then fails
with "includes non-existent path". This rewrites those two paths, in every ``share/**/*.cmake`` of the
venv, to this interpreter's include directory and ``numpy.get_include()``. Idempotent: a file that no
longer names ``/opt/python`` is left untouched.
"""
from __future__ import annotations

import pathlib
import re
import sys
import sysconfig

import numpy


def main() -> int:
    prefix = pathlib.Path(sys.prefix)
    py_inc = sysconfig.get_paths()["include"]
    np_inc = numpy.get_include()
    np_pat = re.compile(r"/opt/python/cp\d+-cp\d+/lib/python3\.\d+/site-packages/numpy/_core/include")
    py_pat = re.compile(r"/opt/python/cp\d+-cp\d+/include/python3\.\d+")
    changed = 0
    for path in (prefix / "share").rglob("*.cmake"):
        text = path.read_text(errors="surrogateescape")
        if "/opt/python" not in text:
            continue
        new = py_pat.sub(py_inc, np_pat.sub(np_inc, text))
        if new != text:
            path.write_text(new, errors="surrogateescape")
            changed += 1
    print(f"fix_ros_wheel_cmake: rewrote {changed} file(s) (python include {py_inc}, numpy include {np_inc})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
