"""The loop links (quadmanip_ros.link) in real runs: in `aircraft` the measurement goes to the
flight computer and the command back through the links, one frame a tick, nothing dropped, and the
DDS readers they serve are gone once the run has started; `QUADMANIP_LINKS=0` sets up none; a
process killed in `processes` ends its links and the others go on. (That the bags are the same as
the in-process engine's, value for value, with the links on, is test_lockstep_determinism's.)"""
from __future__ import annotations

import json

import pytest

from quadmanip_bringup import bagdata as bd
from quadmanip_bringup.runner import run_ros, spin_plan
from quadmanip_bringup.scenario import load

pytestmark = pytest.mark.ros

DURATION = 1.0
TICKS = int(round(DURATION * 1000))


def _lines(out, prefix: str) -> dict[str, dict]:
    """{process log name: the JSON of its ``prefix`` line}."""
    got = {}
    for log in sorted((out / "logs").glob("*.log")):
        for line in log.read_text(errors="replace").splitlines():
            if line.startswith(prefix + " "):
                got[log.stem] = json.loads(line[len(prefix) + 1:])
    return got


def test_aircraft_loop_goes_through_the_links_and_the_bag_is_the_same(tmp_path, monkeypatch):
    scenario = load("paper", [f"duration={DURATION}"])
    out = tmp_path / "links"
    run_ros(scenario, out, deploy="aircraft")
    links = _lines(out, "LINKS")
    ctrl, plant = "impedance+dob+ftrls+reference", "plant"
    assert set(links) == {ctrl, plant}, links
    meas, cmd = "/quadmanip/sim/measurement", "/quadmanip/control/actuator_cmd"
    assert links[plant]["routes"] == {meas: [ctrl]} and links[plant]["served"] == [cmd]
    assert links[ctrl]["routes"] == {cmd: [plant]} and links[ctrl]["served"] == [meas]
    # one frame a tick each way, none lost
    assert links[plant]["out"][ctrl]["sent"][meas] == TICKS
    assert links[ctrl]["out"][plant]["sent"][cmd] == TICKS
    assert links[ctrl]["in"][plant]["received"][meas] == TICKS
    for side in links.values():
        assert all(not o["dropped"] and not o["broken"] for o in side["out"].values()), side
        assert side["unrouted"] == 0
    local = _lines(out, "LOCAL_DELIVERY")
    assert local[ctrl]["linked"] == {meas: 4} and local[plant]["linked"] == {cmd: 1}
    assert local[plant]["detached"] == 1             # the plant's DDS reader of the command
    # the runner's default poll budget (QUADMANIP_SPIN_US auto: lockstep, a CPU per node process)
    plan = spin_plan("lockstep", 2)
    spin = _lines(out, "SPIN")
    assert spin[plant]["us"] == float(plan["plant"]) and spin[ctrl]["us"] == float(plan["controllers"]), spin

    monkeypatch.setenv("QUADMANIP_LINKS", "0")
    ref = tmp_path / "dds"
    run_ros(scenario, ref, deploy="aircraft")
    assert _lines(ref, "LINKS") == {}
    assert _lines(ref, "LOCAL_DELIVERY")[plant]["linked"] == {}
    assert len(bd.load_run(ref, (bd.ACTUATOR_CMD,))[bd.ACTUATOR_CMD]) == TICKS


def test_a_killed_process_ends_its_links_and_the_others_go_on(tmp_path):
    scenario = load("paper", ["duration=3.0"])
    out = tmp_path / "bag"
    res = run_ros(scenario, out, deploy="processes", kill={"ftrls": 1.0})
    assert [k["process"] for k in res["killed"]] == ["ftrls"]
    links = _lines(out, "LINKS")
    assert "ftrls" not in links and set(links) == {"plant", "impedance", "dob", "reference"}
    # the plant sent the measurement to ftrls until its pipe broke, and to the others to the end
    plant_out = links["plant"]["out"]
    assert plant_out["ftrls"]["broken"] and plant_out["dob"]["sent"]["/quadmanip/sim/measurement"] == 3000
    assert links["impedance"]["in"]["ftrls"]["eof"]


def test_a_per_role_poll_budget_reaches_that_roles_process_only(tmp_path, monkeypatch):
    """``QUADMANIP_SPIN_US=controllers:N``: the flight computer polls its pipes, the plant does not;
    the loop still flies every tick."""
    monkeypatch.setenv("QUADMANIP_SPIN_US", "controllers:200")
    out = tmp_path / "spin"
    run_ros(load("paper", [f"duration={DURATION}"]), out, deploy="aircraft")
    spin = _lines(out, "SPIN")
    assert spin["impedance+dob+ftrls+reference"]["us"] == 200.0 and spin["plant"]["us"] == 0.0, spin
    assert spin["plant"]["ran_out"] == 0
    assert len(bd.load_run(out, (bd.ACTUATOR_CMD,))[bd.ACTUATOR_CMD]) == TICKS
