"""The runner's placement options, without starting a graph."""
from __future__ import annotations

import os

import pytest

from quadmanip_bringup.runner import (DEPLOYMENTS, LOCKSTEP_SPIN_US, RunError, _ros_arg, cpu_plan, loop_fifo,
                                     recorder_host, spin_plan)


def test_the_recorder_has_its_own_process_by_default(monkeypatch):
    monkeypatch.delenv("QUADMANIP_RECORDER_HOST", raising=False)
    assert all(recorder_host(d) is None for d in DEPLOYMENTS)
    monkeypatch.setenv("QUADMANIP_RECORDER_HOST", "")
    assert recorder_host("aircraft") is None


@pytest.mark.parametrize("deploy, host", [("aircraft", ["impedance", "dob", "ftrls", "reference"]),
                                          ("processes", ["impedance"]),
                                          ("single", ["plant", "impedance", "dob", "ftrls", "reference"])])
def test_controllers_hosts_it_in_the_first_process_without_the_plant(deploy, host, monkeypatch):
    monkeypatch.setenv("QUADMANIP_RECORDER_HOST", "controllers")
    assert DEPLOYMENTS[deploy][recorder_host(deploy)] == host


def test_an_unknown_host_is_refused_with_the_choices():
    with pytest.raises(RunError, match="'process' or 'controllers'"):
        recorder_host("aircraft", "plant")


def test_parameter_values_as_the_command_line_takes_them():
    assert _ros_arg(True) == "true" and _ros_arg(False) == "false"
    assert _ros_arg(["/a:pkg/msg/T", "/b:pkg/msg/U"]) == "['/a:pkg/msg/T','/b:pkg/msg/U']"
    assert _ros_arg(30000) == "30000" and _ros_arg(0.005) == "0.005" and _ros_arg("/tmp/x") == "/tmp/x"


def test_fault_injection_is_refused_with_a_hosted_recorder(tmp_path, monkeypatch):
    """Killing the hosting process would take the recorder with it: refused before anything starts."""
    from quadmanip_bringup.runner import run_ros
    from quadmanip_bringup.scenario import load
    monkeypatch.setenv("QUADMANIP_RECORDER_HOST", "controllers")
    with pytest.raises(RunError, match="recorder in its own process"):
        run_ros(load("paper", ["duration=1"]), tmp_path / "bag", kill={"impedance+dob+ftrls+reference": 0.5})
    assert not (tmp_path / "bag").exists()


def test_an_unknown_gc_policy_is_refused_before_anything_starts(tmp_path, monkeypatch):
    """``QUADMANIP_GC`` reaches every node process: a typo fails the run once, with the choices,
    not each process at its loop."""
    from quadmanip_bringup.runner import run_ros
    from quadmanip_bringup.scenario import load
    monkeypatch.setenv("QUADMANIP_GC", "frozen")
    with pytest.raises(RunError, match="QUADMANIP_GC='frozen': must be one of freeze, default"):
        run_ros(load("paper", ["duration=1"]), tmp_path / "bag")
    assert not (tmp_path / "bag").exists()


def test_auto_polls_in_lockstep_only_where_each_node_process_has_a_cpu(monkeypatch):
    monkeypatch.delenv("QUADMANIP_SPIN_US", raising=False)
    on = {"plant": LOCKSTEP_SPIN_US, "controllers": LOCKSTEP_SPIN_US}
    off = {"plant": "0", "controllers": "0"}
    assert spin_plan("lockstep", 2, 2) == on and spin_plan("lockstep", 1, 2) == on
    assert spin_plan("lockstep", 5, 2) == off             # `processes` on 2 CPUs: the pollers would starve the rest
    assert spin_plan("realtime", 2, 2) == off
    for v in ("", " ", "auto"):
        assert spin_plan("lockstep", 2, 4, v) == on and spin_plan("realtime", 1, 4, v) == off
    cpus = len(os.sched_getaffinity(0))
    assert spin_plan("lockstep", cpus) == on and spin_plan("lockstep", cpus + 1) == off


def test_a_spin_number_goes_to_every_node_process_in_both_clocks():
    for clock in ("lockstep", "realtime"):
        assert spin_plan(clock, 5, 2, "0") == {"plant": "0", "controllers": "0"}
        assert spin_plan(clock, 5, 2, " 250.5 ") == {"plant": "250.5", "controllers": "250.5"}


def test_a_per_role_spin_polls_in_that_role_only_and_off_elsewhere():
    assert spin_plan(value="controllers:600") == {"plant": "0", "controllers": "600"}
    assert spin_plan(value="plant:400") == {"plant": "400", "controllers": "0"}
    assert spin_plan("realtime", value="plant:400, controllers:600") == {"plant": "400", "controllers": "600"}


@pytest.mark.parametrize("bad", ["gpu:5", "controllers:x", "controllers:-1", "plant:1,plant:2", "controllers:",
                                 "controllers:600,", "abc", "-5", "nan", "inf", "controllers:inf", "Auto"])
def test_a_bad_spin_value_is_refused_with_the_grammar(bad):
    with pytest.raises(RunError, match="QUADMANIP_SPIN_US="):
        spin_plan(value=bad)


def test_a_bad_spin_value_is_refused_before_anything_starts(tmp_path, monkeypatch):
    from quadmanip_bringup.runner import run_ros
    from quadmanip_bringup.scenario import load
    monkeypatch.setenv("QUADMANIP_SPIN_US", "controller:600")
    with pytest.raises(RunError, match="plant:N or controllers:N"):
        run_ros(load("paper", ["duration=1"]), tmp_path / "bag")
    assert not (tmp_path / "bag").exists()


def test_a_bad_spin_when_is_refused_before_anything_starts(tmp_path, monkeypatch):
    from quadmanip_bringup.runner import run_ros
    from quadmanip_bringup.scenario import load
    monkeypatch.setenv("QUADMANIP_SPIN_WHEN", "later")
    with pytest.raises(RunError, match="QUADMANIP_SPIN_WHEN='later': must be one of now, due"):
        run_ros(load("paper", ["duration=1"]), tmp_path / "bag")
    assert not (tmp_path / "bag").exists()


def test_no_affinity_by_default(monkeypatch):
    monkeypatch.delenv("QUADMANIP_CPU_AFFINITY", raising=False)
    assert cpu_plan() is None and cpu_plan("none") is None


@pytest.mark.parametrize("mode, plant, controllers, recorder", [
    ("split", {3}, {5, 7}, {3}), ("split-recorder-free", {3}, {5, 7}, None),
    ("split-recorder-controllers", {3}, {5, 7}, {5, 7}), ("together", {3}, {3}, {5, 7})])
def test_each_affinity_mode_places_the_roles_on_the_cpus_this_process_may_use(mode, plant, controllers, recorder,
                                                                           monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {7, 3, 5})
    assert cpu_plan(mode) == {"plant": plant, "controllers": controllers, "recorder": recorder}


def test_affinity_needs_two_cpus(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {1})
    assert cpu_plan("together") is None


def test_an_unknown_affinity_is_refused_with_the_choices():
    with pytest.raises(RunError, match="must be 'none' or one of split, split-recorder-free, "
                                       "split-recorder-controllers, together"):
        cpu_plan("shared")


def test_a_bad_affinity_is_refused_before_anything_starts(tmp_path, monkeypatch):
    from quadmanip_bringup.runner import run_ros
    from quadmanip_bringup.scenario import load
    monkeypatch.setenv("QUADMANIP_CPU_AFFINITY", "shared")
    with pytest.raises(RunError, match="QUADMANIP_CPU_AFFINITY='shared'"):
        run_ros(load("paper", ["duration=1"]), tmp_path / "bag")
    assert not (tmp_path / "bag").exists()


def test_controllers_sharing_the_plants_cpu_run_one_priority_above_it():
    together = {"plant": {0}, "controllers": {0}, "recorder": {1}}
    split = {"plant": {0}, "controllers": {1}, "recorder": {0}}
    assert (loop_fifo(50, "plant", together), loop_fifo(50, "controllers", together)) == (50, 51)
    assert (loop_fifo(50, "plant", split), loop_fifo(50, "controllers", split)) == (50, 50)
    assert loop_fifo(50, "controllers", {}) == 50


def test_auto_does_not_poll_where_the_node_processes_share_a_cpu():
    """``together`` in lockstep: two polling processes on one CPU would take it from each other."""
    off = {"plant": "0", "controllers": "0"}
    assert spin_plan("lockstep", 2, cpus=1, value="auto") == off
