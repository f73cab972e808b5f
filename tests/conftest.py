"""Shared fixtures of the integration tests.

Every test that starts ROS nodes runs on its own leased DDS domain with localhost-only discovery, so two
test sessions on one machine never hear each other, and every process it starts is ended at teardown.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from quadmanip_bringup.isolation import acquire_domain


@pytest.fixture(scope="session")
def ros_domain():
    """A leased domain id, applied to this process's environment for the whole session."""
    lease = acquire_domain()
    with lease.applied():
        yield lease
    lease.release()


@pytest.fixture
def rclpy_context(ros_domain):
    """An initialised rclpy context of this process, shut down after the test."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    ctx.try_shutdown()


class ProcessGroup:
    """Child processes started by a test; all of them are ended (TERM, then KILL) at teardown."""

    def __init__(self, env: dict[str, str]):
        self.env = env
        self.procs: list[subprocess.Popen] = []

    def python(self, *args: str, **kw) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, *args], env=self.env, start_new_session=True,
                             stdout=kw.pop("stdout", subprocess.PIPE), stderr=kw.pop("stderr", subprocess.STDOUT),
                             text=True, **kw)
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=5)


@pytest.fixture
def processes(ros_domain):
    group = ProcessGroup(ros_domain.env())
    yield group
    group.close()
