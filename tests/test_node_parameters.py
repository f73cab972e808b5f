"""Nodes validate their parameters at start-up: a bad value is refused with a message naming the key,
the value and what is allowed (exit code 2, no traceback), including the DOb robustness constraint
eq:gi_gv, which names the axis."""
from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.ros


def _container(env, nodes, *params):
    args = []
    for p in params:
        args += ["-p", p]
    return subprocess.run([sys.executable, "-m", "quadmanip_bringup.container", *nodes, "--", "--ros-args", *args],
                          env=env, capture_output=True, text=True, timeout=120)


def test_negative_mass_is_refused_naming_the_key(ros_domain):
    r = _container(ros_domain.env(), ["dob"], "robot.base.mass:=-1.0")
    assert r.returncode == 2, r.stdout + r.stderr
    assert "robot.base.mass" in r.stderr and "-1.0" in r.stderr and "> 0" in r.stderr
    assert "Traceback" not in r.stderr


def test_wrong_vector_length_is_refused(ros_domain):
    r = _container(ros_domain.env(), ["impedance"], "control.impedance.stiffness:=[20.0, 20.0]")
    assert r.returncode == 2, r.stdout + r.stderr
    assert "control.impedance.stiffness" in r.stderr and "6" in r.stderr


def test_dob_bandwidth_violating_gi_gv_is_refused_naming_the_axis(ros_domain):
    # g_z = 1000 rad/s with the file's M_n: alpha g far above g_v / 2 = 50 rad/s
    r = _container(ros_domain.env(), ["dob"], "control.dob.zeta_bandwidth:=[2.0, 2.0, 1000.0, 10.0, 20.0, 20.0]")
    assert r.returncode == 2, r.stdout + r.stderr
    assert "gi_gv" in r.stderr or "g_v" in r.stderr, r.stderr
    assert "'z'" in r.stderr or " z " in r.stderr or "axis z" in r.stderr, r.stderr
