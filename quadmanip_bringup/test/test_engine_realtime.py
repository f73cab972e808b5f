"""Realtime effects on the in-process engine (engine.RealtimeEffects): delay, uncomputed ticks, stalls
and the plant's watchdog, deterministic, with the same cores as the nodes."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_bringup.engine import Engine, RealtimeEffects
from quadmanip_bringup.scenario import load
from quadmanip_sim.failsafe import DEFAULT_COMMAND_HOLD


def _fly(ticks, realtime):
    eng = Engine(load("paper", ["duration=2"]))
    log = {"q": [], "u": [], "u_cmd": []}

    def on_tick(k, d):
        log["q"].append(eng.plant.truth().q)
        log["u"].append(np.array(d["u"]))
        log["u_cmd"].append(None if d["u_cmd"] is None else np.array(d["u_cmd"]))
    res = eng.run(ticks=ticks, on_tick=on_tick, realtime=realtime)
    return res, log


@pytest.mark.parametrize("kw, words", [
    ({"delay": -1}, "delay = -1"), ({"delay": 1.5}, "delay = 1.5"), ({"compute_fraction": 0.0}, "(0, 1]"),
    ({"compute_fraction": 1.2}, "(0, 1]"), ({"stalls": ((1.0, 0.0),)}, "stalls"),
    ({"command_timeout": 0.0}, "command_timeout"),
])
def test_invalid_effects_are_refused_naming_the_field(kw, words):
    with pytest.raises(ValueError) as err:
        RealtimeEffects(**kw)
    assert words in str(err.value)


def test_no_effect_is_the_lockstep_run_bit_for_bit():
    _, plain = _fly(400, None)
    _, rt = _fly(400, RealtimeEffects())
    assert np.array_equal(np.array(plain["q"]), np.array(rt["q"]))
    assert np.array_equal(np.array(plain["u"]), np.array(rt["u"]))


def test_the_plant_applies_the_command_of_delay_ticks_before():
    d = 3
    res, log = _fly(300, RealtimeEffects(delay=d))
    u, cmd = np.array(log["u"]), np.array(log["u_cmd"])
    assert np.array_equal(u[d:], cmd[:-d])
    assert np.array_equal(u[:d], np.repeat(cmd[:1], d, axis=0))     # u_0 until the first arrives
    assert not np.array_equal(u[d:], cmd[d:])                       # it is a delay, not the same run
    assert res.faults["failsafe_trips"] == 0 and res.faults["uncomputed_ticks"] == 0


def test_an_uncomputed_tick_holds_the_last_command_and_the_stages_catch_up():
    n = 600
    res, log = _fly(n, RealtimeEffects(compute_fraction=0.5, seed=3))
    skipped = [k for k, c in enumerate(log["u_cmd"]) if c is None]
    assert res.faults["uncomputed_ticks"] == len(skipped)
    assert 0.4 * n < len(skipped) < 0.6 * n
    u = np.array(log["u"])
    for k in skipped:
        assert np.array_equal(u[k], u[k - 1])
    # every uncomputed tick followed by a computed one is caught up (each stage, once per gap)
    trailing = n - 1 - max(k for k, c in enumerate(log["u_cmd"]) if c is not None)
    assert res.faults["catch_up_ticks"] == len(skipped) - trailing
    assert np.isfinite(np.array(log["q"])).all()


def test_a_stall_longer_than_the_command_timeout_trips_the_plant_failsafe_and_rearms():
    stall, timeout = 0.1, 0.05
    res, log = _fly(1500, RealtimeEffects(stalls=((1.0, stall),), command_timeout=timeout))
    f = res.faults
    assert f["failsafe_trips"] == 1
    hold = int(round(DEFAULT_COMMAND_HOLD * 1000))
    assert f["failsafe_hold_ticks"] == hold
    # the last command arrives at tick 999; the plant trips at 1050 (more than `timeout` later), holds, hovers
    assert f["failsafe_hover_ticks"] == int(stall * 1000) - int(timeout * 1000) - hold
    assert f["uncomputed_ticks"] == int(stall * 1000)
    assert log["u_cmd"][1100] is not None and np.isfinite(np.array(log["q"])).all()


def test_rtstudy_reports_a_flight_and_a_loss_of_control(monkeypatch):
    from quadmanip_bringup import rtstudy
    ok = rtstudy.fly(5.5, RealtimeEffects(delay=2))
    assert ok["flew"] and ok["diverged_at_s"] is None and 0.0 < ok["max_tilt_deg"] < rtstudy.TILT_LOST_DEG
    assert ok["uncomputed_ticks"] == 0 and ok["rms_ee_error_mm"] > 0.0
    monkeypatch.setattr(rtstudy, "TILT_LOST_DEG", 0.01)     # any tilt counts as lost: the detection itself
    lost = rtstudy.fly(5.5, RealtimeEffects())
    assert not lost["flew"] and lost["why"].startswith("tilt") and lost["diverged_at_s"] < 5.5
    md = rtstudy.markdown({"date": "d", "scenario": "paper", "duration_s": 5.5, "commit": "c",
                           "cases": {"a": ok, "b": lost}})
    assert "| a | 0 | yes |" in md and "**diverged at" in md


def test_rtstudy_grid_measures_each_effect_alone_and_combined():
    from quadmanip_bringup import rtstudy
    grid = dict(rtstudy.cases(30.0))
    assert grid["none (lockstep)"] == RealtimeEffects()
    combined = [e for e in grid.values() if e.delay and e.compute_fraction < 1.0 and e.stalls]
    assert len({e.stalls[0][1] for e in combined}) >= 3          # stalls of growing length, combined
    assert any(e.delay_p99 for e in combined)                     # and with the latency tail
    assert all(t < 30.0 for e in grid.values() for t, _ in e.stalls)


def test_jittered_delays_have_the_requested_median_and_tail():
    eff = RealtimeEffects(delay=4, delay_p99=26)
    rng = np.random.default_rng(0)
    d = np.array([eff.draw_delay(rng) for _ in range(20_000)])
    assert np.median(d) == 4
    assert 22 <= np.percentile(d, 99) <= 30
    assert RealtimeEffects(delay=4).draw_delay(rng) == 4
    with pytest.raises(ValueError, match="delay_p99"):
        RealtimeEffects(delay=4, delay_p99=3)


def test_with_jitter_the_plant_applies_the_newest_command_that_has_arrived():
    res, log = _fly(800, RealtimeEffects(delay=3, delay_p99=30, seed=5))
    tick_of = {c.tobytes(): k for k, c in enumerate(log["u_cmd"]) if c is not None}
    applied = [tick_of[u.tobytes()] for u in log["u"]]
    lags = np.arange(len(applied)) - np.array(applied)
    assert np.all(np.diff(applied) >= 0), "an older command replaced a newer one"
    assert lags.min() >= 0 and len(set(lags[50:])) > 5 and lags.max() > 3
    # drawn independently per command, a late command is overtaken by the next ones: the age of the
    # applied command stays far below the p99 of the delays (correlated lateness is what stalls model)
    assert lags.max() < 30
    assert res.faults["failsafe_trips"] == 0


def test_rtstudy_long_grid_pairs_each_seed_capped_and_not():
    from quadmanip_bringup import rtstudy
    grid = rtstudy.long_cases(300.0)
    assert [u for _, _, u in grid] == [False, True] * len(rtstudy.LONG_SEEDS)
    eff = grid[0][1]
    assert len(eff.stalls) == len(np.arange(8.0, 299.0, rtstudy.LONG_STALL_EVERY_S))
    assert all(d == 0.15 for _, d in eff.stalls) and max(t for t, _ in eff.stalls) < 299.0
    out = rtstudy.fly(5.5, RealtimeEffects(stalls=((1.0, 0.1),)), uncapped=True)
    assert out["uncapped"] and out["flew"] and len(out["stalls"]) == 1
    assert "| x | 1 | yes |" in rtstudy.markdown({"date": "d", "scenario": "paper", "duration_s": 5.5,
                                                  "commit": "c", "cases": {"x": out}})
