"""``QUADMANIP_RT_PRIORITY``: the loop's node processes in SCHED_FIFO (quadmanip_bringup.runner).
The values it takes, the clear error where the machine does not allow it, and, in a real run, that
every thread of the plant and of the flight computer runs SCHED_FIFO at that priority (Fast DDS's
threads inherit it) while the recorder stays in the normal class. Also how the loops poll
(QUADMANIP_SPIN_US, QUADMANIP_SPIN_WHEN) as a real run reports it."""
from __future__ import annotations

import json
import subprocess

import pytest

from quadmanip_bringup import runner
from quadmanip_bringup.runner import (PlantFault, RunError, check_rt_priority, rt_priority, rt_refusal, run_ros,
                                      scheduling_of)
from quadmanip_bringup.scenario import load


def test_values():
    assert rt_priority("lockstep", "off") == (None, False) and rt_priority("realtime", "off") == (None, False)
    # auto (also empty): SCHED_FIFO in realtime where allowed, none in lockstep
    for v in ("auto", "", " auto "):
        assert rt_priority("realtime", v) == (50, False) and rt_priority("lockstep", v) == (None, False)
    assert rt_priority("lockstep", "50") == (50, True) and rt_priority("realtime", "1") == (1, True)
    assert rt_priority("realtime", "98") == (98, True)
    for bad in ("0", "99", "-3", "high", "5.5", "050"):
        with pytest.raises(RunError, match="QUADMANIP_RT_PRIORITY"):
            rt_priority("realtime", bad)


def test_env_default_is_auto(monkeypatch):
    monkeypatch.delenv("QUADMANIP_RT_PRIORITY", raising=False)
    assert rt_priority("realtime") == (50, False) and rt_priority("lockstep") == (None, False)
    monkeypatch.setenv("QUADMANIP_RT_PRIORITY", "40")
    assert rt_priority("lockstep") == (40, True)


def _refused(*a, **kw):
    return subprocess.CompletedProcess(a, 3, stdout="[Errno 1] Operation not permitted\n", stderr="")


def test_refused_says_why(monkeypatch):
    monkeypatch.setattr(runner.subprocess, "run", _refused)
    with pytest.raises(RunError, match=r"SCHED_FIFO is not permitted here \(\[Errno 1\] Operation not permitted\).*"
                                       r"CAP_SYS_NICE.*'off'"):
        check_rt_priority(50)
    assert rt_refusal(50) == "[Errno 1] Operation not permitted"


def _run_to_the_end(out, clock: str, duration: float = 0.3) -> dict:
    """``run_ros`` of the paper scenario on ``aircraft`` without recording; its result.

    In realtime a stall of the machine can delay a command past the plant's 50 ms watchdog (session
    16's CI: 1 tick held, in the normal class; session 21's: 3 ticks, in a `quadmanip run`); the run
    is then a failed flight that ran to its end (``PlantFault``), which is not what these tests are
    about. What they are about is in its result all the same; any other failure fails them."""
    try:
        return run_ros(load("paper", [f"duration={duration:g}"]), out, deploy="aircraft", clock=clock,
                       record=False)
    except PlantFault as fault:
        if clock != "realtime":         # a lockstep run waits for every command: no excuse there
            raise
        assert "command failsafe tripped" in str(fault), fault
        return fault.result


@pytest.mark.ros
def test_auto_where_refused_runs_in_the_normal_class_and_says_so(tmp_path, monkeypatch, capfd):
    real_run = subprocess.run

    def run(cmd, *a, **kw):        # only the runner's probe is refused; the processes start as usual
        if isinstance(cmd, list) and "os.SCHED_FIFO" in " ".join(map(str, cmd)):
            return _refused(cmd)
        return real_run(cmd, *a, **kw)
    monkeypatch.setattr(runner.subprocess, "run", run)
    monkeypatch.delenv("QUADMANIP_RT_PRIORITY", raising=False)
    res = _run_to_the_end(tmp_path / "bag", clock="realtime")
    assert res["rt_priority"] is None and "not permitted here" in res["rt_note"]
    assert "note: the node processes run in the normal scheduling class" in capfd.readouterr().err
    assert all("SCHED_FIFO" not in s["policy"] for s in res["scheduling"].values()), res["scheduling"]


def test_scheduling_of_this_process_and_a_gone_one():
    import os
    me = scheduling_of(os.getpid())
    assert me["threads"] >= 1 and sum(me["policy"].values()) == me["threads"]
    assert scheduling_of(2 ** 22 + 12345) is None


def _fifo_allowed() -> bool:
    try:
        check_rt_priority(50)
    except RunError:
        return False
    return True


@pytest.mark.ros
def test_a_run_with_the_loop_in_sched_fifo(tmp_path, monkeypatch):
    if not _fifo_allowed():
        pytest.skip("SCHED_FIFO is not permitted on this machine (needs root or CAP_SYS_NICE)")
    monkeypatch.setenv("QUADMANIP_RT_PRIORITY", "50")
    res = run_ros(load("paper", ["duration=0.5"]), tmp_path / "bag", deploy="aircraft")
    assert res["rt_priority"] == 50
    sched = res["scheduling"]
    ctrl = "impedance+dob+ftrls+reference"
    assert set(sched) == {"plant", ctrl, "recorder"}, sched
    for name in ("plant", ctrl):
        s = sched[name]
        assert s["threads"] > 1, s                       # rclpy and Fast DDS threads are there too
        assert s["policy"] == {"SCHED_FIFO": s["threads"]} and s["priority"] == {50: s["threads"]}, (name, s)
    assert "SCHED_FIFO" not in sched["recorder"]["policy"], sched["recorder"]
    for name in ("plant", ctrl):        # switched as its loop started, every thread it had then
        line = [ln for ln in (tmp_path / "bag" / "logs" / f"{name}.log").read_text().splitlines()
                if ln.startswith("SCHED ")]
        assert len(line) == 1, line
        got = json.loads(line[0][len("SCHED "):])
        assert got["priority"] == 50 and got["set"] == got["threads"] > 1 and not got["failed"], got
    # the default (auto): SCHED_FIFO in realtime, the normal class in lockstep; off: never
    monkeypatch.delenv("QUADMANIP_RT_PRIORITY")
    for clock, want in (("realtime", 50), ("lockstep", None)):
        res = _run_to_the_end(tmp_path / f"auto-{clock}", clock)
        assert res["rt_priority"] == want and res["rt_note"] is None
        assert res["scheduling"]["plant"]["policy"] == ({"SCHED_FIFO": res["scheduling"]["plant"]["threads"]}
                                                        if want else {"SCHED_OTHER": res["scheduling"]["plant"]["threads"]})
    monkeypatch.setenv("QUADMANIP_RT_PRIORITY", "off")
    res = _run_to_the_end(tmp_path / "off", "realtime")
    assert res["rt_priority"] is None
    assert all("SCHED_FIFO" not in s["policy"] for s in res["scheduling"].values()), res["scheduling"]


def _quadmanip_run_realtime(out, env: dict, duration: float) -> tuple[subprocess.CompletedProcess, dict]:
    """``quadmanip run --clock realtime`` in a child with ``env``: it must run to the end. (result, run.json)

    A realtime flight on a machine that takes the vCPUs away can trip the plant's command failsafe for
    a few ticks (CI of session 21: 3 ticks held in a 0.5 s run) and end as a failed flight, exit 1,
    with run.json written all the same. That is the failsafe's job, not what these tests are about;
    any other failure fails them."""
    import sys
    r = subprocess.run([sys.executable, "-m", "quadmanip_bringup.cli", "run", "--clock", "realtime",
                        "--duration", f"{duration:g}", "--no-report", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, env=env, start_new_session=True)
    last = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""
    tripped = last.startswith("quadmanip run: FAILED: the plant reported a fault: command failsafe tripped")
    assert r.returncode == 0 or (r.returncode == 1 and tripped), r.stderr[-3000:]
    info = json.loads((out / "run.json").read_text())
    assert (info["plant_fault"] is not None) == tripped, info["plant_fault"]
    return r, info


@pytest.mark.ros
def test_quadmanip_run_says_how_the_loop_ran_and_keeps_it_in_run_json(tmp_path):
    import os
    allowed = _fifo_allowed()
    env = {k: v for k, v in os.environ.items() if k != "QUADMANIP_RT_PRIORITY"}
    r, info = _quadmanip_run_realtime(tmp_path / "bag", env, 0.3)
    if allowed:
        assert info["rt_priority"] == 50 and info["rt_note"] is None
        assert "the plant and controller loops ran in SCHED_FIFO 50" in r.stderr
    else:
        assert info["rt_priority"] is None and "not permitted here" in info["rt_note"]
        assert "note: the node processes run in the normal scheduling class" in r.stderr


@pytest.mark.ros
def test_quadmanip_run_polls_when_due_in_every_loop_process_and_says_so(tmp_path):
    """QUADMANIP_SPIN_US + QUADMANIP_SPIN_WHEN=due reach each node process (its SPIN line at the end),
    the run says how its loops polled, and run.json keeps it."""
    import os
    env = {**os.environ, "QUADMANIP_SPIN_US": "200", "QUADMANIP_SPIN_WHEN": "due"}
    out = tmp_path / "bag"
    r, info = _quadmanip_run_realtime(out, env, 0.5)
    assert info["spin_us"] == {"plant": "200", "controllers": "200"} and info["spin_when"] == "due"
    assert "polled their inputs around the time the next input was due" in r.stderr
    spins = {}
    for log in (out / "logs").glob("*.log"):
        for line in log.read_text(errors="replace").splitlines():
            if line.startswith("SPIN "):
                spins[log.stem] = json.loads(line[len("SPIN "):])
    assert set(spins) == {"plant", "impedance+dob+ftrls+reference"}, spins
    for s in spins.values():
        assert s["us"] == 200.0 and s["when"] == "due"
        assert s["period_us"] is not None and 500 < s["period_us"] < 2000, s   # the 1 kHz ticks found


@pytest.mark.ros
def test_quadmanip_run_with_the_loop_on_one_cpu_says_where_and_how_it_ran(tmp_path):
    """QUADMANIP_CPU_AFFINITY=together: the plant and the controllers on the first CPU, the recorder on
    the others; in SCHED_FIFO the controllers one priority above the plant. Read back from the
    processes themselves (every thread's scheduling and affinity at the scenario's end), said by the
    run and kept in run.json."""
    import os
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("needs 2 CPUs")
    allowed = _fifo_allowed()
    env = {**{k: v for k, v in os.environ.items() if k != "QUADMANIP_RT_PRIORITY"},
           "QUADMANIP_CPU_AFFINITY": "together"}
    r, info = _quadmanip_run_realtime(tmp_path / "bag", env, 0.5)
    want = {"plant": cpus[:1], "controllers": cpus[:1], "recorder": cpus[1:]}
    assert info["cpu_affinity"] == want, info["cpu_affinity"]
    assert ("quadmanip run: CPUs per role (QUADMANIP_CPU_AFFINITY): plant "
            f"{cpus[0]}, controllers {cpus[0]}, recorder {','.join(map(str, cpus[1:]))}") in r.stderr
    if allowed:
        assert info["rt_priorities"] == {"plant": 50, "controllers": 51}, info
        assert "the loops ran in SCHED_FIFO: plant 50, controllers 51" in r.stderr
    else:
        assert info["rt_priorities"] is None
    for name, role in (("plant", "plant"), ("impedance+dob+ftrls+reference", "controllers")):
        line = [ln for ln in (tmp_path / "bag" / "logs" / f"{name}.log").read_text().splitlines()
                if ln.startswith("SCHED ")]
        if allowed:     # switched as its loop started, at its role's priority
            got = json.loads(line[0][len("SCHED "):])
            assert got["priority"] == info["rt_priorities"][role] and not got["failed"], got


@pytest.mark.ros
def test_the_processes_of_a_run_on_one_cpu_are_placed_there(tmp_path, monkeypatch):
    import os
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("needs 2 CPUs")
    monkeypatch.setenv("QUADMANIP_CPU_AFFINITY", "together")
    seen = {}
    real = runner.scheduling_of

    def spy(pid):                        # at the scenario's end, while every process is alive
        seen[pid] = sorted(os.sched_getaffinity(pid))
        return real(pid)
    monkeypatch.setattr(runner, "scheduling_of", spy)
    res = _run_to_the_end(tmp_path / "bag", "lockstep")             # no recorder: the two node processes
    assert res["spin_us"] == {"plant": "0", "controllers": "0"}      # auto: no polling on a shared CPU
    assert list(seen.values()) == [cpus[:1], cpus[:1]], seen
    assert res["cpu_affinity"] == {"plant": cpus[:1], "controllers": cpus[:1], "recorder": cpus[1:]}
