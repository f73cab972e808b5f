"""Missed ticks against the machine's steal per window (quadmanip_bringup.stealtime) and the plant's
per-window counters they come from (quadmanip_sim.plant_node.RealtimeStats.step)."""
from __future__ import annotations

import json

import pytest

from quadmanip_bringup import bench, stealtime
from quadmanip_sim.plant_node import RealtimeStats


def _stats(**kw):
    now, wall = [5_000_000_000], [1_700_000_000_000_000_000]        # the loop's clock and the wall clock [ns]
    rt = RealtimeStats(3000, clock=lambda: now[0], wall=lambda: wall[0], **kw)
    rt.restart()
    return rt, now


def test_the_plant_counts_its_steps_and_misses_per_100_ms_of_its_loop():
    rt, now = _stats()
    t0 = now[0]
    for k in range(3000):                       # 1 kHz for 3 s: a miss every 10th tick in the second 100 ms only
        rt.step(t0 + k * 1_000_000, missed=100 <= k < 200 and k % 10 == 0)
    b = rt.summary(3000)["bins"]
    assert b["origin_unix_s"] == 1_700_000_000.0 and b["bin_s"] == 0.1
    assert b["checked"] == [100] * 30
    assert b["missed"] == [0, 10] + [0] * 28
    assert rt.checked == 3000 and rt.missed == 10 == sum(b["missed"])


def test_a_loop_that_lags_far_behind_goes_to_the_last_window_and_nothing_is_lost():
    rt, now = _stats()
    n = len(rt.win_checked)                     # twice the nominal 3 s + 64 windows
    assert n == 2 * 30 + 64
    rt.step(now[0] + 10**12, missed=True)       # 1000 s into a 3 s run
    b = rt.bins()
    assert len(b["checked"]) == n and b["checked"][-1] == 1 and b["missed"][-1] == 1


def test_the_windows_follow_the_tick_period():
    """At 100 Hz (dt 10 ms) 3000 ticks are 30 s: 600 windows of 100 ms, + 64."""
    rt, _ = _stats(dt_ns=10_000_000)
    assert len(rt.win_checked) == 600 + 64


def _samples(t0: float, steal: list[int], period: float = 0.5, cpus: int = 2, hz: int = 100):
    """Machine samples (time, total, idle, steal jiffies, psi) every ``period`` s with ``steal[i]``
    jiffies stolen in window i."""
    out, total, st = [], 0, 0
    out.append((t0, total, 0, st, None))
    for i, s in enumerate(steal):
        total += int(period * cpus * hz)
        st += s
        out.append((t0 + (i + 1) * period, total, 0, st, None))
    return out


def test_the_timeline_sets_each_window_of_misses_beside_its_steal():
    origin = 1000.0
    bins = {"origin_unix_s": origin, "bin_s": 0.1, "checked": [100] * 30, "missed": [0] * 30}
    bins["missed"][7] = 5                        # in the second 0.5 s window (10 jiffies stolen)
    bins["missed"][17] = 1                       # in the fourth (none stolen, nor beside it)
    bins["missed"][29] = 2                       # in the sixth (1 jiffy)
    tl = stealtime.timeline(bins, _samples(origin, [0, 10, 0, 0, 0, 1]), origin, origin + 3.0)
    ws = tl["windows"]
    assert [w["ticks"] for w in ws] == [500] * 6 and [w["missed"] for w in ws] == [0, 5, 0, 1, 0, 2]
    assert [w["steal_pct"] for w in ws] == [0.0, 10.0, 0.0, 0.0, 0.0, 1.0]
    assert tl["window_s"] == 0.5 and tl["ticks"] == 3000 and tl["missed"] == 8
    assert tl["calm"] == {"windows": 4, "ticks": 2000, "missed": 1, "missed_fraction": 1 / 2000}
    assert tl["quiet"] == {"windows": 1, "ticks": 500, "missed": 1, "missed_fraction": 1 / 500}
    assert tl["stolen"] == {"windows": 2, "ticks": 1000, "missed": 7, "missed_fraction": 7 / 1000}
    by = tl["by_steal_jiffies"]
    assert list(by) == ["0", "1", "2", "3+"]
    assert (by["0"]["windows"], by["1"]["missed"], by["2"]["ticks"], by["3+"]["missed"]) == (4, 2, 0, 5)
    steal, missed = [0, 10, 0, 0, 0, 1], [0, 1, 0, 0.2, 0, 0.4]      # % per window
    ms, mm = sum(steal) / 6, sum(missed) / 6
    r = (sum((a - ms) * (b - mm) for a, b in zip(steal, missed))
         / (sum((a - ms) ** 2 for a in steal) * sum((b - mm) ** 2 for b in missed)) ** 0.5)
    assert tl["pearson_r"] == pytest.approx(r) and 0.9 < r < 1.0
    text = stealtime.describe(tl)
    assert "without steal: 4 windows, 2000 ticks, 0.05 % missed (between two such: 1 windows, 500 ticks" in text
    assert "with steal: 2 windows, 1000 ticks, 0.70 % missed" in text
    assert "jiffies of steal in the window: 0: 0.05 %, 1: 0.40 %, 2: -, 3+: 1.00 %" in text


def test_the_timeline_keeps_to_the_loop_and_says_when_it_cannot_tell():
    origin = 1000.0
    bins = {"origin_unix_s": origin, "bin_s": 0.1, "checked": [100] * 10, "missed": [1] * 10}
    samples = _samples(origin - 1.0, [3, 0, 0, 0, 0, 0])        # stolen before the loop started
    tl = stealtime.timeline(bins, samples, origin, origin + 1.0)
    assert [w["ticks"] for w in tl["windows"]] == [500, 500] and tl["stolen"]["windows"] == 0
    assert tl["pearson_r"] is None                                # no steal at all: no correlation to give
    assert stealtime.timeline(bins, samples, origin + 0.1, origin + 0.2) is None   # < 2 samples in the loop


def test_the_plot_and_the_bench_files(tmp_path):
    origin = 1000.0
    bins = {"origin_unix_s": origin, "bin_s": 0.1, "checked": [100] * 20, "missed": [0] * 7 + [5] + [0] * 12}
    tl = stealtime.timeline(bins, _samples(origin, [0, 10, 0, 0]), origin, origin + 2.0)
    run = {"available": True, "recorder_lost_total": 0, "steal_timeline": tl,
           "realtime": {"ticks": 2000, "missed_fraction": 0.0025, "latency_us": {"p50": 300.0}}}
    r = {"schema": bench.SCHEMA, "created_utc": "now", "quick": True, "git": None,
         "machine": {**bench.machine_info(), "loadavg_end": [0.0, 0.0, 0.0]},
         "scenario": {"name": "paper", "seed": 1, "realtime_duration_s": 2.0},
         "realtime": {"lean_local": run}, "realtime_no_record": {"lean_local": {**run, "steal_timeline": None}}}
    r["targets"] = bench.targets(r)
    out = tmp_path / "results"
    j, md = bench.write_results(r, out)
    png = out / bench.REALTIME_PLOT
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = md.read_text()
    assert f"plot: `{bench.REALTIME_PLOT}`" in text
    assert "- `lean_local`: windows of 0.50 s without steal: 3 windows, 1500 ticks, 0.00 % missed (" in text
    assert json.loads(j.read_text())["realtime"]["lean_local"]["steal_timeline"]["stolen"]["missed"] == 5
    # a later bench without realtime runs leaves no plot of this one behind
    r2 = {**r, "realtime": {}, "realtime_no_record": {}}
    bench.write_results(r2, out)
    assert not png.exists() and "steal_timeline" not in (out / "latest.md").read_text()
    assert stealtime.plot({"x": None}, tmp_path / "none.png") is False and not (tmp_path / "none.png").exists()
