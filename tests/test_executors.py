"""Every executor of ``quadmanip_ros.spin.run_nodes`` (QUADMANIP_EXECUTOR = single | events | lean) ends a
node container cleanly (exit 0, the shutdown path run to its end) on SIGINT and on SIGTERM while the
lockstep loop is busy, and when the plant itself ends the run (``exit_on_complete``)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.ros
NODES = ["plant", "impedance", "dob", "ftrls", "reference"]


def _container(ros_domain, executor: str, *params: str) -> subprocess.Popen:
    env = ros_domain.env()
    env["QUADMANIP_EXECUTOR"] = executor
    env["PYTHONUNBUFFERED"] = "1"
    return subprocess.Popen([sys.executable, "-m", "quadmanip_bringup.container", *NODES, "--", "--ros-args",
                             "-p", "clock:=lockstep", "-p", "wait_for_subscribers:=4", *params],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def _wait_for(proc: subprocess.Popen, text: str, timeout: float = 90.0) -> list[str]:
    lines = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return lines
    raise AssertionError(f"{text!r} not seen; output:\n{''.join(lines[-30:])}")


def _finish(proc: subprocess.Popen, timeout: float = 30.0) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        raise AssertionError(f"the container did not stop within {timeout} s:\n{out[-3000:]}") from None
    return out


@pytest.mark.parametrize("executor", ["single", "events", "lean"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_stops_a_busy_container_cleanly(ros_domain, executor, sig):
    proc = _container(ros_domain, executor, "-p", "duration:=600.0")
    try:
        _wait_for(proc, "PROGRESS 500 ")       # the lockstep loop is running
        os.killpg(proc.pid, sig)
        out = _finish(proc)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, out[-3000:]
    assert "PUBLISHED " in out, "the shutdown path of run_nodes ran to its end"


@pytest.mark.parametrize("executor", ["single", "lean"])
def test_plant_ends_the_run_itself(ros_domain, executor):
    proc = _container(ros_domain, executor, "-p", "duration:=0.6", "-p", "exit_on_complete:=true")
    out = _finish(proc, timeout=120.0)
    assert proc.returncode == 0, out[-3000:]
    assert "SCENARIO_COMPLETE" in out and "PUBLISHED " in out
    if executor == "lean":
        assert "EXECUTOR_STATS " in out
