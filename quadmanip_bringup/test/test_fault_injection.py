"""Kill a node mid-run (issue 'Reliability', the failsafe chain of docs/integration.md).

`processes` deployment (each node its own process), lockstep, paper scenario; the runner SIGKILLs one
node process at sim time T_KILL (``run_ros(kill=...)``, the CLI's ``--kill NODE@S``) and lets the
others run to the scenario's end:
- impedance killed: the DOb node's acceleration-command watchdog trips and it holds the pose it had
  at the trip; the vehicle stays within 0.5 m of it for 5 s;
- estimator killed: the impedance node's estimate watchdog trips; the run continues with a zero
  contact wrench, every later command flagged degraded (status bit 8);
- DOb killed: the plant's command watchdog applies its documented policy (docs/integration.md).
"""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_bringup import bagdata as bd
from quadmanip_bringup.runner import RunError, parse_kill, run_ros
from quadmanip_bringup.scenario import load

pytestmark = pytest.mark.ros

T_KILL = 2.0
HOLD_S = 5.0
DURATION = T_KILL + HOLD_S + 0.5
STATUS_ESTIMATE_STALE = 8


def _run(tmp_path, node):
    scenario = load("paper", [f"duration={DURATION}"])
    out = tmp_path / "bag"
    res = run_ros(scenario, out, deploy="processes", kill={node: T_KILL})
    assert [k["process"] for k in res["killed"]] == [node]
    assert T_KILL <= res["killed"][0]["at_s"] < T_KILL + 1.0
    return res, bd.load_run(out, (bd.GROUND_TRUTH, bd.ACTUATOR_CMD, bd.REFERENCE,
                                  f"{bd.NAMESPACE}/control/joint_accel_cmd"))


def test_kill_impedance_vehicle_holds_position(tmp_path):
    res, run = _run(tmp_path, "impedance")
    gt = run[bd.GROUND_TRUTH]
    t_kill = res["killed"][0]["at_s"]
    assert gt.tick[-1] == int(round(DURATION * 1000)) - 1, "the plant did not reach the scenario end"
    p = gt["q"][:, :3]
    k0 = int(np.searchsorted(gt.t, t_kill))
    window = (gt.t >= t_kill) & (gt.t <= t_kill + HOLD_S)
    drift = np.linalg.norm(p[window] - p[k0], axis=1).max()
    print(f"\nimpedance killed at {t_kill:.2f} s: max drift over {HOLD_S} s = {drift:.3f} m")
    assert drift <= 0.5
    assert np.all(np.isfinite(gt["q"]))
    # the DOb flagged its failsafe hold on the commands after the kill
    cmd = run[bd.ACTUATOR_CMD]
    assert np.any(cmd["status"][cmd.t > t_kill + 1.0].astype(int) & 2)


def test_kill_estimator_run_continues_degraded(tmp_path):
    res, run = _run(tmp_path, "ftrls")
    acc = run[f"{bd.NAMESPACE}/control/joint_accel_cmd"]
    t_kill = res["killed"][0]["at_s"]
    assert acc.tick[-1] == int(round(DURATION * 1000)) - 1, "the impedance node stopped"
    status = acc["status"].astype(int)
    late = acc.t > t_kill + 1.5
    assert np.all(status[late] & STATUS_ESTIMATE_STALE), "commands after the kill not flagged degraded"
    assert not np.any(status[acc.t < t_kill - 0.5] & STATUS_ESTIMATE_STALE)
    gt, ref = run[bd.GROUND_TRUTH], run[bd.REFERENCE]
    common, i_gt, i_ref = np.intersect1d(gt.tick, ref.tick, return_indices=True)
    assert common.size == gt.tick.size
    e = gt["chi_e"][i_gt, :3] - ref["chi"][i_ref, :3]
    t = gt.t[i_gt]
    assert np.all(np.isfinite(e))
    print(f"\nestimator killed at {t_kill:.2f} s: max |e_p| after = {np.abs(e[t > t_kill]).max():.4f} m")
    assert np.abs(e[t > t_kill]).max() < 0.1


def test_kill_needs_its_own_process_and_a_valid_spec(tmp_path):
    scenario = load("paper", ["duration=0.1"])
    with pytest.raises(RunError, match="--deploy processes"):
        run_ros(scenario, tmp_path / "a", deploy="aircraft", kill={"impedance": 1.0})
    with pytest.raises(RunError, match="NODE@SIM_SECONDS"):
        parse_kill(["impedance"])
    with pytest.raises(RunError, match="NODE@SIM_SECONDS"):
        parse_kill(["impedance@-1"])
    assert parse_kill(["dob@2.5", "ftrls@3"]) == {"dob": 2.5, "ftrls": 3.0}


def test_kill_dob_plant_applies_its_command_failsafe(tmp_path):
    """No DOb: no actuator command. The plant's watchdog trips (lockstep: `command_timeout` of wall
    time), holds the last command for `command_hold` (0.02 s) and then applies the nominal hover input
    of its configuration at that moment (docs/integration.md, "Failsafe chain"). Open loop the
    vehicle does not stay up (measured: it diverges ~3 s later): the run fails with the plant's fault,
    and the bag up to then is complete and readable."""
    from quadmanip_model.dynamics import Dynamics
    from quadmanip_model.input_map import InputMap
    from quadmanip_sim.failsafe import nominal_hover_input

    scenario = load("paper", [f"duration={DURATION}"])
    out = tmp_path / "bag"
    with pytest.raises(RunError, match="plant"):
        run_ros(scenario, out, deploy="processes", kill={"dob": T_KILL})
    run = bd.load_run(out, (bd.GROUND_TRUTH, bd.ACTUATOR_CMD))
    gt, cmd = run[bd.GROUND_TRUTH], run[bd.ACTUATOR_CMD]
    assert np.array_equal(gt.tick, np.arange(gt.tick.size)), "ground truth is not one sample per tick"
    last_cmd_tick = int(cmd.tick[-1])
    assert T_KILL * 1000 - 1 <= last_cmd_tick < (T_KILL + 1.0) * 1000
    u = gt["u_applied"]
    # GroundTruth of tick k carries the input applied over the step k-1 -> k (the command of tick k-1).
    # The end, read from the plant's side: one constant hover input to the last tick, before it the
    # last command the plant got, applied once and then held for `command_hold` (20 ticks).
    changes = np.nonzero(np.any(u[1:] != u[:-1], axis=1))[0]
    s = int(changes[-1]) + 1                    # the first hover tick
    hold_n = int(round(0.02 * 1000))
    assert gt.tick.size - s > 100, "the plant did not go on under one constant hover input"
    first = s - hold_n - 1                      # where the plant's last command was first applied
    assert np.all(u[first:s] == u[first]), "the last command was not held for command_hold"
    assert not np.all(u[first - 1] == u[first]), "the last command was held longer than command_hold"
    # that command is the bag's last one, or one tick later: SIGKILL may take the killed process's last
    # turn out of its record tap after that turn's command went to the plant over the loop link
    # (docs/integration.md, "Fault injection"); in lockstep no second command can be in flight
    applied_last = int(gt.tick[first]) - 1
    assert applied_last - last_cmd_tick in (0, 1), (applied_last, last_cmd_tick)
    hover = u[s]
    p = scenario.params
    # computed once, from the configuration at the start of the first hover tick
    u_expected = nominal_hover_input(InputMap(p.robot), Dynamics(p.robot), gt["q"][s - 1])
    print(f"\ndob killed: last command tick {last_cmd_tick} in the bag, {applied_last} applied; "
          f"hover input {np.round(hover, 3)}")
    assert np.allclose(hover, u_expected, rtol=1e-9, atol=1e-12)


def test_quadmanip_run_after_a_plant_fault_keeps_run_json_and_report(tmp_path):
    """``quadmanip run`` of a flight that ran to its end under the plant's command failsafe (the DOb
    killed 0.5 s before the end: the vehicle hovers open loop, too short to diverge): the bag is
    complete, so run.json and the report are written as for any run; the exit code (1) and the last
    line say it failed, and run.json keeps why."""
    import json
    import os
    import signal
    import subprocess
    import sys
    out = tmp_path / "bag"
    cmd = [sys.executable, "-m", "quadmanip_bringup.cli", "run", "--deploy", "processes", "--duration",
           f"{T_KILL + 0.5:g}", "--kill", f"dob@{T_KILL:g}", "--out", str(out)]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    lines = err.strip().splitlines()
    assert p.returncode == 1, err[-3000:]
    assert lines[-1].startswith("quadmanip run: FAILED: the plant reported a fault: command failsafe tripped"), err
    info = json.loads((out / "run.json").read_text())
    assert "command failsafe tripped" in info["plant_fault"] and info["killed"][0]["process"] == "dob"
    assert (out / "report" / "summary.md").is_file(), err[-3000:]
    assert "fault injected: killed 'dob'" in err
