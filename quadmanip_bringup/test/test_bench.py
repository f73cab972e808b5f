"""`quadmanip bench`: the per-core timing run and the result files (the ROS part is exercised by
the lockstep tests; here it is faked)."""
from __future__ import annotations

import json
import math

from quadmanip_bringup import bench
from quadmanip_bringup.scenario import load


def test_core_timings_and_result_files(tmp_path):
    sc = load("paper", ["duration=0.05"])
    cores = bench.core_timings(sc, tmp_path, from_tick=10)
    assert cores["ticks"] == 50 and cores["from_tick"] == 10
    for key in bench.CORE_KEYS + ("tick_total", "msg_fill_serialise"):
        v = cores["cores"][key]
        assert v["n"] >= 39 and math.isfinite(v["median"]) and v["median"] >= 0.0, key
    assert cores["cores"]["plant_step"]["median"] > 0 and cores["cores"]["impedance"]["median"] > 0
    assert cores["aba_us"] > 0
    engine = bench.engine_rtf(sc, True, tmp_path)
    assert engine["sim_s"] == 0.05 and engine["real_time_factor"] > 0 and engine["messages"] >= 500
    r = {"schema": bench.SCHEMA, "created_utc": "now", "quick": True, "git": None,
         "machine": {**bench.machine_info(), "loadavg_end": [0.0, 0.0, 0.0]},
         "scenario": {"name": "paper", "seed": 1, "engine_duration_s": 0.05, "ros_duration_s": 0.05},
         "engine": {"no_record": engine, "record": engine}, "cores_us": cores,
         "ros": {"aircraft": {"available": True, "record": True, "executor": "default", "sim_s": 2.0,
                              "wall_s": 10.0, "real_time_factor": 0.2, "loop_wall_s": 8.0,
                              "loop_real_time_factor": 0.25, "recorder_missing": {"/clock": 3}},
                 "single": {"available": False, "record": True, "executor": "default", "error": "boom"}},
         "ros_events": {}}
    r["targets"] = bench.targets(r)
    assert r["targets"]["aircraft"]["measured"] == 0.25 and not r["targets"]["aircraft"]["reached"]
    assert r["targets"]["single"]["measured"] is None
    j, md = bench.write_results(r, tmp_path / "results")
    assert json.loads(j.read_text())["cores_us"]["cores"]["dob"]["n"] >= 39
    text = md.read_text()
    assert "not available: boom" in text and "| impedance |" in text and "/clock -3" in text
    assert r["machine"]["nproc"] >= 1 and r["machine"]["cpu_model"]
