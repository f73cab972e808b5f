"""quadmanip_ros.gcstats: the collector's pauses, counted per generation."""
from __future__ import annotations

import gc
import json
import subprocess
import sys
import textwrap

import pytest

from quadmanip_ros.gcstats import GcStats


class _Node:
    pass


def test_counts_each_collection_once_and_nothing_after_stop():
    stats = GcStats().start()
    stats.start()                       # a second start does not add a second callback
    assert gc.callbacks.count(stats._callback) == 1
    gc.collect(0)
    gc.collect(2)
    stats.stop()
    d = stats.describe()
    gc.collect(2)
    assert stats.describe() == d and stats._callback not in gc.callbacks
    assert d["0"]["collections"] >= 1 and d["2"]["collections"] >= 1
    assert 0 < d["2"]["max_ms"] <= d["2"]["total_ms"]


def test_counts_the_cycles_a_collection_frees():
    stats = GcStats()
    gc.collect()                        # what the session left before is not ours
    stats.start()
    try:
        for _ in range(500):
            a, b = _Node(), _Node()
            a.other, b.other = b, a
        del a, b
        gc.collect()
    finally:
        stats.stop()
    freed = sum(g["collected"] for g in stats.describe().values())
    assert freed >= 1000                # 500 pairs, whichever collection (automatic or ours) found them


def test_a_loop_that_frees_what_it_makes_triggers_no_collection():
    """The property the node loops have (docs/performance.md, "Session 18"): containers made and
    freed by reference counting move no generation's count, so no collection runs."""
    gc.collect()
    stats = GcStats().start()
    try:
        for k in range(100_000):
            msg = {"tick": k, "data": [float(k)] * 3}
            del msg
    finally:
        stats.stop()
    assert all(g["collections"] == 0 for g in stats.describe().values()), stats.describe()
    # and the counter does see a loop that keeps what it makes
    kept = []
    stats = GcStats().start()
    try:
        for k in range(100_000):
            kept.append({"tick": k})
    finally:
        stats.stop()
    assert stats.describe()["0"]["collections"] > 0


def test_policy_from_env_defaults_to_freeze_and_rejects_unknown_values():
    from quadmanip_ros.gcstats import GcPolicyError, apply, policy_from_env
    assert policy_from_env({}) == "freeze" == policy_from_env({"QUADMANIP_GC": ""})
    assert policy_from_env({"QUADMANIP_GC": "default"}) == "default"
    with pytest.raises(GcPolicyError, match="QUADMANIP_GC='off'"):
        policy_from_env({"QUADMANIP_GC": "off"})
    with pytest.raises(GcPolicyError):
        apply("Freeze")


def _in_fresh_process(code: str) -> dict:
    """Run ``code`` in a new interpreter (freezing this one would change the rest of the session);
    it prints one JSON line last."""
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                         check=True, timeout=60)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_freeze_puts_start_up_out_of_reach_and_still_frees_the_loops_cycles():
    got = _in_fresh_process("""
        import gc, json
        from quadmanip_ros.gcstats import GcStats, apply
        keep = [[i] for i in range(200_000)]        # long-lived, as a node's start-up leaves
        done = apply("freeze")
        mine = {id(x) for x in keep}
        reachable = sum(id(o) in mine for g in range(3) for o in gc.get_objects(g))
        stats = GcStats().start()
        class Node:
            pass
        for _ in range(500):                        # cycles made in the loop
            a, b = Node(), Node()
            a.other, b.other = b, a
        del a, b
        gc.collect()
        stats.stop()
        print(json.dumps({"done": done, "freeze_count": gc.get_freeze_count(), "stats": stats.describe(),
                          "reachable": reachable, "kept": len(keep)}))
    """)
    assert got["done"]["policy"] == "freeze" and got["done"]["frozen"] == got["freeze_count"] >= 200_000
    full = got["stats"]["2"]
    assert full["collections"] >= 1 and sum(g["collected"] for g in got["stats"].values()) >= 1000
    # no generation a collection traverses holds any of the 200,000 frozen lists
    assert got["reachable"] == 0 and got["kept"] == 200_000


def test_default_policy_changes_nothing():
    got = _in_fresh_process("""
        import gc, json
        from quadmanip_ros.gcstats import apply
        before = (gc.isenabled(), gc.get_threshold(), gc.get_freeze_count())
        done = apply("default")
        print(json.dumps({"done": done, "same": before == (gc.isenabled(), gc.get_threshold(), gc.get_freeze_count())}))
    """)
    assert got["same"] and got["done"] == {"policy": "default", "frozen": 0, "ms": got["done"]["ms"]}
