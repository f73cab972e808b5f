"""Two runs on one machine never hear each other: leased domain ids differ, and a talker on one leased
domain is heard on its own domain but not on another."""
from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ProcessGroup
from quadmanip_bringup.isolation import acquire_domain

HERE = Path(__file__).parent


def test_leases_are_exclusive_across_processes():
    a = acquire_domain()
    try:
        code = ("import sys; from quadmanip_bringup.isolation import acquire_domain\n"
                f"try:\n    acquire_domain(preferred={a.domain_id})\nexcept RuntimeError:\n    sys.exit(3)\n")
        assert subprocess.run([sys.executable, "-c", code]).returncode == 3
        b = acquire_domain()
        assert b.domain_id != a.domain_id
        env = b.env({})
        assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["ROS_DOMAIN_ID"] == str(b.domain_id)
        b.release()
    finally:
        a.release()


def _wait_line(proc, want: str, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        r, _, _ = select.select([proc.stdout], [], [], 0.1)
        if r and proc.stdout.readline().strip() == want:
            return True
    return False


@pytest.mark.ros
def test_talker_is_heard_only_on_its_own_domain():
    a, b = acquire_domain(), acquire_domain()
    groups = []
    try:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
        ga, gb = ProcessGroup(a.env(env)), ProcessGroup(b.env(env))
        groups += [ga, gb]
        talker = ga.python(str(HERE / "ros_talker.py"))
        same = ga.python(str(HERE / "ros_talker.py"), "listen")
        other = gb.python(str(HERE / "ros_talker.py"), "listen")
        for p in (talker, same, other):
            assert _wait_line(p, "ready", 20), "helper process did not start"
        # positive control first: the same-domain listener hears the talker ...
        assert _wait_line(same, "heard", 20), f"listener on domain {a.domain_id} heard nothing"
        # ... and in the same (now known to be sufficient) time the other domain hears nothing.
        assert not _wait_line(other, "heard", 3.0), f"domain {b.domain_id} heard domain {a.domain_id}"
    finally:
        for g in groups:
            g.close()
        a.release()
        b.release()
