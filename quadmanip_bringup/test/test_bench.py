"""`quadmanip bench`: the per-core timing run and the result files (the ROS part is exercised by
the lockstep tests; here it is faked)."""
from __future__ import annotations

import json
import os
import math

from quadmanip_bringup import bench, wakeprobe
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
         "machine": {**bench.machine_info(), "loadavg_end": [0.0, 0.0, 0.0], "wake": wakeprobe.probe(0.003),
                     "wake_after": wakeprobe.probe(0.002)},
         "scenario": {"name": "paper", "seed": 1, "engine_duration_s": 0.05, "ros_duration_s": 0.05},
         "engine": {"no_record": engine, "record": engine}, "cores_us": cores,
         "variants": {v: bench.VARIANTS[v] for v in ("baseline", "lean_sync")},
         "lockstep": {
             "baseline": {
                 "aircraft": {"record": {"available": True, "record": True, "executor": "single", "sim_s": 2.0,
                                         "wall_s": 10.0, "real_time_factor": 0.2, "loop_wall_s": 8.0,
                                         "loop_real_time_factor": 0.25, "recorder_missing": {"/clock": 3},
                                         "processes": {"plant": {"cpu_cores": 0.4}}}},
                 "single": {"record": {"available": False, "record": True, "executor": "single", "error": "boom"}}},
             "lean_sync": {
                 "aircraft": {"record": {"available": True, "record": True, "executor": "lean", "sim_s": 2.0,
                                         "wall_s": 5.0, "real_time_factor": 0.4, "loop_wall_s": 4.0,
                                         "loop_real_time_factor": 0.5,
                                         "executor_stats": {"dob": {"callback_us_per_tick": 100.0,
                                                                    "take_us_per_tick": 20.0,
                                                                    "takes_per_tick": 2.0}}}}}},
         "realtime": {"lean_sync": {"available": True, "recorder_lost_total": 0,
                                    "realtime": {"ticks": 2000, "missed_fraction": 0.0005,
                                                 "latency_us": {"p50": 300.0, "p99": 700.0, "max": 900.0},
                                                 "period_us": {"p99": 1100.0}, "plant_compute_us": {"p50": 200.0}}},
                      "lean_local": {"available": True, "recorder_lost_total": 0,
                                     "plant_fault": "command failsafe tripped 2 time(s): 6 ticks held, "
                                                    "0 ticks at the hover input; active at the end: False",
                                     "realtime": {"ticks": 2000, "missed_fraction": 0.01,
                                                  "latency_us": {"p50": 300.0, "p99": 900.0, "max": 5e3}}},
                      "baseline": {"available": False, "error": "plant exited with code 1",
                                   "realtime": {"ticks": 900, "missed_fraction": 0.9,
                                                "latency_us": {"p50": 5e4, "p99": 5e4, "max": 6e5}}}},
         "soak": {"available": True, "recorder_lost_total": 0, "realtime": {"missed_fraction": 0.0},
                  "processes": {"plant": {"rss_kb_start": 100, "rss_kb_end": 104, "rss_kb_max": 104,
                                          "rss_growth_pct": 4.0, "cpu_cores": 0.5}}}}
    r["scenario"].update(realtime_duration_s=2.0, soak_duration_s=600.0)
    r["targets"] = bench.targets(r)
    t = r["targets"]
    assert t["aircraft"]["measured"] == {"baseline": 0.25, "lean_sync": 0.5} and not t["aircraft"]["reached"]
    assert t["single"]["measured"] == {"baseline": None}
    assert t["realtime"]["measured"]["lean_sync"]["reached"]
    assert not t["realtime"]["measured"]["baseline"]["reached"]
    assert t["soak"]["reached"] and t["soak"]["measured"]["rss_growth_pct_max"] == 4.0
    j, md = bench.write_results(r, tmp_path / "results")
    assert json.loads(j.read_text())["cores_us"]["cores"]["dob"]["n"] >= 39
    text = md.read_text()
    assert "failed: boom" in text and "| impedance |" in text and "/clock -3" in text
    assert "0.50x (2.00)" in text, "variant ratio to the baseline of the same run"
    assert "| `lean_sync` | 2000 | 0.05 % | 300 | 700 |" in text
    # a fault too long for its cell is cut at a word, and says so
    assert "| `lean_local` | 2000 (failed: command failsafe tripped 2 time(s): 6 ticks held, 0...) |" in text
    assert "900 (failed: plant exited with code 1)" in text and "| plant | 100 | 104 | 104 | 4.0 % |" in text
    assert r["machine"]["nproc"] >= 1 and r["machine"]["cpu_model"]
    before = "Wake-up probe before the realtime runs (0.003 s of 1000 µs periods each"
    after = "Wake-up probe after them (0.002 s of 1000 µs periods each"
    assert text.count(before) == 1 and text.count(after) == 1, "once each, above the realtime table"
    assert text.index(before) < text.index(after) < text.index("| `lean_sync` | 2000 |")


def test_bag_hops_from_stamps_and_source_timestamps(tmp_path):
    import struct

    from quadmanip_bringup.bagfile import BagWriter

    dt = 1_000_000
    meas, acc, u = "/quadmanip/sim/measurement", "/quadmanip/control/joint_accel_cmd", "/quadmanip/control/actuator_cmd"
    with BagWriter(tmp_path / "bag") as w:
        for t, type_name in ((meas, "quadmanip_msgs/msg/Measurement"), (acc, "quadmanip_msgs/msg/JointAccelCommand"),
                             (u, "quadmanip_msgs/msg/ActuatorCommand")):
            w.add_topic(t, type_name)
        for k in range(100):
            cdr = b"\x00\x01\x00\x00" + struct.pack("<iI", k * dt // 10**9, k * dt % 10**9) + bytes(8)
            t0 = 10**12 + k * dt
            w.write(meas, cdr, t0 + 50_000, t0)                 # recorder receives 50 µs after publish
            w.write(acc, cdr, t0 + 400_000, t0 + 300_000)       # impedance publishes 300 µs later
            w.write(u, cdr, t0 + 600_000, t0 + 300_000 + 200_000 + (k % 2) * 1000)
    h = bench.bag_hops(tmp_path / "bag", dt, realtime=True)
    assert h["hops_us"]["impedance: measurement -> joint_accel_cmd"]["p50"] == 300.0
    assert h["hops_us"]["dob: joint_accel_cmd -> actuator_cmd"]["max"] == 201.0
    assert h["hops_us"]["sensor to actuator: measurement -> actuator_cmd"]["n"] == 100
    assert h["hops_us"]["plant: actuator_cmd k -> measurement k+1"]["n"] == 99
    assert h["recorder_receive_us"][meas]["p50"] == 50.0
    h = bench.bag_hops(tmp_path / "bag", dt, realtime=False, ticks=90)
    assert h["ticks_in_bag"] == {meas: 90, acc: 90, u: 90}
    # the plant's topics: measurement is complete; /clock and the others are not in this bag at all
    assert h["plant_ticks_missing"][meas] == [] and h["plant_ticks_missing"]["/clock"] == [[0, 89]]


def test_missing_ranges():
    assert bench.missing_ranges({}, 0) == []
    assert bench.missing_ranges(range(10), 10) == []
    assert bench.missing_ranges([0, 1, 5, 6, 9, 12, -1], 10) == [[2, 4], [7, 8]]
    assert bench.missing_ranges([3], 5) == [[0, 2], [4, 4]]
    assert bench.missing_ranges(range(0, 100, 2), 100, limit=3) == [[1, 1], [3, 3], [5, 5]]


def test_realtime_stats_counters():
    from quadmanip_sim.plant_node import RealtimeStats

    now = [0]                  # an injected clock: the latencies are exactly what the test says
    rt = RealtimeStats(10, clock=lambda: now[0])
    for k in range(10):
        now[0] = k * 1_000_000
        rt.published(k)
        if k != 3:
            now[0] += 250_000 + 1000 * k                             # answered 250 + k µs later
            rt.command(k)
    rt.command(42)                                               # answers nothing published
    s = rt.summary(10)
    assert s["commands_matched"] == 9 and s["commands_unmatched"] == 1
    lat = s["latency_us"]
    assert lat["n"] == 9 and 250 <= lat["p50"] <= 260 and 259 <= lat["max"] < 300


def test_targets_of_a_run_that_flew_under_a_tripped_failsafe():
    """A realtime run whose plant reported a fault (the bag complete) is measured, but it never counts
    as reaching the realtime target, however good its figures; the soak's own targets (memory, loss)
    are judged on their figures and the fault is carried beside them."""
    good_rt = {"missed_fraction": 0.0, "latency_us": {"p99": 100.0}}
    procs = {"recorder": {"rss_growth_pct": 1.0}, "plant": {"rss_growth_pct": 0.5}}
    run = {"available": True, "plant_fault": None, "realtime": good_rt, "recorder_lost_total": 0,
           "processes": procs}
    faulted = {**run, "plant_fault": "command failsafe tripped 2 time(s)"}
    t = bench.targets({"realtime": {"a": run, "b": faulted}, "soak": faulted})
    assert t["realtime"]["measured"]["a"]["reached"] is True
    assert t["realtime"]["measured"]["b"]["reached"] is False
    assert t["soak"]["reached"] is True and t["soak"]["plant_fault"] == faulted["plant_fault"]
    grown = {**faulted, "processes": {**procs, "recorder": {"rss_growth_pct": 5.1}}}
    assert bench.targets({"soak": grown})["soak"]["reached"] is False
    lossy = {**faulted, "recorder_lost_total": 1}
    assert bench.targets({"soak": lossy})["soak"]["reached"] is False


def test_loss_counts_missing_messages_and_a_topic_absent_from_the_bag(tmp_path):
    """recorder_lost per recorded topic = min(published, ticks) - distinct ticks in the bag; a topic
    that was published but has no message in the bag is a loss too (not a topic left out)."""
    import struct
    import types

    from quadmanip_bringup.bagfile import BagWriter
    from quadmanip_bringup.runner import RECORDED, recorded

    dt = 1_000_000
    meas, acc = "/quadmanip/sim/measurement", "/quadmanip/control/joint_accel_cmd"
    with BagWriter(tmp_path / "bag") as w:
        w.add_topic(meas, "quadmanip_msgs/msg/Measurement")
        w.add_topic(acc, "quadmanip_msgs/msg/JointAccelCommand")
        for k in range(50):
            cdr = b"\x00\x01\x00\x00" + struct.pack("<iI", k * dt // 10**9, k * dt % 10**9) + bytes(8)
            w.write(meas, cdr, k * dt, k * dt)
            if k != 17:                       # one message of the 50 published never reached the bag
                w.write(acc, cdr, k * dt, k * dt)
    scenario = types.SimpleNamespace(ticks=50, params=types.SimpleNamespace(sensors=types.SimpleNamespace(rate=1000.0)))
    d = {"published": {meas: 50, acc: 50, "/quadmanip/control/actuator_cmd": 30, "/diagnostics": 3}}
    bench._loss_and_hops(d, tmp_path / "bag", scenario, "realtime", hops=False)
    assert d["recorder_lost"][meas] == 0
    assert d["recorder_lost"][acc] == 1
    assert d["recorder_lost"]["/quadmanip/control/actuator_cmd"] == 30
    assert "/diagnostics" not in d["recorder_lost"]
    # realtime records no /clock (the plant publishes sim time in lockstep only)
    assert set(d["recorder_lost"]) == {t.full() for t in recorded("realtime")} - {"/diagnostics"}
    assert "/clock" not in d["recorder_lost"] and "/clock" in {t.full() for t in RECORDED}
    assert d["recorder_lost_total"] == 31
    assert "hops_us" not in d


def test_median_run_of_repeated_lockstep_runs():
    from quadmanip_bringup.bench import _lock_rtf, median_run
    runs = [{"available": True, "loop_real_time_factor": x, "n": i} for i, x in enumerate((1.5, 2.6, 1.7))]
    m = median_run(runs)
    assert m["n"] == 2 and _lock_rtf(m) == 1.7 and m["repeats"] == [1.5, 2.6, 1.7]
    failed = {"available": False, "error": "x"}
    m = median_run([runs[0], failed, runs[1], runs[2]])      # even count: the lower middle; failed ranks lowest
    assert m["n"] == 0 and m["repeats"] == [1.5, None, 2.6, 1.7]
    assert median_run([runs[1]]) is runs[1] and "repeats" not in runs[1]
    assert median_run([failed, failed])["available"] is False


def test_machine_window_from_proc_stat_and_psi():
    from quadmanip_bringup.bench import machine_window, parse_proc_stat, parse_psi_some
    stat = ("cpu  100 5 20 800 10 1 2 12 0 0\ncpu0 50 0 10 400 5 0 1 6 0 0\nintr 1 2 3\n")
    assert parse_proc_stat(stat) == (950, 810, 12)
    assert parse_proc_stat("cpu  1 2 3 4\n") == (10, 4, 0)       # an old kernel: no steal column
    psi = "some avg10=0.03 avg60=0.46 avg300=0.99 total=9381890\nfull avg10=0.00 avg60=0.00 avg300=0.00 total=0\n"
    assert parse_psi_some(psi) == 9381890
    for bad in ("intr 1 2\n", ""):
        try:
            parse_proc_stat(bad)
        except ValueError:
            pass
        else:
            raise AssertionError(f"parsed {bad!r}")
    try:
        parse_psi_some("full total=3\n")
    except ValueError:
        pass
    else:
        raise AssertionError("parsed a PSI text without 'some'")
    # 400 jiffies (2 s, 2 CPUs, 100 Hz), 60 of them stolen; a runnable task waited 0.5 s of the 2 s
    a = (10.0, 1000, 500, 40, 1_000_000)
    b = (12.0, 1400, 600, 100, 1_500_000)
    m = machine_window(a, b)
    assert math.isclose(m["steal_pct"], 15.0)
    assert math.isclose(m["cpu_pressure_pct"], 25.0) and m["wall_s"] == 2.0
    assert machine_window(a[:4] + (None,), b)["cpu_pressure_pct"] is None


def test_proc_sampler_machine_window_on_this_machine():
    import subprocess
    import sys
    from quadmanip_bringup.bench import ProcSampler
    busy = "import time\nt = time.perf_counter() + 0.4\nwhile time.perf_counter() < t: pass\n"
    with ProcSampler(0.05) as s:
        subprocess.run([sys.executable, "-c", busy], check=True)     # one busy core for the window
    m = s.machine(None, None)
    assert m is not None and len(s.machine_samples) >= 3
    assert 0.0 <= m["steal_pct"] <= 100.0
    assert m["cpu_pressure_pct"] is None or 0.0 <= m["cpu_pressure_pct"] <= 100.0 * (os.cpu_count() or 1)
    assert s.machine(0.0, 1.0) is None          # no sample in that window


def test_idle_config_reads_what_the_machine_has_and_none_for_the_rest(tmp_path):
    from quadmanip_bringup.bench import idle_config
    def put(rel, text):
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    put("proc/cmdline", "console=ttyS0 quiet preempt=none cpuidle_haltpoll.force=1\n")
    put("sys/devices/system/cpu/cpuidle/current_driver", "haltpoll\n")
    put("sys/devices/system/cpu/cpuidle/current_governor", "haltpoll\n")
    put("sys/module/haltpoll/parameters/guest_halt_poll_ns", "0\n")
    put("proc/sys/kernel/sched_rt_runtime_us", "950000\n")
    put("proc/sys/kernel/sched_rt_period_us", "garbage\n")
    assert idle_config(tmp_path) == {"cpuidle_driver": "haltpoll", "cpuidle_governor": "haltpoll",
                                     "guest_halt_poll_ns": 0, "sched_rt_runtime_us": 950000,
                                     "sched_rt_period_us": None, "preempt": "none"}
    empty = tmp_path / "none"
    empty.mkdir()
    assert idle_config(empty) == dict.fromkeys(("cpuidle_driver", "cpuidle_governor", "guest_halt_poll_ns",
                                                "sched_rt_runtime_us", "sched_rt_period_us", "preempt"))
    assert set(bench.machine_info()["idle"]) == set(idle_config(empty))


def test_clip_keeps_a_table_row_one_row():
    assert bench._clip("plant exited with code 4:\nTraceback ...\n  line 3", 60) == "plant exited with code 4:"
    assert bench._clip("a | b", 60) == "a \\| b"
    assert bench._clip(None, 60) == ""
    assert bench._clip("x" * 80, 20) == "x" * 17 + "..."
    cut = bench._clip("the plant reported a fault: command failsafe tripped 2 time(s): 6 ticks", 60)
    assert cut == "the plant reported a fault: command failsafe tripped 2..." and len(cut) <= 60
