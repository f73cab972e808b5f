"""InputGuard and Watchdog: the rejection policy and the latched timeout (quadmanip_model.supervision)."""
import math

import numpy as np
import pytest

from quadmanip_model.supervision import InputGuard, Watchdog


def test_guard_rejects_by_reason_and_counts_add_up():
    g = InputGuard("meas", {"q": 100.0})
    cases = [(0, [0.0] * 8, None), (1, [np.nan] + [0.0] * 7, "nonfinite"), (1, [np.inf] * 8, "nonfinite"),
             (1, [1e3] + [0.0] * 7, "magnitude"), (1, [99.0] * 8, None), (1, [0.0] * 8, "out_of_order"),
             (0, [0.0] * 8, "out_of_order"), (5, [-100.0] * 8, None)]
    for tick, q, want in cases:
        assert g.check(tick, q=q) == want
    assert g.received == len(cases)
    assert g.accepted + g.rejected_total == g.received
    assert g.rejected == {"nonfinite": 2, "magnitude": 1, "out_of_order": 2}
    assert g.last_tick == 5


def test_guard_rejected_message_does_not_advance_the_tick():
    g = InputGuard("acc")
    assert g.check(3, a=[np.nan]) == "nonfinite"
    assert g.check(3, a=[0.0]) is None  # tick 3 was never accepted, so it is still new


def test_watchdog_latches_until_fed_and_counts_trips():
    w = Watchdog("cmd", 0.05)
    assert not w.expired(10.0)  # never armed: no timeout
    w.start(0.0)
    assert not w.expired(0.05)
    assert w.expired(0.0501) and w.expired(0.2) and w.trips == 1
    w.feed(0.3)
    assert not w.tripped and not w.expired(0.34)
    assert w.expired(0.36) and w.trips == 2
    assert math.isclose(w.age(0.4), 0.1)


def test_watchdog_disabled_and_invalid_timeout():
    w = Watchdog("off", 0.0)
    w.start(0.0)
    assert not w.expired(1e9)
    with pytest.raises(ValueError, match="off2"):
        Watchdog("off2", math.nan)


# --------------------------------------------------------------------------- workspace, tick jumps, resync
from quadmanip_model.supervision import REASONS, LatchedJoin, LatestInputs  # noqa: E402


def test_guard_workspace_box_and_tick_jump():
    g = InputGuard("ref", {"chi": 1e3}, {"chi": ([-1.0, -1.0, 0.0], [1.0, 1.0, 2.0])}, max_tick_step=10)
    assert g.check(0, chi=[0.0, 0.0, 1.0, 5.0, 0, 0]) is None        # angles are not in the box
    assert g.check(1, chi=[0.0, 0.0, 2.5, 0, 0, 0]) == "workspace"
    assert g.check(1, chi=[0.0, -1.5, 1.0, 0, 0, 0]) == "workspace"
    assert g.check(1, chi=[2e3, 0.0, 1.0, 0, 0, 0]) == "magnitude"    # magnitude is checked first
    assert g.check(12, chi=[0.0, 0.0, 1.0, 0, 0, 0]) == "tick_jump"   # 12 - 0 > 10
    assert g.check(10, chi=[0.0, 0.0, 1.0, 0, 0, 0]) is None
    assert g.check(2**64 - 1, chi=[0.0, 0.0, 1.0, 0, 0, 0]) == "tick_jump"
    assert g.check(11, chi=[0.0, 0.0, 1.0, 0, 0, 0], max_tick=10) == "tick_jump"   # beyond what can exist
    assert g.rejected == {"nonfinite": 0, "magnitude": 1, "out_of_order": 0, "workspace": 2, "tick_jump": 3}
    c = g.counters()
    assert {f"ref.rejected.{r}" for r in REASONS} <= set(c) and c["ref.rejected.tick_jump"] == 3


def test_guard_resynchronises_after_a_consistent_restart_only():
    g = InputGuard("meas", max_tick_step=100, resync_after=5)
    for k in range(1000, 1010):
        assert g.check(k, q=[0.0]) is None
    # the publisher restarts from 0: four consistent ticks are refused, the fifth resynchronises
    assert [g.check(k, q=[0.0]) for k in range(5)] == ["out_of_order"] * 4 + [None]
    assert g.resyncs == 1 and g.last_tick == 4 and g.rejected["out_of_order"] == 4
    # isolated hostile ticks between accepted ones never add up to a resync
    for k in range(5, 200):
        assert g.check(k, q=[0.0]) is None
        assert g.check(k - 3, q=[0.0]) == "out_of_order"
    assert g.resyncs == 1


def test_latched_join_healthy_matches_tickjoin_order():
    rng = np.random.default_rng(1)
    j = LatchedJoin(["meas", "ref", "est"], {"meas": 1.0, "ref": 1.0, "est": 1.0}, offsets={"est": -1})
    events = [("meas", k) for k in range(40)] + [("ref", k) for k in range(40)] + [("est", k) for k in range(39)]
    out = []
    for i in rng.permutation(len(events)):
        name, k = events[i]
        j.put(name, k, (name, k), now=0.0)
        out.extend(j.ready(now=0.0))
    assert [k for k, _, _ in out] == list(range(40))
    assert all(not stale for _, _, stale in out)
    assert out[0][1]["est"] is None
    assert all(got["est"] == ("est", k - 1) for k, got, _ in out[1:])


def test_latched_join_trips_latches_and_rearms():
    j = LatchedJoin(["meas", "acc"], {"meas": 1.0, "acc": 1.0}, stall=10.0)
    t = 0.0
    for k in range(3):                              # healthy
        j.put("meas", k, k, t)
        j.put("acc", k, k, t)
        assert [x[0] for x in j.ready(t)] == [k]
    j.put("meas", 3, 3, t)                          # the acc producer dies after tick 2
    assert list(j.ready(t)) == []                   # tick 3 starts waiting for acc now
    assert list(j.ready(t + 0.5)) == []             # waiting, not yet timed out
    assert list(j.ready(t + 0.9)) == []
    (k, got, stale), = list(j.ready(t + 1.01))      # 1 s after tick 3 started waiting: tripped
    assert k == 3 and got["acc"] is None and stale == {"acc"}
    assert j.watchdogs["acc"].trips == 1
    # latched: the following ticks are released as soon as the measurement is there
    for k in range(4, 8):
        j.put("meas", k, k, t + 1.02)
        (kk, got, stale), = list(j.ready(t + 1.02))
        assert kk == k and stale == {"acc"}
    assert j.released_without["acc"] == 5
    # it comes back for the current tick: re-armed, and waited for again
    j.put("acc", 8, 8, t + 1.03)
    assert not j.tripped("acc")
    j.put("meas", 8, 8, t + 1.03)
    assert [x[1]["acc"] for x in j.ready(t + 1.03)] == [8]
    j.put("meas", 9, 9, t + 1.04)
    assert list(j.ready(t + 1.5)) == []             # waits for acc 9 again (re-armed)
    assert j.watchdogs["acc"].trips == 1


def test_latched_join_never_releases_an_empty_tick_and_ignores_idle_time():
    j = LatchedJoin(["meas", "acc"], {"meas": 0.1, "acc": 0.1}, stall=10.0)
    assert list(j.ready(100.0)) == []               # nothing at all: nothing to release, nothing tripped
    assert j.watchdogs["meas"].trips == 0 and j.watchdogs["acc"].trips == 0
    j.put("meas", 0, 0, 200.0)                      # arrives after a long idle: the wait starts now
    assert list(j.ready(200.05)) == []
    assert [k for k, _, _ in j.ready(200.16)] == [0]    # 0.1 s after the tick began to wait (200.05)


def test_latched_join_does_not_trip_right_after_its_own_stall():
    j = LatchedJoin(["a", "b"], {"a": 0.1, "b": 0.1}, stall=0.25)
    j.put("a", 0, 0, 0.0)
    assert list(j.ready(0.0)) == []
    assert list(j.ready(5.0)) == []                 # the process was not scheduled for 5 s: no verdict
    j.put("b", 0, 0, 5.0)                           # the message that was queued meanwhile
    assert [k for k, _, _ in j.ready(5.0)] == [0]
    assert j.watchdogs["b"].trips == 0


def test_latest_inputs_age_and_by_tick():
    lat = LatestInputs(["meas", "acc"], {"meas": 0.05, "acc": 0.05}, keep_by_tick=("meas",), keep=3)
    lat.start(0.0)
    assert lat.get("acc", 0.04) is None and not lat.tripped("acc")
    assert lat.get("acc", 0.06) is None and lat.tripped("acc")
    for k in range(5):
        lat.put("meas", k, f"m{k}", 0.1)
    assert lat.at("meas", 4, 0.1) == "m4" and lat.at("meas", 2, 0.1) == "m2"
    assert lat.at("meas", 0, 0.1) == "m4"           # not kept: the newest one
    assert lat.at("meas", 0, 0.2) is None           # and that one is stale


def test_latched_join_after_finish_releases_only_complete_ticks():
    """The end of a lockstep run: tick n has only the estimate of tick n-1 (offset -1); before the
    plant's 'complete' it would be released by timeout (a command for a tick that never happens)."""
    from quadmanip_model.supervision import LatchedJoin

    def run(finish):
        j = LatchedJoin(["meas", "est"], {"meas": 0.1, "est": 0.1}, {"est": -1})
        out = []
        for k in range(3):
            j.put("meas", k, f"m{k}", now=0.0)
            j.put("est", k, f"e{k}", now=0.0)
            out += [kk for kk, _g, _s in j.ready(0.0)]
        if finish:
            j.finish()
        for t in (0.05, 0.2, 0.4, 1.0):
            out += [kk for kk, _g, _s in j.ready(t)]
        return out
    assert run(finish=False) == [0, 1, 2, 3]   # tick 3 released without its measurement
    assert run(finish=True) == [0, 1, 2]


def _random_arrays(rng, n: int):
    """Arrays a guard sees, and the ones that make it refuse: NaN, +-inf, huge, at the bound,
    strided views, integer arrays and lists (those go to numpy)."""
    specials = [np.nan, np.inf, -np.inf, 1e300, -1e300, 10.0, -10.0, 0.0]
    for _ in range(n):
        size = int(rng.integers(0, 9))
        a = rng.normal(0.0, 6.0, size)
        for i in range(size):
            if rng.random() < 0.15:
                a[i] = specials[rng.integers(len(specials))]
        kind = rng.integers(6)
        if kind == 0:
            yield np.repeat(a, 2)[::2]          # a strided view
        elif kind == 1:
            yield a.tolist()
        elif kind == 2 and np.all(np.abs(a) < 1e6):
            yield np.round(a).astype(np.int64)
        else:
            yield a


def test_guard_compiled_verdict_equals_numpy_checks(monkeypatch):
    """The compiled guard (quadmanip_model.compiled.guard_code) returns the reason the numpy checks
    return, for every array, bound and box, including the order of the reasons (a NaN beside a huge
    value is `nonfinite`, a huge value inside the box is `magnitude`)."""
    from quadmanip_model import compiled
    if not compiled._GUARD:
        pytest.skip("the compiled guard is off (QUADMANIP_COMPILED=0, QUADMANIP_GUARD_KERNEL=0 or no numba)")
    rng = np.random.default_rng(7)
    box = (np.array([-5.0, -5.0, -1.0]), np.array([5.0, 5.0, 8.0]))
    used = 0
    verdicts = {"nonfinite": 0, "magnitude": 0, "workspace": 0, None: 0}
    for limit in (math.inf, 10.0, 3):
        for with_box in (False, True):
            arrays = list(_random_arrays(rng, 400))
            for i in range(0, len(arrays) - 1, 2):
                pair = {"a": arrays[i], "b": arrays[i + 1]}
                limits = {"a": limit, "b": 10.0}
                boxes = {"a": box} if with_box else {}
                try:
                    fast = InputGuard("g", limits, boxes)._array_reason(pair)
                except ValueError:
                    fast = "error"
                used += compiled.guard_code(pair["a"], limit, InputGuard("g", limits, boxes)._boxes.get("a")) is not None
                monkeypatch.setattr(compiled, "_GUARD", False)
                try:
                    slow = InputGuard("g", limits, boxes)._array_reason(pair)
                except ValueError:
                    slow = "error"
                monkeypatch.setattr(compiled, "_GUARD", True)
                assert fast == slow, (pair, limit, with_box)
                if fast != "error":
                    verdicts[fast] += 1
    assert used > 600                          # the compiled path was taken, not only numpy
    assert all(n > 20 for n in verdicts.values()), verdicts    # every verdict was exercised
